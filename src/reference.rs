//! An independent reference for accuracy checks: unbiased Monte Carlo path tracing of
//! irradiance at a point, with next-event estimation towards every light, reporting its
//! standard error.
//!
//! It shares only scene loading ([`SceneState`]) and ray queries ([`SceneBvh`],
//! [`offset_ray_origin`]) with the many-light pipeline: no particle paths, no VPLs, no
//! clusters, no kernel, and its own random numbers (SplitMix64, not the pipeline's Sobol).
//!
//! Estimator. With E(x) the irradiance at x on a diffuse surface of albedo ρ,
//! E(x) = E_lights(x) + ∫ L(x, ω) cosθ dω and L = L_e + ρ/π·E(hit). One sample is the lights
//! sampled explicitly (a point on each aperture, shadow ray) plus one cosine-distributed
//! continuation: π·L_e of the surface it meets plus ρ times that surface's own estimate,
//! recursively, with Russian roulette after three bounces. Emissive surfaces are reached only
//! by continuation rays (no explicit sampling): unbiased, and slower to converge for small
//! emissive surfaces, which is fine for a reference.
//!
//! Light model (the scene's definition, [`crate::scene::light`]): a light's intensity I(ω)
//! (peak candela × profile × colour) leaves its aperture spread uniformly over it, so the
//! irradiance at p is the aperture average of I(ω_y→p)·cosθ_p/|p−y|²; one-sided planar
//! apertures emit towards local −Z only; a sphere emits I(ω) from its disk facing ω; a
//! directional light gives E⊥·cosθ from within its angular radius.

use crate::scene::{Aperture, Intensity, Light, SceneState};
use crate::trace::{offset_ray_origin, Ray, SceneBvh};
use glam::{Vec2, Vec3};
use std::f32::consts::PI;

/// A mean with its standard error, per channel (lx).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    pub mean: Vec3,
    pub std_error: Vec3,
    pub samples: u32,
}

/// SplitMix64: the reference's own random numbers.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn basis(n: Vec3) -> (Vec3, Vec3) {
    let t = if n.x.abs() < 0.9 { Vec3::X } else { Vec3::Y };
    let t = t.cross(n).normalize();
    (t, n.cross(t))
}

/// What the reference should include.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Light arriving straight from the lights (no bounce, no emissive surfaces).
    Direct,
    /// Everything: lights, emissive surfaces and every bounce.
    Total,
}

/// The reference estimator over one scene state.
pub struct Reference<'a> {
    state: &'a SceneState,
    bvh: &'a SceneBvh,
    scale: f32,
}

impl<'a> Reference<'a> {
    pub fn new(state: &'a SceneState, bvh: &'a SceneBvh) -> Reference<'a> {
        let b = state.bounds();
        let scale = if b.is_empty() {
            1.0
        } else {
            b.diagonal().length().max(1e-6)
        };
        Reference { state, bvh, scale }
    }

    /// Irradiance at `p` on a surface facing `n`, from `samples` independent samples.
    pub fn irradiance(&self, p: Vec3, n: Vec3, part: Part, samples: u32, seed: u64) -> Estimate {
        let n = n.normalize_or_zero();
        let mut rng = Rng(seed ^ 0x5DEECE66D);
        let (mut sum, mut sq) = (glam::DVec3::ZERO, glam::DVec3::ZERO);
        let samples = samples.max(2);
        for _ in 0..samples {
            let e = self.sample(p, n, part, 0, &mut rng).as_dvec3();
            sum += e;
            sq += e * e;
        }
        let k = samples as f64;
        let mean = sum / k;
        let var = ((sq / k - mean * mean) * (k / (k - 1.0))).max(glam::DVec3::ZERO);
        Estimate {
            mean: mean.as_vec3(),
            std_error: (var / k).map(f64::sqrt).as_vec3(),
            samples,
        }
    }

    /// One sample of E at (p, n).
    fn sample(&self, p: Vec3, n: Vec3, part: Part, depth: u32, rng: &mut Rng) -> Vec3 {
        let mut e = Vec3::ZERO;
        for light in self.state.lights.values() {
            e += self.light_sample(light, p, n, rng);
        }
        if part == Part::Direct || depth > 64 {
            return e;
        }
        // Continuation: cosine-distributed direction; the pdf cosθ/π cancels to π·L.
        let (u1, u2) = (rng.next_f32(), rng.next_f32());
        let r = u1.sqrt();
        let phi = 2.0 * PI * u2;
        let (t, b) = basis(n);
        let dir = (t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt())
            .normalize();
        let origin = offset_ray_origin(p, n);
        let Some(hit) = self.bvh.closest_hit(&Ray::new(origin, dir, f32::INFINITY)) else {
            return e;
        };
        let Some(object) = self.state.objects.get(&hit.object) else {
            return e;
        };
        let Some(mesh) = self.state.meshes.get(&object.mesh) else {
            return e;
        };
        let [a, b2, c] = mesh
            .triangle_positions(hit.triangle as usize)
            .map(|q| object.transform.transform_point3(q));
        let geometric = (b2 - a).cross(c - a).normalize_or_zero();
        let back = geometric.dot(dir) > 0.0;
        let Some(material) = self.state.triangle_material(object, hit.triangle as usize) else {
            return e;
        };
        if back && !material.double_sided {
            return e;
        }
        let x = a * (1.0 - hit.u - hit.v) + b2 * hit.u + c * hit.v;
        let nx = if back { -geometric } else { geometric };
        e += PI * material.emission;
        let albedo = material.albedo.clamp(Vec3::ZERO, Vec3::ONE);
        let mut weight = albedo;
        if depth >= 3 {
            let survive = albedo.max_element().clamp(0.05, 0.95);
            if rng.next_f32() >= survive {
                return e;
            }
            weight /= survive;
        }
        if weight.max_element() <= 0.0 {
            return e;
        }
        e + weight * self.sample(x, nx, Part::Total, depth + 1, rng)
    }

    fn visible(&self, p: Vec3, n: Vec3, to: Vec3) -> bool {
        let origin = offset_ray_origin(p, n);
        let d = to - origin;
        let len = d.length();
        if len <= 0.0 {
            return true;
        }
        // Stop short of the light's own point by a hair of the scene's size.
        let t_max = (len - 1e-6 * self.scale).max(0.0);
        !self.bvh.any_hit(&Ray::new(origin, d / len, t_max))
    }

    /// One sample of one light's irradiance at (p, n), visibility included.
    fn light_sample(&self, light: &Light, p: Vec3, n: Vec3, rng: &mut Rng) -> Vec3 {
        let colour = light.color;
        if let Aperture::Directional { angular_radius } = light.aperture {
            let Intensity::Lux(lux) = light.intensity else {
                return Vec3::ZERO;
            };
            // A direction within the sun's disk, uniform in solid angle.
            let towards = -light.direction();
            let cos_max = angular_radius.cos();
            let cos_t = 1.0 - rng.next_f32() * (1.0 - cos_max);
            let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
            let phi = 2.0 * PI * rng.next_f32();
            let (t, b) = basis(towards);
            let w =
                (towards * cos_t + t * (sin_t * phi.cos()) + b * (sin_t * phi.sin())).normalize();
            let cos_r = n.dot(w);
            if cos_r <= 0.0 {
                return Vec3::ZERO;
            }
            let origin = offset_ray_origin(p, n);
            if self.bvh.any_hit(&Ray::new(origin, w, f32::INFINITY)) {
                return Vec3::ZERO;
            }
            return colour * lux * cos_r;
        }
        let Some(peak) = light.peak_candela() else {
            return Vec3::ZERO;
        };
        let inverse = light.rotation.inverse();
        // A point y on the aperture (world) and whether it emits towards p.
        let local = |v: Vec2| light.position + light.rotation * Vec3::new(v.x, v.y, 0.0);
        let y = match &light.aperture {
            Aperture::Point => light.position,
            Aperture::Rectangle { width, height } => local(Vec2::new(
                (rng.next_f32() - 0.5) * width,
                (rng.next_f32() - 0.5) * height,
            )),
            Aperture::Disk { radius } => {
                let r = radius * rng.next_f32().sqrt();
                let phi = 2.0 * PI * rng.next_f32();
                local(Vec2::new(r * phi.cos(), r * phi.sin()))
            }
            Aperture::Polygon { vertices } => local(polygon_point(vertices, rng)),
            Aperture::Sphere { radius } => {
                // On the disk of the sphere facing p, lifted onto the sphere.
                let d = (p - light.position).normalize_or_zero();
                let r = rng.next_f32().sqrt();
                let phi = 2.0 * PI * rng.next_f32();
                let (t, b) = basis(d);
                let (x, yy) = (r * phi.cos(), r * phi.sin());
                let z = (1.0 - x * x - yy * yy).max(0.0).sqrt();
                light.position + (t * x + b * yy + d * z) * *radius
            }
            Aperture::Directional { .. } => unreachable!("handled above"),
        };
        let to_p = p - y;
        let d2 = to_p.length_squared();
        if d2 <= 0.0 {
            return Vec3::ZERO;
        }
        let w = to_p / d2.sqrt();
        let local_dir = inverse * w;
        let planar = matches!(
            light.aperture,
            Aperture::Rectangle { .. } | Aperture::Disk { .. } | Aperture::Polygon { .. }
        );
        if planar && local_dir.z >= 0.0 {
            return Vec3::ZERO;
        }
        let cos_r = n.dot(-w);
        if cos_r <= 0.0 {
            return Vec3::ZERO;
        }
        let intensity = peak as f32 * light.profile.relative_intensity(local_dir);
        if intensity <= 0.0 || !self.visible(p, n, y) {
            return Vec3::ZERO;
        }
        // The KHR_lights_punctual window, by the distance from the light's position.
        let window = crate::scene::light::range_window(
            (p - light.position).length_squared(),
            crate::virtual_light::inverse_range2(light.range),
        );
        colour * (intensity * cos_r / d2 * window)
    }
}

/// A uniform point in a simple polygon: a fan triangle chosen by area, then a uniform point
/// in it (convex polygons; a concave one is sampled by its signed fan, which is exact where
/// the fan covers it once).
fn polygon_point(vertices: &[Vec2], rng: &mut Rng) -> Vec2 {
    let tri = |i: usize| {
        let (a, b, c) = (vertices[0], vertices[i], vertices[i + 1]);
        ((b - a).perp_dot(c - a) * 0.5).abs()
    };
    let total: f32 = (1..vertices.len() - 1).map(tri).sum();
    let mut pick = rng.next_f32() * total;
    let mut i = 1;
    while i < vertices.len() - 2 && pick > tri(i) {
        pick -= tri(i);
        i += 1;
    }
    let (mut u, mut v) = (rng.next_f32(), rng.next_f32());
    if u + v > 1.0 {
        (u, v) = (1.0 - u, 1.0 - v);
    }
    let (a, b, c) = (vertices[0], vertices[i], vertices[i + 1]);
    a + (b - a) * u + (c - a) * v
}
