//! Emitters: every source of light paths (each light, and each object with emissive
//! triangles), with its luminous flux and a sampler of emission points and directions.
//!
//! An emitter's *shape* (everything that decides where path `i` starts and where it goes) is
//! kept apart from its *power* (flux and colour). When an edit leaves the shape equal, the
//! emitter's paths start exactly as before and only their energy is rescaled; when the shape
//! changes, every one of its paths must be traced again.

use super::profile::ProfileSampler;
use super::qmc::{self, concentric_disk, triangle_point, EmissionDimension, PathSampler};
use crate::scene::light::{Aperture, EmissionProfile, Light};
use crate::scene::{LightId, ObjectId, SceneState, LUMINANCE_WEIGHTS};
use crate::trace::offset_ray_origin;
use crate::virtual_light::inverse_range2;
use glam::{Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

/// What emits a set of paths.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(tag = "kind", content = "id", rename_all = "snake_case")]
pub enum EmitterId {
    Light(LightId),
    /// An object whose materials emit (an emissive mesh).
    Surface(ObjectId),
}

impl EmitterId {
    /// Seed of the emitter's QMC sequences: distinct emitters draw independent numbers.
    pub fn seed(&self) -> u32 {
        match *self {
            EmitterId::Light(l) => qmc::hash(l.0.wrapping_mul(2)),
            EmitterId::Surface(o) => qmc::hash(o.0.wrapping_mul(2).wrapping_add(1)),
        }
    }
}

impl std::fmt::Display for EmitterId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EmitterId::Light(l) => write!(f, "light {l}"),
            EmitterId::Surface(o) => write!(f, "emissive object {o}"),
        }
    }
}

/// Where path `i` of an emitter starts.
#[derive(Clone, Copy, Debug)]
pub struct Emission {
    pub origin: Vec3,
    pub direction: Vec3,
    /// Colour of the path's energy, normalized to luminance 1.
    pub chroma: Vec3,
    /// A ranged light's (position, 1/range²): the energy reaching the first hit is windowed
    /// by [`crate::scene::light::range_window`] of its distance from the position.
    pub window: Option<(Vec3, f32)>,
}

/// Everything that decides where an emitter's paths start and go.
#[derive(Clone, Debug, PartialEq)]
pub enum EmissionShape {
    /// A point, with its profile in the light frame and its KHR_lights_punctual range.
    Point {
        position: Vec3,
        rotation: Quat,
        profile: ProfileSampler,
        range: Option<f32>,
    },
    /// A sphere seen with the same projected disk from every direction.
    Sphere {
        center: Vec3,
        radius: f32,
        rotation: Quat,
        profile: ProfileSampler,
        range: Option<f32>,
    },
    /// A planar aperture (rectangle, disk or polygon) in the light's local XY plane.
    Planar {
        position: Vec3,
        rotation: Quat,
        aperture: PlanarAperture,
        profile: ProfileSampler,
    },
    /// Parallel light through a disk that covers the scene.
    Directional {
        direction: Vec3,
        rotation: Quat,
        cos_angular_radius: f32,
        disk_center: Vec3,
        disk_radius: f32,
    },
    /// Emissive triangles of an object, picked by area × luminance.
    Surface(SurfaceShape),
}

/// A planar light aperture, sampled uniformly by area.
#[derive(Clone, Debug, PartialEq)]
pub enum PlanarAperture {
    Rectangle {
        width: f32,
        height: f32,
    },
    Disk {
        radius: f32,
    },
    /// Triangles of the polygon (ear-clipped) and their cumulative area fractions.
    Triangles {
        triangles: Vec<[Vec2; 3]>,
        cdf: Vec<f64>,
    },
}

/// The emissive triangles of one object in world space.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceShape {
    /// World corners of each emitting side, the side's outward normal, and its chroma.
    pub sides: Vec<EmittingSide>,
    /// Cumulative (area × luminance) fractions over `sides`.
    pub cdf: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct EmittingSide {
    pub corners: [Vec3; 3],
    pub normal: Vec3,
    pub chroma: Vec3,
}

/// One source of paths, as it is in one scene state.
#[derive(Clone, Debug, PartialEq)]
pub struct Emitter {
    pub id: EmitterId,
    pub shape: EmissionShape,
    /// Luminous flux in lm.
    pub flux: f64,
    /// Colour of the emitted energy normalized to luminance 1 (lights; surfaces carry it per
    /// side).
    pub chroma: Vec3,
    /// The intensity profile (Lambertian for emissive surfaces); its sampler is in `shape`.
    pub profile: EmissionProfile,
}

/// Luminance of a linear RGB triple.
pub fn luminance(c: Vec3) -> f32 {
    c.dot(LUMINANCE_WEIGHTS)
}

fn chroma_of(c: Vec3) -> Vec3 {
    let l = luminance(c);
    if l > 0.0 {
        c / l
    } else {
        Vec3::ZERO
    }
}

/// The disk a directional light shines through: perpendicular to the light, covering the
/// scene bounds, with its radius rounded up to a power of two and its centre snapped to a
/// grid of an eighth of it, so that edits well inside the scene do not move it (and so do
/// not invalidate every path of the sun).
pub fn directional_disk(scene_min: Vec3, scene_max: Vec3, direction: Vec3) -> (Vec3, f32) {
    if scene_min.x > scene_max.x {
        return (Vec3::ZERO, 1.0);
    }
    let center = (scene_min + scene_max) * 0.5;
    let radius = ((scene_max - scene_min).length() * 0.5).max(1e-3);
    // Snapped to steps of 2^(1/4) (a small edit keeps the disk, and with it every sun path),
    // with 12% to spare for the snapped centre (≤ √3/2 · radius/16 off). Steps of 2 with 25%
    // to spare made the disk up to 2.5× the scene's radius: on a 40 m courtyard 89% of the
    // sun's paths missed the scene, and its ground held 7 VPLs per m² at 100,000 paths.
    let snapped_radius = (((radius * 1.12).log2() * 4.0).ceil() / 4.0).exp2();
    let grid = snapped_radius / 16.0;
    let snapped_center = (center / grid).round() * grid;
    (
        snapped_center - direction * (2.0 * snapped_radius),
        snapped_radius,
    )
}

impl Emitter {
    /// The emitter of a light, or None where it emits nothing.
    pub fn of_light(id: LightId, light: &Light, scene_bounds: (Vec3, Vec3)) -> Option<Emitter> {
        let chroma = chroma_of(light.color);
        let profile = || ProfileSampler::new(&light.profile);
        let (shape, flux) = match &light.aperture {
            Aperture::Point => (
                EmissionShape::Point {
                    position: light.position,
                    rotation: light.rotation,
                    profile: profile(),
                    range: light.range,
                },
                light.luminous_flux()?,
            ),
            Aperture::Sphere { radius } => (
                EmissionShape::Sphere {
                    center: light.position,
                    radius: *radius,
                    rotation: light.rotation,
                    profile: profile(),
                    range: light.range,
                },
                light.luminous_flux()?,
            ),
            Aperture::Rectangle { width, height } => (
                planar(
                    light,
                    PlanarAperture::Rectangle {
                        width: *width,
                        height: *height,
                    },
                ),
                light.luminous_flux()?,
            ),
            Aperture::Disk { radius } => (
                planar(light, PlanarAperture::Disk { radius: *radius }),
                light.luminous_flux()?,
            ),
            Aperture::Polygon { vertices } => {
                let triangles = ear_clip(vertices);
                let cdf = cumulative(triangles.iter().map(|t| tri_area_2d(t) as f64));
                if cdf.is_empty() {
                    return None;
                }
                (
                    planar(light, PlanarAperture::Triangles { triangles, cdf }),
                    light.luminous_flux()?,
                )
            }
            Aperture::Directional { angular_radius } => {
                let direction = light.direction();
                let (disk_center, disk_radius) =
                    directional_disk(scene_bounds.0, scene_bounds.1, direction);
                let lux = light.intensity.value() as f64;
                (
                    EmissionShape::Directional {
                        direction,
                        rotation: light.rotation,
                        cos_angular_radius: angular_radius.cos(),
                        disk_center,
                        disk_radius,
                    },
                    lux * std::f64::consts::PI * (disk_radius as f64).powi(2),
                )
            }
        };
        let flux = flux * luminance(light.color) as f64;
        (flux.is_finite() && flux > 0.0).then_some(Emitter {
            id: EmitterId::Light(id),
            shape,
            flux,
            chroma,
            profile: light.profile.clone(),
        })
    }

    /// The emitter of an object's emissive triangles, or None where it has none.
    pub fn of_surface(id: ObjectId, state: &SceneState) -> Option<Emitter> {
        let object = state.objects.get(&id)?;
        let mesh = state.meshes.get(&object.mesh)?;
        let mut sides = Vec::new();
        let mut weights = Vec::new();
        let mut flux = 0.0f64;
        for t in 0..mesh.triangles.len() {
            let Some(m) = state.triangle_material(object, t) else {
                continue;
            };
            if !m.is_emissive() {
                continue;
            }
            let corners = mesh
                .triangle_positions(t)
                .map(|p| object.transform.transform_point3(p));
            let cross = (corners[1] - corners[0]).cross(corners[2] - corners[0]);
            let area = 0.5 * cross.length();
            let lum = luminance(m.emission);
            if !(area > 0.0 && lum > 0.0) {
                continue;
            }
            let normal = cross.normalize();
            let side_count = if m.double_sided { 2 } else { 1 };
            for side in 0..side_count {
                let n = if side == 0 { normal } else { -normal };
                sides.push(EmittingSide {
                    corners,
                    normal: n,
                    chroma: chroma_of(m.emission),
                });
                let w = std::f64::consts::PI * area as f64 * lum as f64;
                weights.push(w);
                flux += w;
            }
        }
        let cdf = cumulative(weights.into_iter());
        (!cdf.is_empty() && flux.is_finite()).then_some(Emitter {
            id: EmitterId::Surface(id),
            shape: EmissionShape::Surface(SurfaceShape { sides, cdf }),
            flux,
            chroma: Vec3::ONE,
            profile: EmissionProfile::Lambertian,
        })
    }

    /// The emitting triangle side a surface emitter's path starts from (None for lights).
    pub fn surface_side(&self, sampler: &PathSampler) -> Option<usize> {
        match &self.shape {
            EmissionShape::Surface(surface) => Some(pick(
                &surface.cdf,
                sampler.emission(EmissionDimension::Element),
            )),
            _ => None,
        }
    }

    /// Where path `path` starts: the same point, direction and colour for the same shape.
    pub fn emit(&self, sampler: &PathSampler) -> Emission {
        let e = |d| sampler.emission(d);
        let direction_of = |profile: &ProfileSampler, rotation: Quat| {
            rotation
                * profile.sample(
                    e(EmissionDimension::DirectionU),
                    e(EmissionDimension::DirectionV),
                    e(EmissionDimension::DirectionCell),
                )
        };
        match &self.shape {
            EmissionShape::Point {
                position,
                rotation,
                profile,
                range,
            } => Emission {
                origin: *position,
                direction: direction_of(profile, *rotation).normalize(),
                chroma: self.chroma,
                window: range.map(|r| (*position, inverse_range2(Some(r)))),
            },
            EmissionShape::Sphere {
                center,
                radius,
                rotation,
                profile,
                range,
            } => {
                // Every direction sees the sphere as a disk of the same area: start on the
                // half facing the direction, uniformly over that projected disk.
                let d = direction_of(profile, *rotation).normalize();
                let (x, y) = concentric_disk(
                    e(EmissionDimension::PositionU),
                    e(EmissionDimension::PositionV),
                );
                let (t, b) = qmc::orthonormal_basis(d);
                let z = (1.0 - x * x - y * y).max(0.0).sqrt();
                Emission {
                    origin: *center + (t * x + b * y + d * z) * *radius,
                    direction: d,
                    chroma: self.chroma,
                    window: range.map(|r| (*center, inverse_range2(Some(r)))),
                }
            }
            EmissionShape::Planar {
                position,
                rotation,
                aperture,
                profile,
            } => {
                let (u, v) = (
                    e(EmissionDimension::PositionU),
                    e(EmissionDimension::PositionV),
                );
                let local = match aperture {
                    PlanarAperture::Rectangle { width, height } => {
                        Vec2::new((u - 0.5) * width, (v - 0.5) * height)
                    }
                    PlanarAperture::Disk { radius } => {
                        let (x, y) = concentric_disk(u, v);
                        Vec2::new(x, y) * *radius
                    }
                    PlanarAperture::Triangles { triangles, cdf } => {
                        let k = pick(cdf, e(EmissionDimension::Element));
                        let [a, b, c] = triangles[k];
                        triangle_point([a.extend(0.0), b.extend(0.0), c.extend(0.0)], u, v)
                            .truncate()
                    }
                };
                Emission {
                    origin: *position + *rotation * local.extend(0.0),
                    direction: direction_of(profile, *rotation).normalize(),
                    chroma: self.chroma,
                    window: None,
                }
            }
            EmissionShape::Directional {
                direction,
                rotation,
                cos_angular_radius,
                disk_center,
                disk_radius,
            } => {
                let (x, y) = concentric_disk(
                    e(EmissionDimension::PositionU),
                    e(EmissionDimension::PositionV),
                );
                let (t, b) = qmc::orthonormal_basis(*direction);
                // Uniform within the sun's cone about the light axis.
                let mu =
                    1.0 - e(EmissionDimension::DirectionU) * (1.0 - cos_angular_radius.min(1.0));
                let s = (1.0 - mu * mu).max(0.0).sqrt();
                let phi = 2.0 * PI * e(EmissionDimension::DirectionV);
                let local = Vec3::new(s * phi.cos(), s * phi.sin(), -mu);
                Emission {
                    origin: *disk_center + (t * x + b * y) * *disk_radius,
                    direction: (*rotation * local).normalize(),
                    chroma: self.chroma,
                    window: None,
                }
            }
            EmissionShape::Surface(surface) => {
                let k = pick(&surface.cdf, e(EmissionDimension::Element));
                let side = &surface.sides[k];
                let p = triangle_point(
                    side.corners,
                    e(EmissionDimension::PositionU),
                    e(EmissionDimension::PositionV),
                );
                Emission {
                    origin: offset_ray_origin(p, side.normal),
                    direction: qmc::cosine_hemisphere(
                        side.normal,
                        e(EmissionDimension::DirectionU),
                        e(EmissionDimension::DirectionV),
                    ),
                    chroma: side.chroma,
                    window: None,
                }
            }
        }
    }
}

fn planar(light: &Light, aperture: PlanarAperture) -> EmissionShape {
    EmissionShape::Planar {
        position: light.position,
        rotation: light.rotation,
        aperture,
        profile: ProfileSampler::new(&light.profile),
    }
}

/// Index of the entry of a normalized cumulative distribution that `u` falls in.
pub fn pick(cdf: &[f64], u: f32) -> usize {
    cdf.partition_point(|&c| c <= u as f64).min(cdf.len() - 1)
}

/// Normalized cumulative sums of non-negative weights (empty when they sum to zero).
fn cumulative(weights: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut total = 0.0;
    let mut out: Vec<f64> = weights
        .map(|w| {
            total += w;
            total
        })
        .collect();
    if !(total > 0.0 && total.is_finite()) {
        return Vec::new();
    }
    out.iter_mut().for_each(|c| *c /= total);
    out
}

fn tri_area_2d(t: &[Vec2; 3]) -> f32 {
    0.5 * (t[1] - t[0]).perp_dot(t[2] - t[0]).abs()
}

/// Triangulates a simple polygon (either winding) by ear clipping.
pub fn ear_clip(vertices: &[Vec2]) -> Vec<[Vec2; 3]> {
    let mut idx: Vec<usize> = (0..vertices.len()).collect();
    let orientation = crate::scene::light::polygon_area(vertices).signum();
    let mut out = Vec::new();
    let convex = |a: Vec2, b: Vec2, c: Vec2| (b - a).perp_dot(c - b) * orientation > 0.0;
    let inside = |p: Vec2, a: Vec2, b: Vec2, c: Vec2| {
        let d1 = (b - a).perp_dot(p - a) * orientation;
        let d2 = (c - b).perp_dot(p - b) * orientation;
        let d3 = (a - c).perp_dot(p - c) * orientation;
        d1 >= 0.0 && d2 >= 0.0 && d3 >= 0.0
    };
    let mut guard = 0;
    while idx.len() > 3 && guard < vertices.len() * vertices.len() {
        guard += 1;
        let n = idx.len();
        let mut clipped = false;
        for k in 0..n {
            let (ia, ib, ic) = (idx[(k + n - 1) % n], idx[k], idx[(k + 1) % n]);
            let (a, b, c) = (vertices[ia], vertices[ib], vertices[ic]);
            if !convex(a, b, c) {
                continue;
            }
            let blocked = idx
                .iter()
                .filter(|&&j| j != ia && j != ib && j != ic)
                .any(|&j| inside(vertices[j], a, b, c));
            if !blocked {
                out.push([a, b, c]);
                idx.remove(k);
                clipped = true;
                break;
            }
        }
        if !clipped {
            // Degenerate (collinear or self-touching) remainder: fan what is left.
            break;
        }
    }
    for k in 1..idx.len().saturating_sub(1) {
        out.push([vertices[idx[0]], vertices[idx[k]], vertices[idx[k + 1]]]);
    }
    out.retain(|t| tri_area_2d(t) > 0.0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ear_clipping_covers_a_concave_polygon() {
        // An L shape of area 3, counter-clockwise and clockwise.
        let l = [
            Vec2::new(0.0, 0.0),
            Vec2::new(2.0, 0.0),
            Vec2::new(2.0, 1.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(1.0, 2.0),
            Vec2::new(0.0, 2.0),
        ];
        for poly in [l.to_vec(), l.iter().rev().copied().collect::<Vec<_>>()] {
            let tris = ear_clip(&poly);
            assert_eq!(tris.len(), 4);
            let area: f32 = tris.iter().map(tri_area_2d).sum();
            assert!((area - 3.0).abs() < 1e-5);
            // No triangle covers the notch at (1.5, 1.5).
            let notch = Vec2::new(1.5, 1.5);
            for t in &tris {
                let s = |a: Vec2, b: Vec2| (b - a).perp_dot(notch - a);
                let (d1, d2, d3) = (s(t[0], t[1]), s(t[1], t[2]), s(t[2], t[0]));
                let inside =
                    (d1 > 0.0 && d2 > 0.0 && d3 > 0.0) || (d1 < 0.0 && d2 < 0.0 && d3 < 0.0);
                assert!(!inside);
            }
        }
    }

    #[test]
    fn directional_disk_covers_the_scene_and_ignores_small_changes() {
        let d = Vec3::new(0.2, -1.0, 0.1).normalize();
        let (c, r) = directional_disk(Vec3::splat(-5.0), Vec3::splat(5.0), d);
        assert!(r >= 5.0 * 3f32.sqrt());
        // The whole bounding sphere lies in front of the disk.
        assert!((Vec3::ZERO - c).dot(d) > 5.0 * 3f32.sqrt());
        let (c2, r2) = directional_disk(Vec3::splat(-5.0), Vec3::new(5.0, 5.1, 5.0), d);
        assert_eq!((c, r), (c2, r2));
    }
}
