// The surface shader: a lightmapped surface's lit colour, albedo · E / π (the convention of
// proto/README.md "Lit GLB"), exposed like a camera (EV₁₀₀) and tone-mapped, or its
// illuminance E in false colour, with the server's tile error estimates over it.
import * as THREE from "three";

// The false-colour ramp from dim to bright: stops shared by the shader and the legend.
export const RAMP = [
  [0.05, 0.05, 0.35], [0.1, 0.3, 0.9], [0.0, 0.75, 0.85], [0.1, 0.8, 0.2],
  [0.95, 0.9, 0.1], [1.0, 0.5, 0.05], [0.9, 0.05, 0.05], [1.0, 0.85, 1.0],
];

export function rampColor(t) {
  const x = Math.min(Math.max(t, 0), 1) * (RAMP.length - 1);
  const i = Math.min(Math.floor(x), RAMP.length - 2), f = x - i;
  return RAMP[i].map((a, k) => a + (RAMP[i + 1][k] - a) * f);
}

const vertexShader = /* glsl */ `
in vec3 position;
in vec3 normal;
in vec2 uv;
in vec2 uv1;
uniform mat4 modelMatrix, viewMatrix, projectionMatrix;
uniform mat3 normalMatrix;
out vec2 vUv;
out vec2 vLightmapUv;
out vec3 vNormal;
void main() {
  vUv = uv;
  vLightmapUv = uv1;
  vNormal = normalize(normalMatrix * normal);
  gl_Position = projectionMatrix * viewMatrix * modelMatrix * vec4(position, 1.0);
}`;

const fragmentShader = /* glsl */ `
precision highp float;
precision highp int;
in vec2 vUv;
in vec2 vLightmapUv;
in vec3 vNormal;
out vec4 outColor;
uniform sampler2D lightmap;   // RGBE bytes, nearest
uniform sampler2D tileErrors; // lx per tile, nearest
uniform sampler2D map;        // base colour texture (sRGB decoded by the sampler)
uniform bool hasLightmap, hasMap, showErrors;
uniform vec3 albedo, emission;
uniform float exposure;       // 1 / (the luminance that saturates), from EV100
uniform int mode;             // 0 lit, 1 false-colour illuminance
uniform float luxLogMin, luxLogMax, maxTileError, tileSize;
uniform vec3 ramp[${RAMP.length}];

vec3 rgbe(ivec2 t) {
  vec4 b = texelFetch(lightmap, t, 0) * 255.0;
  if (b.a < 0.5) return vec3(0.0);
  return (b.rgb + 0.5) * exp2(b.a - 136.0);
}

// Bilinear over decoded texels (texel centres at (i + 0.5) / size, as the baker samples).
vec3 irradiance(vec2 uv) {
  ivec2 size = textureSize(lightmap, 0);
  vec2 p = uv * vec2(size) - 0.5;
  ivec2 i = ivec2(floor(p));
  vec2 f = p - floor(p);
  ivec2 hi = size - 1;
  vec3 a = rgbe(clamp(i, ivec2(0), hi)), b = rgbe(clamp(i + ivec2(1, 0), ivec2(0), hi));
  vec3 c = rgbe(clamp(i + ivec2(0, 1), ivec2(0), hi)), d = rgbe(clamp(i + ivec2(1, 1), ivec2(0), hi));
  return mix(mix(a, b, f.x), mix(c, d, f.x), f.y);
}

vec3 rampAt(float t) {
  float x = clamp(t, 0.0, 1.0) * float(${RAMP.length - 1});
  int i = min(int(floor(x)), ${RAMP.length - 2});
  return mix(ramp[i], ramp[i + 1], x - float(i));
}

// ACES filmic fit (Narkowicz 2015) on exposed luminance.
vec3 tonemap(vec3 x) {
  return clamp((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}

vec3 srgb(vec3 c) {
  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

void main() {
  vec3 E = hasLightmap ? irradiance(vLightmapUv) : vec3(0.0);
  vec3 rho = albedo * (hasMap ? texture(map, vUv).rgb : vec3(1.0));
  vec3 color;
  if (mode == 1) {
    float y = dot(E, vec3(0.2126, 0.7152, 0.0722));
    float t = (log(max(y, 1e-6)) / log(10.0) - luxLogMin) / max(luxLogMax - luxLogMin, 1e-3);
    color = hasLightmap ? rampAt(t) : vec3(0.25);
    // A little shading by orientation keeps the geometry readable in flat false colour.
    color *= 0.85 + 0.15 * abs(normalize(vNormal).z);
  } else {
    vec3 L = rho * E / 3.14159265 + emission;
    color = srgb(tonemap(L * exposure));
  }
  if (showErrors && hasLightmap && maxTileError > 0.0) {
    ivec2 tile = ivec2(floor(vLightmapUv * vec2(textureSize(lightmap, 0)) / tileSize));
    float e = texelFetch(tileErrors, tile, 0).r;
    if (e > 0.0) color = mix(color, vec3(1.0, 0.25, 0.15), 0.15 + 0.45 * e / maxTileError);
  }
  outColor = vec4(color, 1.0);
}`;

// Settings every surface shares; the view changes them in place.
export function sharedUniforms() {
  return {
    exposure: { value: 1 / (1.2 * Math.pow(2, 6)) },
    mode: { value: 0 },
    luxLogMin: { value: 0 },
    luxLogMax: { value: 3 },
    showErrors: { value: true },
    maxTileError: { value: 0 },
    tileSize: { value: 64 },
    ramp: { value: RAMP.map((c) => new THREE.Vector3(...c)) },
  };
}

// A surface's material: `page` is its lightmap page (or null for a surface without texels).
export function surfaceMaterial(shared, { albedo, emission, map, page, doubleSided }) {
  return new THREE.RawShaderMaterial({
    glslVersion: THREE.GLSL3,
    vertexShader,
    fragmentShader,
    side: doubleSided ? THREE.DoubleSide : THREE.FrontSide,
    uniforms: {
      ...shared,
      lightmap: { value: page ? page.texture : null },
      tileErrors: { value: page ? page.errorTexture : null },
      map: { value: map || null },
      hasLightmap: { value: !!page },
      hasMap: { value: !!map },
      albedo: { value: albedo.clone() },
      emission: { value: emission.clone() },
    },
  });
}
