// Accumulation kernel: one invocation per work item (a texel of a lightmap page) adds (or
// subtracts) the fixed-point contribution of the lights of a batch that culling left it,
// evaluated against one epoch's geometry.
// Its CPU twin is `src/accumulate/kernel.rs`: the same records and the same f32 operations
// in the same order (no built-in transcendental, no fma, dot products left to right), so
// both produce the same integers. Read the two files side by side.

struct Texel {
    position: vec3<f32>,
    object_id: u32,
    normal: vec3<f32>,
    valid: u32,
}

struct BvhNode {
    min: vec3<f32>,
    count: u32,
    max: vec3<f32>,
    index: u32,
}

struct Triangle {
    v0: vec4<f32>,
    v1: vec4<f32>,
    v2: vec4<f32>,
}

struct Instance {
    world_from_object: array<vec4<f32>, 3>,
    object_from_world: array<vec4<f32>, 3>,
    blas_root: u32,
    object_id: u32,
    pad0: u32,
    pad1: u32,
}

struct Light {
    kind: u32,
    subtract: u32,
    profile: u32,
    vertex_count: u32,
    vertex_offset: u32,
    target_offset: u32,
    target_count: u32,
    table_offset: u32,
    a: vec4<f32>,
    b: vec4<f32>,
    c: vec4<f32>,
    d: vec4<f32>,
    // 1: each target has a cell that weighs its ray (the twin's `weighted_fraction`).
    weighted: u32,
    // Per target a header (corner count, first corner's offset from here) at
    // `points[cell_offset + t]`, then the corners.
    cell_offset: u32,
    // The first coarse_count targets are the penumbra detector's corner rays (no cell), the
    // rest cells traced only where the corners disagree; 0: cells only.
    coarse_count: u32,
    pad: u32,
}

struct Params {
    scale: f32,
    // Work items of this dispatch: (slot, list offset, list length, first pair) in `words`.
    item_count: u32,
    item_offset: u32,
    // Index of the first bottom-level node in `nodes` (the top level comes first).
    blas_offset: u32,
    // Number of object ids in the object → instance table at the start of `words`.
    object_count: u32,
    has_tlas: u32,
    // Always 0: XORed into float bits by `f`, which the compiler cannot see through.
    zero: u32,
    // Changed objects' boxes (two points each, min then max) at `points[box_offset]`: where
    // box_count > 0, a pair is evaluated only if one of its shadow rays meets a box.
    box_offset: u32,
    box_count: u32,
    // 1: every light re-powers one of the same shape whose power is at
    // `points[power_offset + l]`, old and new quantized from one evaluation.
    relit: u32,
    power_offset: u32,
    // Where this dispatch records each evaluated pair's factors (g, f bits) in `acc`, in
    // the order of its items' pairs (NO_RECORD: nowhere).
    term_offset: u32,
    // 1: a differential, visibility first (with box_count > 0): the changed objects'
    // flags (u32 per object id) at `words[changed_offset]`, the old epoch's changed
    // instances at `points[old_offset]` (nine points each: its top-level leaf's min and max,
    // world_from_object and object_from_world rows, and its bottom-level root in x), the
    // new epoch's as (instance, leaf) pairs at `words[new_offset]`.
    visibility_first: u32,
    changed_offset: u32,
    changed_count: u32,
    old_offset: u32,
    old_count: u32,
    new_offset: u32,
    new_count: u32,
    pad: u32,
}

// The dispatch's texels (its slots), compacted from the page.
@group(0) @binding(0) var<storage, read> texels: array<Texel>;
@group(0) @binding(1) var<storage, read> nodes: array<BvhNode>;
@group(0) @binding(2) var<storage, read> instances: array<Instance>;
@group(0) @binding(3) var<storage, read> triangles: array<Triangle>;
@group(0) @binding(4) var<storage, read> lights: array<Light>;
// Polygon corners, then shadow targets (xyz; w = 1 for a direction), then weighted lights'
// cells (headers as u32 bits, then corners), then changed boxes, then old powers (relit).
@group(0) @binding(5) var<storage, read> points: array<vec4<f32>>;
// Object → instance table (u32), then profile maps (f32 bits), then work items, then the
// light-index lists they point into.
@group(0) @binding(6) var<storage, read> words: array<u32>;
// Per slot eight words: (lo, hi) for red, green, blue, then the pairs evaluated, then 0;
// after the slots, the recorded factors.
@group(0) @binding(7) var<storage, read_write> acc: array<u32>;
@group(0) @binding(8) var<uniform> params: Params;

// The light kinds and point-light profiles of `Light` (accumulate/abi.rs names them alike).
const KIND_POINT: u32 = 0u;
const KIND_DIRECTIONAL: u32 = 1u;
const KIND_POLYGON: u32 = 2u;
const KIND_DISK: u32 = 3u;
const PROFILE_ISOTROPIC: u32 = 0u;
const PROFILE_LAMBERTIAN: u32 = 1u;
const PROFILE_SPOT: u32 = 2u;
const PROFILE_TABLE: u32 = 3u;
// Words per slot in `acc`: (lo, hi) per channel, the pairs evaluated, 0.
const SLOT_WORDS: u32 = 8u;
const MAX_CLIPPED: u32 = 16u;
const NO_RECORD: u32 = 0xffffffffu;
const DISK_SIDES: u32 = 32u;
const DISK_AREA_SCALE: f32 = 1.0032221;
const PROFILE_ROWS: u32 = 257u;
const PROFILE_COLUMNS: u32 = 513u;
const STACK: u32 = 64u;
// How far along the segment to a shadow target its ray looks: 1 − 2⁻¹⁶ (kernel::SHADOW_T_MAX).
const SHADOW_T_MAX: f32 = 0.99998474;
// Barycentric slack of the occlusion test, 2⁻¹⁶ (kernel::EDGE_SLACK): closes the cracks
// between triangles sharing an edge.
const EDGE_SLACK: f32 = 0.0000152587890625;

const DISK_CORNERS = array<vec2<f32>, 32>(
    vec2<f32>(1.0, 0.0),
    vec2<f32>(0.9807853, 0.19509032),
    vec2<f32>(0.9238795, 0.38268343),
    vec2<f32>(0.8314696, 0.55557024),
    vec2<f32>(0.7071068, 0.7071068),
    vec2<f32>(0.55557024, 0.8314696),
    vec2<f32>(0.38268343, 0.9238795),
    vec2<f32>(0.19509032, 0.9807853),
    vec2<f32>(0.0, 1.0),
    vec2<f32>(-0.19509032, 0.9807853),
    vec2<f32>(-0.38268343, 0.9238795),
    vec2<f32>(-0.55557024, 0.8314696),
    vec2<f32>(-0.7071068, 0.7071068),
    vec2<f32>(-0.8314696, 0.55557024),
    vec2<f32>(-0.9238795, 0.38268343),
    vec2<f32>(-0.9807853, 0.19509032),
    vec2<f32>(-1.0, 0.0),
    vec2<f32>(-0.9807853, -0.19509032),
    vec2<f32>(-0.9238795, -0.38268343),
    vec2<f32>(-0.8314696, -0.55557024),
    vec2<f32>(-0.7071068, -0.7071068),
    vec2<f32>(-0.55557024, -0.8314696),
    vec2<f32>(-0.38268343, -0.9238795),
    vec2<f32>(-0.19509032, -0.9807853),
    vec2<f32>(0.0, -1.0),
    vec2<f32>(0.19509032, -0.9807853),
    vec2<f32>(0.38268343, -0.9238795),
    vec2<f32>(0.55557024, -0.8314696),
    vec2<f32>(0.7071068, -0.7071068),
    vec2<f32>(0.8314696, -0.55557024),
    vec2<f32>(0.9238795, -0.38268343),
    vec2<f32>(0.9807853, -0.19509032),
);

// The shader compiler may reassociate float arithmetic (lavapipe turns `d + (a*b - c*d)`
// into `(d + a*b) - c*d`), which would make results differ from the CPU twin. `f` and `fv`
// pass a value through an integer XOR with a runtime zero: a barrier no optimization crosses,
// so every fenced subexpression is evaluated exactly as written. Fences sit on every sum
// that feeds another sum.
fn f(x: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(x) ^ params.zero);
}

// A fenced square root: without the fence the compiler turns `x / sqrt(y)` into
// `x * inverseSqrt(y)`, which is not correctly rounded.
fn fsqrt(x: f32) -> f32 {
    return f(sqrt(x));
}

fn fv(v: vec3<f32>) -> vec3<f32> {
    return bitcast<vec3<f32>>(bitcast<vec3<u32>>(v) ^ vec3<u32>(params.zero));
}

fn dot3(a: vec3<f32>, b: vec3<f32>) -> f32 {
    return f(f(f(a.x * b.x) + f(a.y * b.y)) + f(a.z * b.z));
}

fn cross3(a: vec3<f32>, b: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(
        f(f(a.y * b.z) - f(a.z * b.y)),
        f(f(a.z * b.x) - f(a.x * b.z)),
        f(f(a.x * b.y) - f(a.y * b.x)),
    );
}

fn atan2_pos(y: f32, x: f32) -> f32 {
    let ax = abs(x);
    if (ax == 0.0 && y == 0.0) {
        return 0.0;
    }
    let big = max(ax, y);
    let small = min(ax, y);
    var z = small / big;
    var offset = 0.0;
    if (z > 0.2679492) {
        z = f(f(1.7320508 * z) - 1.0) / f(z + 1.7320508);
        offset = 0.5235988;
    }
    let z2 = f(z * z);
    let p4 = f(-0.14285715 + f(z2 * 0.11111111));
    let p3 = f(0.2 + f(z2 * p4));
    let p2 = f(-0.33333334 + f(z2 * p3));
    let p1 = f(1.0 + f(z2 * p2));
    let series = f(z * p1);
    var a = f(offset + series);
    if (y > ax) {
        a = f(1.5707964 - a);
    }
    if (x < 0.0) {
        a = f(3.1415927 - a);
    }
    return a;
}

fn edge_term(a: vec3<f32>, b: vec3<f32>, n: vec3<f32>) -> f32 {
    let la = fsqrt(dot3(a, a));
    let lb = fsqrt(dot3(b, b));
    if (la == 0.0 || lb == 0.0) {
        return 0.0;
    }
    let ua = a * (1.0 / la);
    let ub = b * (1.0 / lb);
    let c = cross3(ua, ub);
    let s = fsqrt(dot3(c, c));
    if (s == 0.0) {
        return 0.0;
    }
    let theta = atan2_pos(s, dot3(ua, ub));
    return f(theta * f(dot3(n, c) / s));
}

// E/L of a convex polygon given by `m` corners relative to the receiver, clipped to the
// receiver's horizon keeping at most `cap` corners (as `clipped_factor` in the twin).
fn clipped_factor(rel: array<vec3<f32>, 34>, m: u32, n: vec3<f32>, cap: u32) -> f32 {
    var clipped: array<vec3<f32>, 34>;
    var count = 0u;
    for (var i = 0u; i < m; i += 1u) {
        let j = select(i + 1u, 0u, i + 1u == m);
        let a = rel[i];
        let b = rel[j];
        let da = dot3(n, a);
        let db = dot3(n, b);
        if (da >= 0.0 && count < cap) {
            clipped[count] = a;
            count += 1u;
        }
        if ((da >= 0.0) != (db >= 0.0) && count < cap) {
            let t = da / f(da - db);
            clipped[count] = fv(a + fv(fv(b - a) * t));
            count += 1u;
        }
    }
    if (count < 3u) {
        return 0.0;
    }
    var sum = 0.0;
    for (var i = 0u; i < count; i += 1u) {
        let j = select(i + 1u, 0u, i + 1u == count);
        sum = f(sum + edge_term(clipped[i], clipped[j], n));
    }
    return abs(0.5 * sum);
}

fn polygon_factor(light: Light, x: vec3<f32>, n: vec3<f32>) -> f32 {
    var rel: array<vec3<f32>, 34>;
    for (var i = 0u; i < light.vertex_count; i += 1u) {
        rel[i] = fv(points[light.vertex_offset + i].xyz - x);
    }
    return clipped_factor(rel, light.vertex_count, n, MAX_CLIPPED);
}

fn basis(n: vec3<f32>) -> array<vec3<f32>, 2> {
    let sign = select(-1.0, 1.0, n.z >= 0.0);
    let a = -1.0 / f(sign + n.z);
    let b = f(f(n.x * n.y) * a);
    return array<vec3<f32>, 2>(
        vec3<f32>(f(1.0 + f(f(f(sign * n.x) * n.x) * a)), f(sign * b), f(-sign * n.x)),
        vec3<f32>(b, f(sign + f(f(n.y * n.y) * a)), -n.y),
    );
}

fn disk_factor(c: vec3<f32>, ne: vec3<f32>, r: f32, x: vec3<f32>, nr: vec3<f32>) -> f32 {
    let rel = fv(x - c);
    let h = dot3(ne, rel);
    if (h <= 0.0 || r <= 0.0) {
        return 0.0;
    }
    let in_plane = fv(nr - fv(ne * dot3(nr, ne)));
    let g = fsqrt(dot3(in_plane, in_plane));
    let s0 = dot3(nr, fv(c - x));
    let rg = f(r * g);
    if (f(s0 + rg) <= 0.0) {
        return 0.0;
    }
    if (f(s0 - rg) >= 0.0) {
        let rho_vec = fv(rel - fv(ne * h));
        let rho = fsqrt(dot3(rho_vec, rho_vec));
        let h2 = f(h * h);
        let dm = f(rho - r);
        let dp = f(rho + r);
        let disc = fsqrt(f(f(h2 + f(dm * dm)) * f(h2 + f(dp * dp))));
        let rho2 = f(rho * rho);
        let r2 = f(r * r);
        let axial = f(0.5 * f(1.0 - f(f(f(h2 + rho2) - r2) / disc)));
        var radial = 0.0;
        var towards = vec3<f32>(0.0, 0.0, 0.0);
        if (rho > f(1e-12 * f(h + r))) {
            radial = f(f(h / f(2.0 * rho)) * f(f(f(f(h2 + rho2) + r2) / disc) - 1.0));
            towards = fv(rho_vec * (-1.0 / rho));
        }
        let fac = f(f(axial * dot3(nr, -ne)) + f(radial * dot3(nr, towards)));
        return max(f(3.1415927 * fac), 0.0);
    }
    let e = basis(ne);
    let rr = r * DISK_AREA_SCALE;
    var corners: array<vec3<f32>, 34>;
    for (var i = 0u; i < DISK_SIDES; i += 1u) {
        let ci = DISK_CORNERS[i];
        corners[i] = fv(fv(fv(c + fv(e[0] * f(ci.x * rr))) + fv(e[1] * f(ci.y * rr))) - x);
    }
    return clipped_factor(corners, DISK_SIDES, nr, DISK_SIDES + 2u);
}

fn rotate_inverse(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let u = vec3<f32>(-q.x, -q.y, -q.z);
    let t = fv(cross3(u, v) * 2.0);
    return fv(fv(v + fv(t * q.w)) + cross3(u, t));
}

fn table(light: Light, i: u32, j: u32) -> f32 {
    return bitcast<f32>(words[light.table_offset + i * PROFILE_COLUMNS + j]);
}

fn profile_value(light: Light, local: vec3<f32>) -> f32 {
    let cos_theta = -local.z;
    if (light.profile == PROFILE_ISOTROPIC) {
        return 1.0;
    }
    if (light.profile == PROFILE_LAMBERTIAN) {
        return max(cos_theta, 0.0);
    }
    if (light.profile == PROFILE_SPOT) {
        let ci = light.d.x;
        let co = light.d.y;
        let scale = 1.0 / max(f(ci - co), 1e-4);
        let a = clamp(f(f(cos_theta - co) * scale), 0.0, 1.0);
        return f(a * a);
    }
    let sin_gamma = fsqrt(f(f(local.x * local.x) + f(local.y * local.y)));
    let gamma = atan2_pos(sin_gamma, cos_theta);
    var c = atan2_pos(abs(local.y), local.x);
    if (local.y < 0.0) {
        c = f(6.2831855 - c);
    }
    let rows = f32(PROFILE_ROWS - 1u);
    let columns = f32(PROFILE_COLUMNS - 1u);
    let fy = clamp(f(gamma * f(rows / 3.1415927)), 0.0, rows);
    let fx = clamp(f(c * f(columns / 6.2831855)), 0.0, columns);
    let y0 = min(floor(fy), f(rows - 1.0));
    let x0 = min(floor(fx), f(columns - 1.0));
    let ty = f(fy - y0);
    let tx = f(fx - x0);
    let i0 = u32(y0);
    let j0 = u32(x0);
    let top = f(f(table(light, i0, j0) * f(1.0 - tx)) + f(table(light, i0, j0 + 1u) * tx));
    let bottom = f(f(table(light, i0 + 1u, j0) * f(1.0 - tx)) + f(table(light, i0 + 1u, j0 + 1u) * tx));
    return f(f(top * f(1.0 - ty)) + f(bottom * ty));
}

// A receiver facing the way a polygon emitter faces, in its plane up to rounding: the
// emitter is on its horizon (the twin's `on_emitter_plane` says why).
fn on_emitter_plane(ne: vec3<f32>, n: vec3<f32>, h: f32, x: vec3<f32>) -> bool {
    let m = max(max(abs(x.x), abs(x.y)), abs(x.z));
    return dot3(n, ne) >= 0.9999 && h <= f(1.5258789e-5 * f(1.0 + m));
}

// The KHR_lights_punctual range window at distance² d2 for 1/range² (0: none), as the
// twin's `range_window`.
fn range_window(d2: f32, inverse_range2: f32) -> f32 {
    if (inverse_range2 > 0.0) {
        let q = f(d2 * inverse_range2);
        return clamp(f(1.0 - f(q * q)), 0.0, 1.0);
    }
    return 1.0;
}

// What multiplies a light's power to give its unoccluded irradiance at (x, n) (0 where it
// gives none), as the twin's `geometric`.
fn geometric(light: Light, x: vec3<f32>, n: vec3<f32>) -> f32 {
    if (light.kind == KIND_POINT) {
        let p = light.a.xyz;
        let d = fv(p - x);
        let len2 = dot3(d, d);
        if (len2 == 0.0) {
            return 0.0;
        }
        let to_light = fv(d * (1.0 / fsqrt(len2)));
        let cos = dot3(n, to_light);
        if (cos <= 0.0) {
            return 0.0;
        }
        let local = rotate_inverse(light.b, -to_light);
        let md = light.a.w;
        let dist2 = max(max(len2, f(md * md)), 1e-12);
        let rel = profile_value(light, local);
        return f(f(f(rel * cos) / dist2) * range_window(len2, light.d.z));
    }
    if (light.kind == KIND_DIRECTIONAL) {
        let cos = dot3(n, -light.a.xyz);
        return max(cos, 0.0);
    }
    if (light.kind == KIND_POLYGON) {
        if (light.vertex_count < 3u) {
            return 0.0;
        }
        let v0 = points[light.vertex_offset].xyz;
        let h = dot3(light.a.xyz, fv(x - v0));
        if (h <= 0.0 || on_emitter_plane(light.a.xyz, n, h, x)) {
            return 0.0;
        }
        return polygon_factor(light, x, n);
    }
    return disk_factor(light.a.xyz, light.b.xyz, light.a.w, x, n);
}

fn safe_inverse(d: vec3<f32>) -> vec3<f32> {
    let big = vec3<f32>(3.4028235e38);
    let tiny = abs(d) < vec3<f32>(1.1754944e-38);
    return select(1.0 / d, select(big, -big, d < vec3<f32>(0.0)), tiny);
}

fn slab(node: BvhNode, o: vec3<f32>, inv: vec3<f32>, t_max: f32) -> bool {
    let t0 = fv(fv(node.min - o) * inv);
    let t1 = fv(fv(node.max - o) * inv);
    let lo = min(t0, t1);
    let hi = max(t0, t1);
    let near = max(max(max(lo.x, lo.y), lo.z), 0.0);
    let far = min(min(min(hi.x, hi.y), hi.z), t_max);
    return near <= far;
}

fn hits_triangle(o: vec3<f32>, d: vec3<f32>, tri: Triangle, t_max: f32) -> bool {
    let e1 = fv(tri.v1.xyz - tri.v0.xyz);
    let e2 = fv(tri.v2.xyz - tri.v0.xyz);
    let p = cross3(d, e2);
    let det = dot3(e1, p);
    if (det == 0.0) {
        return false;
    }
    let inv = 1.0 / det;
    let s = fv(o - tri.v0.xyz);
    let u = f(dot3(s, p) * inv);
    if (u < -EDGE_SLACK || u > 1.0 + EDGE_SLACK) {
        return false;
    }
    let q = cross3(s, e1);
    let v = f(dot3(d, q) * inv);
    if (v < -EDGE_SLACK || f(u + v) > 1.0 + EDGE_SLACK) {
        return false;
    }
    let t = f(dot3(e2, q) * inv);
    return t > 0.0 && t < t_max;
}

// Whether a shadow target (a point, or a direction where w ≠ 0) is above the horizon of
// the receiver at x with normal n.
fn target_faces(tg: vec4<f32>, x: vec3<f32>, n: vec3<f32>) -> bool {
    if (tg.w == 0.0) {
        return dot3(n, fv(tg.xyz - x)) > 0.0;
    }
    return dot3(n, tg.xyz) > 0.0;
}

fn row(r: vec4<f32>, p: vec3<f32>, w: f32) -> f32 {
    return f(f(f(f(r.x * p.x) + f(r.y * p.y)) + f(r.z * p.z)) + f(r.w * w));
}

fn apply_rows(m: array<vec4<f32>, 3>, p: vec3<f32>, w: f32) -> vec3<f32> {
    return vec3<f32>(row(m[0], p, w), row(m[1], p, w), row(m[2], p, w));
}

// Whether one instance blocks origin + t·dir for 0 < t < t_max: its bottom level, as
// the twin's `instance_hit`.
fn instance_hit(inst: Instance, origin: vec3<f32>, dir: vec3<f32>, t_max: f32) -> bool {
    let o = apply_rows(inst.object_from_world, origin, 1.0);
    let d = apply_rows(inst.object_from_world, dir, 0.0);
    let inv = safe_inverse(d);
    var bottom: array<u32, 64>;
    var len = 1u;
    bottom[0] = inst.blas_root;
    loop {
        if (len == 0u) {
            break;
        }
        len -= 1u;
        let b = nodes[params.blas_offset + bottom[len]];
        if (!slab(b, o, inv, t_max)) {
            continue;
        }
        if (b.count == 0u) {
            if (len + 2u <= STACK) {
                bottom[len] = b.index;
                bottom[len + 1u] = b.index + 1u;
                len += 2u;
            }
            continue;
        }
        for (var j = b.index; j < b.index + b.count; j += 1u) {
            if (hits_triangle(o, d, triangles[j], t_max)) {
                return true;
            }
        }
    }
    return false;
}

fn is_changed(object: u32) -> bool {
    return object < params.changed_count && words[params.changed_offset + object] == 1u;
}

// Whether anything blocks origin + t·dir for 0 < t < t_max, leaving out the changed
// objects' instances where `skip_changed` (the twin's `any_hit_skipping`).
fn any_hit_skipping(origin: vec3<f32>, dir: vec3<f32>, t_max: f32, skip_changed: bool) -> bool {
    if (params.has_tlas == 0u) {
        return false;
    }
    let inv_w = safe_inverse(dir);
    var top: array<u32, 64>;
    var top_len = 1u;
    top[0] = 0u;
    loop {
        if (top_len == 0u) {
            break;
        }
        top_len -= 1u;
        let node = nodes[top[top_len]];
        if (!slab(node, origin, inv_w, t_max)) {
            continue;
        }
        if (node.count == 0u) {
            if (top_len + 2u <= STACK) {
                top[top_len] = node.index;
                top[top_len + 1u] = node.index + 1u;
                top_len += 2u;
            }
            continue;
        }
        for (var k = node.index; k < node.index + node.count; k += 1u) {
            let inst = instances[k];
            if (skip_changed && is_changed(inst.object_id)) {
                continue;
            }
            if (instance_hit(inst, origin, dir, t_max)) {
                return true;
            }
        }
    }
    return false;
}

fn any_hit(origin: vec3<f32>, dir: vec3<f32>, t_max: f32) -> bool {
    return any_hit_skipping(origin, dir, t_max, false);
}

// Whether one of the old epoch's changed instances blocks the segment (the twin's
// `instances_hit` on the old layout).
fn old_changed_hit(origin: vec3<f32>, dir: vec3<f32>, t_max: f32) -> bool {
    let inv_w = safe_inverse(dir);
    for (var j = 0u; j < params.old_count; j += 1u) {
        let base = params.old_offset + 9u * j;
        var leaf: BvhNode;
        leaf.min = points[base].xyz;
        leaf.max = points[base + 1u].xyz;
        if (!slab(leaf, origin, inv_w, t_max)) {
            continue;
        }
        var inst: Instance;
        inst.world_from_object = array<vec4<f32>, 3>(points[base + 2u], points[base + 3u], points[base + 4u]);
        inst.object_from_world = array<vec4<f32>, 3>(points[base + 5u], points[base + 6u], points[base + 7u]);
        inst.blas_root = bitcast<u32>(points[base + 8u].x);
        if (instance_hit(inst, origin, dir, t_max)) {
            return true;
        }
    }
    return false;
}

// Whether one of the new epoch's changed instances blocks the segment.
fn new_changed_hit(origin: vec3<f32>, dir: vec3<f32>, t_max: f32) -> bool {
    let inv_w = safe_inverse(dir);
    for (var j = 0u; j < params.new_count; j += 1u) {
        let k = words[params.new_offset + 2u * j];
        let leaf = words[params.new_offset + 2u * j + 1u];
        if (slab(nodes[leaf], origin, inv_w, t_max) && instance_hit(instances[k], origin, dir, t_max)) {
            return true;
        }
    }
    return false;
}

// A shadow target's ray: direction and t_max.
fn target_ray(tg: vec4<f32>, origin: vec3<f32>) -> vec4<f32> {
    if (tg.w == 0.0) {
        return vec4<f32>(fv(tg.xyz - origin), SHADOW_T_MAX);
    }
    return vec4<f32>(tg.xyz, 3.4028235e38);
}

// A differential pair, visibility first (the twin's `texel_differential_of` once a
// shadow ray meets a changed box): the open counts in the old and new epoch and the
// number of targets considered; (0, 0, 0) where the counts are the same (then so are the
// bits).
fn flipped_visibility(light: Light, x: vec3<f32>, n: vec3<f32>, origin: vec3<f32>) -> vec3<u32> {
    var above = 0u;
    for (var t = 0u; t < light.target_count; t += 1u) {
        if (target_faces(points[light.target_offset + t], x, n)) {
            above += 1u;
        }
    }
    var flips = false;
    for (var t = 0u; t < light.target_count; t += 1u) {
        let tg = points[light.target_offset + t];
        if (above > 0u && !target_faces(tg, x, n)) {
            continue;
        }
        let r = target_ray(tg, origin);
        if (old_changed_hit(origin, r.xyz, r.w) != new_changed_hit(origin, r.xyz, r.w)) {
            flips = true;
            break;
        }
    }
    if (!flips) {
        return vec3<u32>(0u, 0u, 0u);
    }
    var open_old = 0u;
    var open_new = 0u;
    for (var t = 0u; t < light.target_count; t += 1u) {
        let tg = points[light.target_offset + t];
        if (above > 0u && !target_faces(tg, x, n)) {
            continue;
        }
        let r = target_ray(tg, origin);
        let co = old_changed_hit(origin, r.xyz, r.w);
        let cn = new_changed_hit(origin, r.xyz, r.w);
        if ((co && cn) || any_hit_skipping(origin, r.xyz, r.w, true)) {
            continue;
        }
        open_old += select(1u, 0u, co);
        open_new += select(1u, 0u, cn);
    }
    if (open_old == open_new) {
        return vec3<u32>(0u, 0u, 0u);
    }
    return vec3<u32>(open_old, open_new, select(light.target_count, above, above > 0u));
}

// Whether shadow target t's ray is blocked by the changed instances of the old and of the
// new epoch.
fn changed_hits(tg: vec4<f32>, origin: vec3<f32>) -> vec2<bool> {
    let r = target_ray(tg, origin);
    return vec2<bool>(old_changed_hit(origin, r.xyz, r.w), new_changed_hit(origin, r.xyz, r.w));
}

// A weighted differential pair, visibility first (the twin's weighted branch of
// `texel_differential_of`): the visible fractions in the old and new epoch (0: none open)
// and 1 in z where they differ; z = 0 where they cannot or do not.
fn flipped_weighted(light: Light, x: vec3<f32>, n: vec3<f32>, origin: vec3<f32>) -> vec3<f32> {
    var flips = false;
    for (var t = 0u; t < light.target_count; t += 1u) {
        let c = changed_hits(points[light.target_offset + t], origin);
        if (c.x != c.y) {
            flips = true;
            break;
        }
    }
    if (!flips) {
        return vec3<f32>(0.0, 0.0, 0.0);
    }
    // Old then new epoch, one call of weighted_fraction (see ray_open).
    var v = vec2<f32>(0.0, 0.0);
    for (var e = 0u; e < 2u; e += 1u) {
        v[e] = weighted_fraction(light, x, n, origin, RAYS_OLD + e);
    }
    if (v.x == v.y) {
        return vec3<f32>(0.0, 0.0, 0.0);
    }
    return vec3<f32>(v.x, v.y, 1.0);
}

fn offset_component(pc: f32, nc: f32) -> f32 {
    let of_i = i32(nc * 256.0);
    let step = select(of_i, -of_i, pc < 0.0);
    let p_i = bitcast<f32>(bitcast<i32>(pc) + step);
    return select(p_i, f(pc + f((1.0 / 65536.0) * nc)), abs(pc) < 1.0 / 32.0);
}

fn offset_origin(p: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(offset_component(p.x, n.x), offset_component(p.y, n.y), offset_component(p.z, n.z));
}

// Adds floor(e·scale + 0.5) (clamped to ±2^62) to the 64-bit word pair at `at`, or subtracts it.
fn add_fixed(at: u32, e: f32, subtract: bool) {
    let limit = 4.611686e18;
    let v = clamp(floor(f(f(e * params.scale) + 0.5)), -limit, limit);
    let hi = floor(f(v * (1.0 / 4294967296.0)));
    let lo = f(v - f(hi * 4294967296.0));
    var qlo = u32(lo);
    var qhi = bitcast<u32>(i32(hi));
    if (subtract) {
        // Two's complement negation of the pair.
        qlo = ~qlo + 1u;
        qhi = ~qhi + select(0u, 1u, qlo == 0u);
    }
    let old_lo = acc[at];
    let new_lo = old_lo + qlo;
    let carry = select(0u, 1u, new_lo < old_lo);
    acc[at] = new_lo;
    acc[at + 1u] = acc[at + 1u] + qhi + carry;
}

fn add_fixed_rgb(slot: u32, e: vec3<f32>, subtract: bool) {
    add_fixed(slot * SLOT_WORDS, e.x, subtract);
    add_fixed(slot * SLOT_WORDS + 2u, e.y, subtract);
    add_fixed(slot * SLOT_WORDS + 4u, e.z, subtract);
}

// Whether the segment origin + t·dir, 0 < t < t_max, meets box k (the twin's
// `segment_meets_box`).
fn segment_meets_box(origin: vec3<f32>, dir: vec3<f32>, t_max: f32, k: u32) -> bool {
    var b: BvhNode;
    b.min = points[params.box_offset + 2u * k].xyz;
    b.max = points[params.box_offset + 2u * k + 1u].xyz;
    return slab(b, origin, safe_inverse(dir), t_max);
}

// Whether one of a light's shadow rays from `origin` meets a changed box.
fn rays_meet_boxes(light: Light, origin: vec3<f32>) -> bool {
    for (var t = 0u; t < light.target_count; t += 1u) {
        let tg = points[light.target_offset + t];
        var dir = tg.xyz;
        var t_max = 3.4028235e38;
        if (tg.w == 0.0) {
            dir = fv(tg.xyz - origin);
            t_max = SHADOW_T_MAX;
        }
        for (var k = 0u; k < params.box_count; k += 1u) {
            if (segment_meets_box(origin, dir, t_max, k)) {
                return true;
            }
        }
    }
    return false;
}

// E/L of cell t of a weighted light at (x, n), clipped to the horizon (the twin's
// `cell_weight`).
fn cell_weight(light: Light, t: u32, x: vec3<f32>, n: vec3<f32>) -> f32 {
    let header = points[light.cell_offset + t];
    let count = min(bitcast<u32>(header.x), DISK_SIDES);
    let first = light.cell_offset + bitcast<u32>(header.y);
    var rel: array<vec3<f32>, 34>;
    for (var k = 0u; k < count; k += 1u) {
        rel[k] = fv(points[first + k].xyz - x);
    }
    return clipped_factor(rel, count, n, DISK_SIDES + 2u);
}

// Which scene a ray is traced through: the epoch's whole scene, or visibility first the old
// or the new epoch (its changed instances, then the rest without them).
const RAYS_WHOLE: u32 = 0u;
const RAYS_OLD: u32 = 1u;
const RAYS_NEW: u32 = 2u;

fn ray_open(tg: vec4<f32>, origin: vec3<f32>, rays: u32) -> bool {
    let r = target_ray(tg, origin);
    var changed = false;
    if (rays == RAYS_OLD) {
        changed = old_changed_hit(origin, r.xyz, r.w);
    } else if (rays == RAYS_NEW) {
        changed = new_changed_hit(origin, r.xyz, r.w);
    }
    // One traversal call: the shader compiler inlines every call, so each call site is a
    // whole traversal to compile.
    return !changed && !any_hit_skipping(origin, r.xyz, r.w, rays != RAYS_WHOLE);
}

// A weighted light's visible fraction, 0 where none is open (the twin's
// `weighted_fraction`): rounds of rays (the detector's, then the cells'), each deciding alone
// where its rays agree, then the cells' weights over the last round's open mask. One ray
// loop, one call of ray_open.
fn weighted_fraction(light: Light, x: vec3<f32>, n: vec3<f32>, origin: vec3<f32>, rays: u32) -> f32 {
    let count = light.target_count;
    let coarse = light.coarse_count;
    var first = 0u;
    var end = select(count, coarse, coarse > 0u);
    // Every target of the round, horizon or not: where none of the cells' aims is above it.
    var all = false;
    var mask: array<u32, 8>;
    loop {
        for (var k = 0u; k < 8u; k += 1u) {
            mask[k] = 0u;
        }
        var some_open = false;
        var some_blocked = false;
        let last = min(end, first + 256u);
        for (var t = first; t < last; t += 1u) {
            let tg = points[light.target_offset + t];
            if (!all && !target_faces(tg, x, n)) {
                continue;
            }
            if (ray_open(tg, origin, rays)) {
                let k = t - first;
                mask[k / 32u] = mask[k / 32u] | (1u << (k % 32u));
                some_open = true;
            } else {
                some_blocked = true;
            }
        }
        if (some_open && !some_blocked) {
            return 1.0;
        }
        if (some_blocked && !some_open) {
            return 0.0;
        }
        if (first == 0u && coarse > 0u && coarse < count) {
            first = coarse;
            end = count;
            continue;
        }
        if (!some_open && !all) {
            all = true;
            continue;
        }
        break;
    }
    if (first == 0u && coarse > 0u) {
        return 0.0;
    }
    var total = 0.0;
    var seen = 0.0;
    let last = min(end, first + 256u);
    for (var t = first; t < last; t += 1u) {
        if (!all && !target_faces(points[light.target_offset + t], x, n)) {
            continue;
        }
        let w = cell_weight(light, t, x, n);
        if (!(w > 0.0)) {
            continue;
        }
        total = f(total + w);
        let k = t - first;
        if ((mask[k / 32u] & (1u << (k % 32u))) != 0u) {
            seen = f(seen + w);
        }
    }
    if (seen > 0.0) {
        return f(seen / total);
    }
    return 0.0;
}

// A light's visibility (the twin's `visible_fraction`): a weighted light's
// `weighted_fraction`, else the open fraction of its shadow targets above the receiver's
// horizon (all of them if none is); 0 where none is open.
fn visible_fraction(light: Light, x: vec3<f32>, n: vec3<f32>, origin: vec3<f32>) -> f32 {
    if (light.weighted == 1u) {
        return weighted_fraction(light, x, n, origin, RAYS_WHOLE);
    }
    var above = 0u;
    for (var t = 0u; t < light.target_count; t += 1u) {
        if (target_faces(points[light.target_offset + t], x, n)) {
            above += 1u;
        }
    }
    var open = 0u;
    for (var t = 0u; t < light.target_count; t += 1u) {
        let tg = points[light.target_offset + t];
        if (above > 0u && !target_faces(tg, x, n)) {
            continue;
        }
        var blocked: bool;
        if (tg.w == 0.0) {
            blocked = any_hit(origin, fv(tg.xyz - origin), SHADOW_T_MAX);
        } else {
            blocked = any_hit(origin, tg.xyz, 3.4028235e38);
        }
        if (!blocked) {
            open += 1u;
        }
    }
    if (open == 0u) {
        return 0.0;
    }
    var considered = light.target_count;
    if (above > 0u) {
        considered = above;
    }
    // Fenced: the product with it must not be reassociated into the division.
    return f(f32(open) / f32(considered));
}

// Keeps the factors of a pair that lit its texel, for the host's record of the light.
fn record(pair: u32, g: f32, v: f32) {
    if (params.term_offset != NO_RECORD) {
        acc[params.term_offset + 2u * pair] = bitcast<u32>(g);
        acc[params.term_offset + 2u * pair + 1u] = bitcast<u32>(v);
    }
}

fn lit_by(e: vec3<f32>) -> bool {
    return e.x > 0.0 || e.y > 0.0 || e.z > 0.0;
}

// One invocation per work item: a texel of the page (its slot) and the list of the
// dispatch's lights that culling left it (`work.rs` on the host decides).
@compute @workgroup_size(64)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>) {
    // Dispatches above 65535 workgroups add a second dimension of rows of 65535 × 64.
    let w = gid.x + gid.y * 4194240u;
    if (w >= params.item_count) {
        return;
    }
    let slot = words[params.item_offset + 4u * w];
    let list = words[params.item_offset + 4u * w + 1u];
    let count = words[params.item_offset + 4u * w + 2u];
    let first_pair = words[params.item_offset + 4u * w + 3u];
    let texel = texels[slot];
    if (texel.valid == 0u || texel.object_id >= params.object_count) {
        return;
    }
    let k = words[texel.object_id];
    if (k == 0xffffffffu) {
        return;
    }
    let inst = instances[k];
    let x = apply_rows(inst.world_from_object, texel.position, 1.0);
    let m = inst.object_from_world;
    let nl = texel.normal;
    let nw = vec3<f32>(
        f(f(f(m[0].x * nl.x) + f(m[1].x * nl.y)) + f(m[2].x * nl.z)),
        f(f(f(m[0].y * nl.x) + f(m[1].y * nl.y)) + f(m[2].y * nl.z)),
        f(f(f(m[0].z * nl.x) + f(m[1].z * nl.y)) + f(m[2].z * nl.z)),
    );
    let len = fsqrt(dot3(nw, nw));
    if (len == 0.0) {
        return;
    }
    let n = fv(nw * (1.0 / len));
    let origin = offset_origin(x, n);
    var evaluated = 0u;
    for (var j = 0u; j < count; j += 1u) {
        // The top bit: culling proved nothing stands between the pair (cull::UNOCCLUDED).
        let entry = words[list + j];
        let l = entry & 0x7fffffffu;
        let unoccluded = (entry >> 31u) == 1u;
        let light = lights[l];
        if (params.visibility_first == 1u) {
            if (!rays_meet_boxes(light, origin)) {
                continue;
            }
            evaluated += 1u;
            let g = geometric(light, x, n);
            let e = light.c.xyz * g;
            if (e.x <= 0.0 && e.y <= 0.0 && e.z <= 0.0) {
                continue;
            }
            // The visible fractions in the old and new epoch (0: none open).
            var v_old = 0.0;
            var v_new = 0.0;
            if (light.weighted == 1u) {
                let v = flipped_weighted(light, x, n, origin);
                if (v.z == 0.0) {
                    continue;
                }
                v_old = v.x;
                v_new = v.y;
            } else {
                let open = flipped_visibility(light, x, n, origin);
                if (open.x == open.y) {
                    continue;
                }
                let count = f32(open.z);
                if (open.x > 0u) {
                    v_old = f(f32(open.x) / count);
                }
                if (open.y > 0u) {
                    v_new = f(f32(open.y) / count);
                }
            }
            // Evaluated again: its new factors replace the old in the host's record.
            if (v_new > 0.0) {
                record(first_pair + j, g, v_new);
                add_fixed_rgb(slot, fv(e * v_new), false);
            } else {
                record(first_pair + j, 0.0, -1.0);
            }
            if (v_old > 0.0) {
                add_fixed_rgb(slot, fv(e * v_old), true);
            }
            continue;
        }
        if (params.box_count > 0u) {
            if (!rays_meet_boxes(light, origin)) {
                continue;
            }
            // Evaluated again: the host replaces the light's old terms here, with nothing
            // unless the pair lights the texel below.
            record(first_pair + j, 0.0, -1.0);
        }
        evaluated += 1u;
        let g = geometric(light, x, n);
        let e = light.c.xyz * g;
        var e_old = vec3<f32>(0.0, 0.0, 0.0);
        var unlit = e.x <= 0.0 && e.y <= 0.0 && e.z <= 0.0;
        if (params.relit == 1u) {
            e_old = points[params.power_offset + l].xyz * g;
            unlit = !lit_by(e) && !lit_by(e_old);
        }
        if (unlit) {
            continue;
        }
        // One call of visible_fraction for both paths (see ray_open); 1 without a ray where
        // nothing can stand between.
        var v = 1.0;
        if (!unoccluded) {
            v = visible_fraction(light, x, n, origin);
        }
        if (v == 0.0) {
            continue;
        }
        record(first_pair + j, g, v);
        if (params.relit == 1u) {
            if (lit_by(e)) {
                add_fixed_rgb(slot, fv(e * v), false);
            }
            if (lit_by(e_old)) {
                add_fixed_rgb(slot, fv(e_old * v), true);
            }
        } else {
            add_fixed_rgb(slot, fv(e * v), light.subtract == 1u);
        }
    }
    acc[slot * SLOT_WORDS + 6u] = acc[slot * SLOT_WORDS + 6u] + evaluated;
}
