//! Virtual lights and the irradiance each kind gives a receiver (paper Sections 3.2, 3.4).
//!
//! This module is the one specification of light arriving at a texel: the CPU accumulation
//! and the WGSL kernels evaluate exactly these formulas with these constants and clamps.
//!
//! | kind | formula | clamps and biases |
//! |---|---|---|
//! | `Point` (point, sphere, and small patches of non-Lambertian area lights) | E = I(ω)·max(0, n·ω)/d² · w(d), w the KHR_lights_punctual range window clamp(1 − (d/range)⁴, 0, 1) (1 without a range) | d² ≥ max(`min_distance`², [`MIN_POINT_DISTANCE_SQ`]): a sphere light never gets closer than its radius; a true point touching a surface is finite but bright |
//! | `Directional` | E = E⊥·max(0, −n·dir) | none |
//! | `Polygon` (Lambertian, one-sided) | Lambert's formula E = L/2·Σ θᵢ (n·γᵢ) over the polygon clipped to the receiver's horizon | receivers behind or in the emitter's plane get 0 (in it: facing the emitter's way within 0.8° and within 2⁻¹⁶·(1 + max\|x\|) of the plane); a vertex coinciding with the receiver is skipped |
//! | `Disk` (Lambertian, one-sided) | closed form (light vector of a disk, axial + radial configuration factors) when the disk is wholly above the horizon; else the contour integral of the part above it (chord exact, arc by 64-point Gauss–Legendre) | receivers behind or in the emitter's plane get 0 |
//!
//! There is no 1/d² singularity for polygons and disks: both integrate the emitter's area, so
//! a receiver touching the emitter gets at most π·L (the radiance of the emitter), which is
//! how clustered VPLs avoid the spikes of point VPLs.

mod cells;

pub use cells::{
    grid_for, ShadowCell, CLUSTER_GRIDS, MAX_CELL_CORNERS, MAX_CLUSTER_GRID, MAX_DETECTOR_CORNERS,
    MAX_GRID,
};

use crate::scene::light::EmissionProfile;
use glam::{Quat, Vec3};
use std::f64::consts::PI;

/// Most vertices a polygonal virtual light has (a rectangle clipped by a box: 4 + 6).
pub const MAX_POLYGON_VERTICES: usize = 10;
/// 1/range² of a KHR_lights_punctual range, 0 for none (the kernel's packed form).
pub fn inverse_range2(range: Option<f32>) -> f32 {
    range.map_or(0.0, |r| 1.0 / (r * r))
}

/// Smallest squared distance (m²) a point light is evaluated at: 1 µm.
pub const MIN_POINT_DISTANCE_SQ: f32 = 1e-12;

/// Points on real surfaces that the shadow rays of a clustered area light aim at, instead of
/// points on its shape. A cluster's polygon or disk is an approximation that can reach past
/// the surface its VPLs lie on (a polygon grown by half the VPL spacing overhangs a wall's
/// edge by millimetres); rays aimed at the overhang miss every wall, so a light shut in a
/// closed box would shine out of it. Aiming at the VPLs themselves makes visibility the
/// visibility of the light the cluster stands for.
///
/// `centre` is the member VPL nearest the shape's centre (one-point visibility, S < 4);
/// `corners` the member VPLs nearest its [`VirtualLight::shadow_corners`] (the penumbra
/// detector's aims); `levels[k]` holds, for the grid [`CLUSTER_GRIDS`]`[k]`, the member VPL nearest the
/// centroid of each of the shape's [`VirtualLight::shadow_cells`], in their order, each lifted
/// off its surface by the ray-origin offset. The cells still weigh the rays.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ShadowPoints {
    pub centre: Option<Vec3>,
    pub corners: Vec<Vec3>,
    pub levels: Vec<Vec<Vec3>>,
}

impl ShadowPoints {
    pub fn is_empty(&self) -> bool {
        self.centre.is_none() && self.levels.is_empty()
    }

    /// The points for a `grid` × `grid` stratification (capped at [`MAX_CLUSTER_GRID`]),
    /// with the grid they are for; None below 2 × 2 or where none were kept.
    pub fn level(&self, grid: u32) -> Option<(u32, &[Vec3])> {
        let grid = grid.min(MAX_CLUSTER_GRID);
        let k = CLUSTER_GRIDS.iter().position(|&g| g == grid)?;
        self.levels.get(k).map(|l| (grid, &l[..]))
    }
}

/// A light as the accumulation sees it.
#[derive(Clone, Debug, PartialEq)]
pub enum VirtualLight {
    /// Intensity `intensity`·profile(ω) (cd per channel, profile in the light frame).
    Point {
        position: Vec3,
        rotation: Quat,
        profile: EmissionProfile,
        intensity: Vec3,
        /// Receivers closer than this are evaluated at this distance (sphere radius).
        min_distance: f32,
        /// KHR_lights_punctual range (m): the irradiance is windowed by
        /// [`crate::scene::light::range_window`] of the distance. None: unbounded.
        range: Option<f32>,
    },
    /// Parallel light travelling along `direction` with illuminance `illuminance` (lx per
    /// channel) on a surface facing it; `flux` is what its disk sends (lm per channel).
    Directional {
        direction: Vec3,
        illuminance: Vec3,
        flux: Vec3,
    },
    /// A convex planar Lambertian emitter of radiance `radiance` (cd/m² per channel),
    /// emitting to the side `normal` points to.
    Polygon {
        vertices: Vec<Vec3>,
        normal: Vec3,
        radiance: Vec3,
        /// Where its shadow rays aim; empty: stratified points on the polygon itself.
        shadow_points: ShadowPoints,
    },
    /// A Lambertian disk emitter.
    Disk {
        center: Vec3,
        normal: Vec3,
        radius: f32,
        radiance: Vec3,
        /// Where its shadow rays aim; empty: stratified points on the disk itself.
        shadow_points: ShadowPoints,
    },
}

impl VirtualLight {
    /// Whether two lights differ at most in power (intensity, illuminance, radiance, flux):
    /// the same place, shape, profile and shadow targets, so their irradiance at any receiver
    /// is the same scalar times their power, with the same visibility.
    pub fn same_shape(&self, other: &VirtualLight) -> bool {
        use VirtualLight as L;
        match (self, other) {
            (
                L::Point {
                    position: p,
                    rotation: r,
                    profile: f,
                    min_distance: m,
                    range: w,
                    ..
                },
                L::Point {
                    position: p2,
                    rotation: r2,
                    profile: f2,
                    min_distance: m2,
                    range: w2,
                    ..
                },
            ) => p == p2 && r == r2 && f == f2 && m == m2 && w == w2,
            (L::Directional { direction: d, .. }, L::Directional { direction: d2, .. }) => d == d2,
            (
                L::Polygon {
                    vertices: v,
                    normal: n,
                    shadow_points: s,
                    ..
                },
                L::Polygon {
                    vertices: v2,
                    normal: n2,
                    shadow_points: s2,
                    ..
                },
            ) => v == v2 && n == n2 && s == s2,
            (
                L::Disk {
                    center: c,
                    normal: n,
                    radius: r,
                    shadow_points: s,
                    ..
                },
                L::Disk {
                    center: c2,
                    normal: n2,
                    radius: r2,
                    shadow_points: s2,
                    ..
                },
            ) => c == c2 && n == n2 && r == r2 && s == s2,
            _ => false,
        }
    }

    /// Luminous flux per channel (lm).
    pub fn flux(&self) -> Vec3 {
        match self {
            VirtualLight::Point {
                profile, intensity, ..
            } => *intensity * profile.solid_angle_integral() as f32,
            VirtualLight::Directional { flux, .. } => *flux,
            VirtualLight::Polygon {
                vertices, radiance, ..
            } => *radiance * (PI * polygon_area(vertices)) as f32,
            VirtualLight::Disk {
                radius, radiance, ..
            } => *radiance * (PI * PI * (*radius as f64).powi(2)) as f32,
        }
    }

    /// The point one-point visibility aims at: a point light's position, an area light's
    /// centre (a polygon's vertex average); nothing for a sun.
    pub fn centre(&self) -> Option<Vec3> {
        match self {
            VirtualLight::Point { position, .. } => Some(*position),
            VirtualLight::Directional { .. } => None,
            VirtualLight::Disk { center, .. } => Some(*center),
            VirtualLight::Polygon { vertices, .. } => {
                Some(vertices.iter().sum::<Vec3>() / vertices.len().max(1) as f32)
            }
        }
    }

    /// Irradiance (lx per channel) at point `x` on a surface with unit normal `n`, without
    /// visibility.
    pub fn irradiance(&self, x: Vec3, n: Vec3) -> Vec3 {
        match self {
            VirtualLight::Point {
                position,
                rotation,
                profile,
                intensity,
                min_distance,
                range,
            } => {
                let d = *position - x;
                let len2 = d.length_squared();
                if len2 == 0.0 {
                    return Vec3::ZERO;
                }
                let to_light = d / len2.sqrt();
                let cos = n.dot(to_light);
                if cos <= 0.0 {
                    return Vec3::ZERO;
                }
                let local = rotation.inverse() * -to_light;
                let dist2 = len2
                    .max(min_distance * min_distance)
                    .max(MIN_POINT_DISTANCE_SQ);
                let window = crate::scene::light::range_window(len2, inverse_range2(*range));
                *intensity * (profile.relative_intensity(local) * cos / dist2 * window)
            }
            VirtualLight::Directional {
                direction,
                illuminance,
                ..
            } => *illuminance * n.dot(-*direction).max(0.0),
            VirtualLight::Polygon {
                vertices,
                normal,
                radiance,
                ..
            } => *radiance * polygon_factor(vertices, *normal, x, n) as f32,
            VirtualLight::Disk {
                center,
                normal,
                radius,
                radiance,
                ..
            } => *radiance * disk_factor(*center, *normal, *radius, x, n) as f32,
        }
    }
}

/// Area of a planar polygon in 3-D.
pub fn polygon_area(vertices: &[Vec3]) -> f64 {
    let mut s = glam::DVec3::ZERO;
    for i in 0..vertices.len() {
        let a = vertices[i].as_dvec3();
        let b = vertices[(i + 1) % vertices.len()].as_dvec3();
        s += a.cross(b);
    }
    0.5 * s.length()
}

/// E/L for a one-sided Lambertian polygon: Lambert's edge formula over the part of the
/// polygon above the receiver's horizon.
pub fn polygon_factor(vertices: &[Vec3], normal: Vec3, x: Vec3, n: Vec3) -> f64 {
    if vertices.len() < 3 {
        return 0.0;
    }
    let xd = x.as_dvec3();
    let nd = n.as_dvec3();
    let h = normal.as_dvec3().dot(xd - vertices[0].as_dvec3());
    if h <= 0.0 {
        return 0.0;
    }
    // A receiver facing the way the emitter faces, in its plane up to rounding, has the
    // whole emitter on its horizon (the kernel's rule, `accumulate::kernel`): without this
    // the clip keeps the vertices' rounding noise and a receiver inside sees π·L.
    let m = x.abs().max_element() as f64;
    if nd.dot(normal.as_dvec3()) >= 0.9999 && h <= 1.525_878_9e-5 * (1.0 + m) {
        return 0.0;
    }
    // Clip against the horizon plane n·(q − x) ≥ 0 (Sutherland–Hodgman), in f64 relative
    // to the receiver.
    let mut clipped: Vec<glam::DVec3> = Vec::with_capacity(vertices.len() + 2);
    let rel: Vec<glam::DVec3> = vertices.iter().map(|v| v.as_dvec3() - xd).collect();
    for i in 0..rel.len() {
        let (a, b) = (rel[i], rel[(i + 1) % rel.len()]);
        let (da, db) = (nd.dot(a), nd.dot(b));
        if da >= 0.0 {
            clipped.push(a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            let t = da / (da - db);
            clipped.push(a + (b - a) * t);
        }
    }
    if clipped.len() < 3 {
        return 0.0;
    }
    let mut sum = 0.0;
    for i in 0..clipped.len() {
        sum += edge_term(clipped[i], clipped[(i + 1) % clipped.len()], nd);
    }
    (0.5 * sum).abs()
}

/// θ·(n·γ) for the edge from `a` to `b` (relative to the receiver): the edge's share of
/// the contour integral ∮ (r × dr)/|r|².
fn edge_term(a: glam::DVec3, b: glam::DVec3, n: glam::DVec3) -> f64 {
    let (la, lb) = (a.length(), b.length());
    if la == 0.0 || lb == 0.0 {
        return 0.0;
    }
    let (ua, ub) = (a / la, b / lb);
    let c = ua.cross(ub);
    let s = c.length();
    if s == 0.0 {
        return 0.0;
    }
    let theta = s.atan2(ua.dot(ub));
    theta * n.dot(c / s)
}

/// E/L for a one-sided Lambertian disk.
pub fn disk_factor(center: Vec3, normal: Vec3, radius: f32, x: Vec3, n: Vec3) -> f64 {
    let (c, ne, xd, nr) = (
        center.as_dvec3(),
        normal.as_dvec3(),
        x.as_dvec3(),
        n.as_dvec3(),
    );
    let r = radius as f64;
    let rel = xd - c;
    let h = ne.dot(rel);
    if h <= 0.0 || r <= 0.0 {
        return 0.0;
    }
    // Extent of the receiver's horizon over the disk: s(q) = n·(q − x) over q on the disk.
    let in_plane = nr - ne * nr.dot(ne);
    let g = in_plane.length();
    let s0 = nr.dot(c - xd);
    if s0 + r * g <= 0.0 {
        return 0.0;
    }
    if s0 - r * g >= 0.0 {
        // Wholly above the horizon: the disk's light vector in closed form.
        let rho_vec = rel - ne * h;
        let rho = rho_vec.length();
        let h2 = h * h;
        let disc = ((h2 + (rho - r).powi(2)) * (h2 + (rho + r).powi(2))).sqrt();
        let axial = 0.5 * (1.0 - (h2 + rho * rho - r * r) / disc);
        let radial = if rho > 1e-12 * (h + r) {
            h / (2.0 * rho) * ((h2 + rho * rho + r * r) / disc - 1.0)
        } else {
            0.0
        };
        let towards_axis = if rho > 0.0 {
            -rho_vec / rho
        } else {
            glam::DVec3::ZERO
        };
        let f = axial * nr.dot(-ne) + radial * nr.dot(towards_axis);
        return (PI * f).max(0.0);
    }
    // Straddling the horizon: contour of the circular segment above it, chord plus arc.
    let (e1, e2) = {
        let (t, b) = crate::paths::qmc::orthonormal_basis(normal);
        (t.as_dvec3(), b.as_dvec3())
    };
    let (alpha, beta) = (nr.dot(e1), nr.dot(e2));
    let delta = (-s0 / g).clamp(-r, r);
    let phi_m = beta.atan2(alpha);
    let psi = (delta / r).clamp(-1.0, 1.0).acos();
    let point = |phi: f64| c + (e1 * phi.cos() + e2 * phi.sin()) * r - xd;
    let (start, end) = (phi_m - psi, phi_m + psi);
    let mut sum = arc_term(&point, start, end, r, e1, e2, nr);
    sum += edge_term(point(end), point(start), nr);
    (0.5 * sum).abs()
}

/// ∫ n·(r × dr)/|r|² along the arc φ ∈ [start, end] (composite Gauss–Legendre, 8 × 8).
fn arc_term(
    point: &dyn Fn(f64) -> glam::DVec3,
    start: f64,
    end: f64,
    r: f64,
    e1: glam::DVec3,
    e2: glam::DVec3,
    n: glam::DVec3,
) -> f64 {
    const NODES: [f64; 4] = [
        0.183_434_642_495_649_8,
        0.525_532_409_916_329,
        0.796_666_477_413_626_7,
        0.960_289_856_497_536_3,
    ];
    const WEIGHTS: [f64; 4] = [
        0.362_683_783_378_362,
        0.313_706_645_877_887_3,
        0.222_381_034_453_374_5,
        0.101_228_536_290_376_3,
    ];
    let pieces = 8;
    let step = (end - start) / pieces as f64;
    let mut sum = 0.0;
    for k in 0..pieces {
        let mid = start + (k as f64 + 0.5) * step;
        for (node, w) in NODES.iter().zip(WEIGHTS) {
            for sign in [-1.0, 1.0] {
                let phi = mid + sign * node * step * 0.5;
                let q = point(phi);
                let dq = (-e1 * phi.sin() + e2 * phi.cos()) * r;
                let l2 = q.length_squared();
                if l2 > 0.0 {
                    sum += w * n.dot(q.cross(dq)) / l2 * step * 0.5;
                }
            }
        }
    }
    sum
}

#[cfg(test)]
mod tests;
