//! Tracing one path, or the part of it after a given surface hit, through one scene state.
//!
//! The same function makes a fresh path and re-traces the changed suffix of a stored one, so
//! the two agree bit for bit: every number a hit needs comes from the path's QMC sampler at
//! that hit's dimensions, every energy from the same arithmetic in the same order.

use super::emitter::luminance;
use super::qmc::{cosine_hemisphere, HitDimension, PathSampler, MAX_HITS};
use super::{PathEnd, Vertex};
use crate::scene::SceneState;
use crate::trace::{offset_ray_origin, Hit, Ray, SceneBvh};
use glam::Vec3;

/// The scene a path is traced in, and how many hits it may make.
pub struct TraceScene<'a> {
    pub state: &'a SceneState,
    pub bvh: &'a SceneBvh,
    /// Surface hits traced per path: `max(bounces, 1)`, at most [`MAX_HITS`]. The first hit
    /// is traced even with zero bounces: it is where the direct light lands, which the
    /// balancing of direct virtual lights needs.
    pub hit_limit: usize,
}

/// Rays cast by a trace (emission segments and scattered segments are counted apart, so tests
/// can tell that a scene of black surfaces does no indirect work).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RayCount {
    pub emission: u64,
    pub bounce: u64,
}

/// Where a (part of a) path starts: the segment towards surface hit `hit`.
#[derive(Clone, Copy, Debug)]
pub struct SegmentStart {
    pub hit: usize,
    pub origin: Vec3,
    pub direction: Vec3,
    /// RGB energy the path carries along this segment.
    pub power: Vec3,
    /// For a ranged light's first segment, its [`super::emitter::Emission::window`]: the
    /// energy arriving at the hit is windowed by its distance from the light.
    pub window: Option<(Vec3, f32)>,
}

/// The energy `power` a segment carries as it arrives at `hit`: windowed by the distance
/// from a ranged light for its first segment ([`SegmentStart::window`]).
pub fn arriving(power: Vec3, window: Option<(Vec3, f32)>, hit: Vec3) -> Vec3 {
    match window {
        Some((light, inverse_range2)) => {
            power
                * crate::scene::light::range_window((hit - light).length_squared(), inverse_range2)
        }
        None => power,
    }
}

/// Surface properties at a hit as the current scene defines them.
pub struct Surface {
    /// Geometric normal facing the side the path arrived from.
    pub normal: Vec3,
    /// Diffuse reflectance of that side (zero for the back of a one-sided material).
    pub albedo: Vec3,
}

/// Reflectance and facing normal of `hit` for a ray travelling along `direction`.
pub fn surface_at(
    state: &SceneState,
    object: crate::scene::ObjectId,
    triangle: u32,
    direction: Vec3,
) -> Option<Surface> {
    let [a, b, c] = state.world_triangle(object, triangle)?;
    let object = state.objects.get(&object)?;
    let geometric = (b - a).cross(c - a).normalize_or_zero();
    let back = geometric.dot(direction) > 0.0;
    let normal = if back { -geometric } else { geometric };
    let albedo = match state.triangle_material(object, triangle as usize) {
        Some(m) if m.double_sided || !back => m.albedo.clamp(Vec3::ZERO, Vec3::ONE),
        _ => Vec3::ZERO,
    };
    Some(Surface { normal, albedo })
}

/// Reflectance of a hit's side given the stored facing normal (the back side is the one whose
/// wound normal points away from it).
pub fn albedo_at(state: &SceneState, v: &Vertex) -> Vec3 {
    surface_at(state, v.object, v.triangle, -v.normal).map_or(Vec3::ZERO, |s| s.albedo)
}

/// The Russian roulette probability of continuing at a surface of reflectance `albedo`:
/// its luminance, so a path keeps its luminous energy in expectation and a colour or
/// intensity change of the light never flips a decision.
pub fn continue_probability(albedo: Vec3) -> f32 {
    luminance(albedo).clamp(0.0, 1.0)
}

/// What a path does after reaching hit `k` with `power`, at a surface of `albedo`.
pub enum Scatter {
    /// Continues with this power and direction.
    Continue { power: Vec3, direction: Vec3 },
    /// Stops: absorbed by Russian roulette, or it would continue but the hit limit is reached.
    Stop(PathEnd),
}

/// The flux a hit reflects, and its Russian roulette decision.
pub fn scatter(sampler: &PathSampler, hit: usize, vertex: &Vertex, hit_limit: usize) -> Scatter {
    let q = vertex.albedo;
    let continues = q > 0.0 && sampler.hit(hit, HitDimension::RussianRoulette) < q;
    if !continues {
        return Scatter::Stop(PathEnd::Absorbed);
    }
    if hit + 1 >= hit_limit.min(MAX_HITS) {
        return Scatter::Stop(PathEnd::Capped);
    }
    Scatter::Continue {
        power: vertex.flux / q,
        direction: cosine_hemisphere(
            vertex.normal,
            sampler.hit(hit, HitDimension::DirectionU),
            sampler.hit(hit, HitDimension::DirectionV),
        ),
    }
}

/// The vertex a hit makes for a path arriving with `power` along `ray`.
pub fn vertex_at(state: &SceneState, ray: &Ray, hit: &Hit, power: Vec3) -> Vertex {
    let position = ray.origin + ray.direction * hit.t;
    let surface = surface_at(state, hit.object, hit.triangle, ray.direction).unwrap_or(Surface {
        normal: -ray.direction,
        albedo: Vec3::ZERO,
    });
    Vertex {
        position,
        normal: surface.normal,
        t: hit.t,
        object: hit.object,
        triangle: hit.triangle,
        flux: power * surface.albedo,
        albedo: continue_probability(surface.albedo),
    }
}

/// The origin of the segment leaving `v`.
pub fn leave(v: &Vertex) -> Vec3 {
    offset_ray_origin(v.position, v.normal)
}

/// Traces from `start` to the end of the path, appending its hits to `out`.
pub fn trace_from(
    scene: &TraceScene,
    sampler: &PathSampler,
    start: SegmentStart,
    out: &mut Vec<Vertex>,
    rays: &mut RayCount,
) -> PathEnd {
    let mut window = start.window;
    let SegmentStart {
        mut hit,
        mut origin,
        mut direction,
        mut power,
        ..
    } = start;
    loop {
        if hit == 0 {
            rays.emission += 1;
        } else {
            rays.bounce += 1;
        }
        let ray = Ray::new(origin, direction, f32::INFINITY);
        let Some(h) = scene.bvh.closest_hit(&ray) else {
            return PathEnd::Escaped;
        };
        let at = ray.origin + ray.direction * h.t;
        let v = vertex_at(scene.state, &ray, &h, arriving(power, window.take(), at));
        out.push(v);
        match scatter(sampler, hit, &v, scene.hit_limit) {
            Scatter::Stop(end) => return end,
            Scatter::Continue {
                power: p,
                direction: d,
            } => {
                origin = leave(&v);
                direction = d;
                power = p;
                hit += 1;
            }
        }
    }
}
