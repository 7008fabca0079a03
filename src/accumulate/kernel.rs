//! The accumulation kernel's CPU twin: the same records, the same f32 arithmetic in the same
//! order as `shaders/accumulate.wgsl`, so the CPU backend and the device produce the same
//! integers (bit for bit on Vulkan/lavapipe, where plain +, −, ×, ÷ and √ round as IEEE
//! f32 and nothing is contracted into FMAs; measured).
//!
//! Rules the two files follow together:
//! - only +, −, ×, ÷, √, floor, abs, min, max and comparisons; no built-in transcendental
//!   (their device implementations differ from the host's): `atan2` is our own (range
//!   reduction to |z| ≤ tan 15° and a 9th-order odd series, error < 5·10⁻⁸), and a disk
//!   straddling the receiver's horizon is evaluated as its equal-area 32-gon clipped to the
//!   horizon (constant corner table) instead of the arc integral;
//! - dot products sum x, y, z left to right; matrix rows likewise with the translation last;
//! - photometric profiles are looked up in a (γ, C) map of relative intensity with 0.7°
//!   cells (bilinear, angles by our own atan2), built on the host from the table, identical
//!   for both;
//! - visibility walks the flat BVH ([`GpuSceneLayout`]) with the same slab and
//!   Möller–Trumbore arithmetic.
//!
//! Compared with the f64 specification in [`crate::virtual_light`], the twin differs by f32
//! rounding, by the profile map for tables (0.7° cells), and by the 32-gon for disks cut
//! by the horizon; the analytic tests bound the difference.
//!
//! One file, as the WGSL is one file: the twin must be read side by side with it, function
//! for function, so it is not split.

// Constants are written as literals, digit for digit as in the WGSL source they mirror.
#![allow(clippy::approx_constant)]

pub use super::abi::{
    GpuLight, GpuTexel, DISK_AREA_SCALE, DISK_CORNERS, DISK_SIDES, KIND_DIRECTIONAL, KIND_DISK,
    KIND_POINT, KIND_POLYGON, MAX_CLIPPED, PROFILE_COLUMNS, PROFILE_ISOTROPIC, PROFILE_LAMBERTIAN,
    PROFILE_ROWS, PROFILE_SPOT, PROFILE_TABLE, SHADOW_T_MAX,
};
use super::abi::{EDGE_SLACK, STACK};
use super::shadow_hints::{self, ShadowHints};
use crate::atlas::Texel;
use crate::scene::light::EmissionProfile;
use crate::trace::gpu_layout::{GpuBvhNode, GpuInstance, GpuSceneLayout};
use crate::virtual_light::VirtualLight;
use glam::{Quat, Vec3};

impl GpuTexel {
    pub fn of(t: Option<&Texel>) -> GpuTexel {
        match t {
            Some(t) if !t.invalid => GpuTexel {
                position: t.position.to_array(),
                object: t.object.0,
                normal: t.normal.to_array(),
                valid: 1,
            },
            _ => GpuTexel::default(),
        }
    }
}

/// The per-batch arrays the lights refer to.
#[derive(Clone, Debug, Default)]
pub struct PackedBatch {
    pub lights: Vec<GpuLight>,
    /// Polygon corners (xyz, w unused).
    pub vertices: Vec<[f32; 4]>,
    /// Shadow targets: xyz a point (w = 0) or a direction towards the light (w = 1).
    pub targets: Vec<[f32; 4]>,
    /// Weighted lights' cells: per light a header per target (corner count, first corner's
    /// offset from the light's `cell_offset`, as u32 bits), then the corners (xyz).
    pub cells: Vec<[f32; 4]>,
    /// Octahedral profile maps.
    pub tables: Vec<f32>,
}

/// The relative-intensity map of a profile on a (γ, C) grid in the light frame (γ from −Z,
/// C from +X towards +Y): 0.70° × 0.70° cells, sampled from the profile's own lookup.
pub fn profile_map(profile: &EmissionProfile) -> Vec<f32> {
    let mut out = Vec::with_capacity(PROFILE_ROWS * PROFILE_COLUMNS);
    for i in 0..PROFILE_ROWS {
        let gamma = i as f64 / (PROFILE_ROWS - 1) as f64 * std::f64::consts::PI;
        for j in 0..PROFILE_COLUMNS {
            let c = j as f64 / (PROFILE_COLUMNS - 1) as f64 * 2.0 * std::f64::consts::PI;
            let d = glam::DVec3::new(gamma.sin() * c.cos(), gamma.sin() * c.sin(), -gamma.cos());
            out.push(profile.relative_intensity(d.as_vec3()));
        }
    }
    out
}

fn quat(q: Quat) -> [f32; 4] {
    q.to_array()
}

/// A light's power as the kernel reads it (`c`): intensity, illuminance or radiance per
/// channel.
pub fn packed_power(light: &VirtualLight) -> [f32; 4] {
    match light {
        VirtualLight::Point { intensity, .. } => intensity.extend(0.0).to_array(),
        VirtualLight::Directional { illuminance, .. } => illuminance.extend(0.0).to_array(),
        VirtualLight::Polygon { radiance, .. } | VirtualLight::Disk { radiance, .. } => {
            radiance.extend(0.0).to_array()
        }
    }
}

/// Packs lights with their shadow targets for the kernel (and its twin).
pub fn pack(lights: &[(&VirtualLight, bool, &[super::ShadowTarget])]) -> PackedBatch {
    let mut b = PackedBatch::default();
    for &(light, subtract, targets) in lights {
        let target_offset = b.targets.len() as u32;
        for t in targets {
            b.targets.push(match *t {
                super::ShadowTarget::Point(p)
                | super::ShadowTarget::Corner(p)
                | super::ShadowTarget::Weighted { aim: p, .. } => [p.x, p.y, p.z, 0.0],
                super::ShadowTarget::Direction(d) => [d.x, d.y, d.z, 1.0],
            });
        }
        let mut g = GpuLight {
            subtract: subtract as u32,
            target_offset,
            target_count: targets.len() as u32,
            c: packed_power(light),
            ..Default::default()
        };
        if targets
            .iter()
            .any(|t| matches!(t, super::ShadowTarget::Weighted { .. }))
        {
            // The detector's corner rays first, then the cells (`shadow_targets`); a corner
            // gets a header without corners.
            g.weighted = 1;
            g.cell_offset = b.cells.len() as u32;
            let corners = targets
                .iter()
                .take_while(|t| matches!(t, super::ShadowTarget::Corner(_)))
                .count();
            g.coarse_count = corners as u32;
            fn cell(t: &super::ShadowTarget) -> &[Vec3] {
                match t {
                    super::ShadowTarget::Weighted { cell, .. } => cell.corners(),
                    _ => &[],
                }
            }
            let mut first = targets.len() as u32;
            for t in targets {
                let count = cell(t).len() as u32;
                b.cells
                    .push([f32::from_bits(count), f32::from_bits(first), 0.0, 0.0]);
                first += count;
            }
            for t in targets {
                b.cells
                    .extend(cell(t).iter().map(|p| p.extend(0.0).to_array()));
            }
        }
        match light {
            VirtualLight::Point {
                position,
                rotation,
                profile,
                min_distance,
                range,
                ..
            } => {
                g.kind = KIND_POINT;
                g.a = position.extend(*min_distance).to_array();
                g.d[2] = crate::virtual_light::inverse_range2(*range);
                g.b = quat(*rotation);
                match profile {
                    EmissionProfile::Isotropic => g.profile = PROFILE_ISOTROPIC,
                    EmissionProfile::Lambertian => g.profile = PROFILE_LAMBERTIAN,
                    EmissionProfile::Spot {
                        inner_cone,
                        outer_cone,
                    } => {
                        g.profile = PROFILE_SPOT;
                        g.d[0] = inner_cone.cos();
                        g.d[1] = outer_cone.cos();
                    }
                    EmissionProfile::Photometric(_) => {
                        g.profile = PROFILE_TABLE;
                        g.table_offset = b.tables.len() as u32;
                        b.tables.extend(profile_map(profile));
                    }
                }
            }
            VirtualLight::Directional { direction, .. } => {
                g.kind = KIND_DIRECTIONAL;
                g.a = direction.extend(0.0).to_array();
            }
            VirtualLight::Polygon {
                vertices, normal, ..
            } => {
                g.kind = KIND_POLYGON;
                g.vertex_offset = b.vertices.len() as u32;
                g.vertex_count = vertices.len().min(MAX_CLIPPED - 2) as u32;
                b.vertices.extend(
                    vertices
                        .iter()
                        .take(MAX_CLIPPED - 2)
                        .map(|v| v.extend(0.0).to_array()),
                );
                g.a = normal.extend(0.0).to_array();
            }
            VirtualLight::Disk {
                center,
                normal,
                radius,
                ..
            } => {
                g.kind = KIND_DISK;
                g.a = center.extend(*radius).to_array();
                g.b = normal.extend(0.0).to_array();
            }
        }
        b.lights.push(g);
    }
    b
}

// ---- f32 arithmetic, written as the WGSL is ----

#[derive(Clone, Copy, Debug, PartialEq)]
struct V(f32, f32, f32);

impl V {
    fn of(a: [f32; 4]) -> V {
        V(a[0], a[1], a[2])
    }
    fn add(self, o: V) -> V {
        V(self.0 + o.0, self.1 + o.1, self.2 + o.2)
    }
    fn sub(self, o: V) -> V {
        V(self.0 - o.0, self.1 - o.1, self.2 - o.2)
    }
    fn scale(self, s: f32) -> V {
        V(self.0 * s, self.1 * s, self.2 * s)
    }
    fn mul(self, o: V) -> V {
        V(self.0 * o.0, self.1 * o.1, self.2 * o.2)
    }
    fn dot(self, o: V) -> f32 {
        self.0 * o.0 + self.1 * o.1 + self.2 * o.2
    }
    fn cross(self, o: V) -> V {
        V(
            self.1 * o.2 - self.2 * o.1,
            self.2 * o.0 - self.0 * o.2,
            self.0 * o.1 - self.1 * o.0,
        )
    }
    fn neg(self) -> V {
        V(-self.0, -self.1, -self.2)
    }
}

/// atan2(y, x) for y ≥ 0 (angles in [0, π]): no built-ins, the same steps as the WGSL.
pub fn atan2_pos(y: f32, x: f32) -> f32 {
    let ax = x.abs();
    if ax == 0.0 && y == 0.0 {
        return 0.0;
    }
    let big = ax.max(y);
    let small = ax.min(y);
    let mut z = small / big; // in [0, 1]
    let mut offset = 0.0f32;
    // tan 15° = 0.267949: reduce with atan z = π/6 + atan((√3 z − 1)/(z + √3)).
    if z > 0.267_949_2 {
        z = (1.732_050_8 * z - 1.0) / (z + 1.732_050_8);
        offset = 0.523_598_8;
    }
    let z2 = z * z;
    let series =
        z * (1.0 + z2 * (-0.333_333_34 + z2 * (0.2 + z2 * (-0.142_857_15 + z2 * 0.111_111_11))));
    let mut a = offset + series;
    if y > ax {
        a = 1.570_796_4 - a;
    }
    if x < 0.0 {
        a = 3.141_592_7 - a;
    }
    a
}

/// A corner relative to the receiver as [`edge_term`] takes it: its direction, or None at
/// the receiver itself.
fn unit(a: V) -> Option<V> {
    let la = a.dot(a).sqrt();
    if la == 0.0 {
        return None;
    }
    Some(a.scale(1.0 / la))
}

/// θ·(n·γ) for the edge a → b (relative to the receiver), from the corners' [`unit`]s (the
/// WGSL normalizes both corners of every edge, each corner twice, to the same bits).
fn edge_term(ua: Option<V>, ub: Option<V>, n: V) -> f32 {
    let (Some(ua), Some(ub)) = (ua, ub) else {
        return 0.0;
    };
    let c = ua.cross(ub);
    let s = c.dot(c).sqrt();
    if s == 0.0 {
        return 0.0;
    }
    let theta = atan2_pos(s, ua.dot(ub));
    theta * (n.dot(c) / s)
}

/// E/L of a convex polygon (corners relative to the receiver) clipped to the horizon,
/// keeping at most `cap` corners (the WGSL's array sizes: polygons 16, disks 34).
fn clipped_factor(rel: &[V], n: V, cap: usize) -> f32 {
    let mut clipped = [V(0.0, 0.0, 0.0); DISK_SIDES + 2];
    let cap = cap.min(clipped.len());
    let mut count = 0usize;
    let m = rel.len();
    for i in 0..m {
        let a = rel[i];
        let b = rel[if i + 1 == m { 0 } else { i + 1 }];
        let da = n.dot(a);
        let db = n.dot(b);
        if da >= 0.0 && count < cap {
            clipped[count] = a;
            count += 1;
        }
        if (da >= 0.0) != (db >= 0.0) && count < cap {
            let t = da / (da - db);
            clipped[count] = a.add(b.sub(a).scale(t));
            count += 1;
        }
    }
    if count < 3 {
        return 0.0;
    }
    let mut units = [None; DISK_SIDES + 2];
    for (u, c) in units.iter_mut().zip(&clipped[..count]) {
        *u = unit(*c);
    }
    let mut sum = 0.0f32;
    for i in 0..count {
        let j = if i + 1 == count { 0 } else { i + 1 };
        sum += edge_term(units[i], units[j], n);
    }
    (0.5 * sum).abs()
}

/// Duff et al.'s basis, as the WGSL.
fn basis(n: V) -> (V, V) {
    let sign = if n.2 >= 0.0 { 1.0 } else { -1.0 };
    let a = -1.0 / (sign + n.2);
    let b = n.0 * n.1 * a;
    (
        V(1.0 + sign * n.0 * n.0 * a, sign * b, -sign * n.0),
        V(b, sign + n.1 * n.1 * a, -n.1),
    )
}

/// E/L of a one-sided Lambertian disk.
fn disk_factor(c: V, ne: V, r: f32, x: V, nr: V) -> f32 {
    let rel = x.sub(c);
    let h = ne.dot(rel);
    if h <= 0.0 || r <= 0.0 {
        return 0.0;
    }
    let in_plane = nr.sub(ne.scale(nr.dot(ne)));
    let g = in_plane.dot(in_plane).sqrt();
    let s0 = nr.dot(c.sub(x));
    if s0 + r * g <= 0.0 {
        return 0.0;
    }
    if s0 - r * g >= 0.0 {
        let rho_vec = rel.sub(ne.scale(h));
        let rho = rho_vec.dot(rho_vec).sqrt();
        let h2 = h * h;
        let dm = rho - r;
        let dp = rho + r;
        let disc = ((h2 + dm * dm) * (h2 + dp * dp)).sqrt();
        let axial = 0.5 * (1.0 - (h2 + rho * rho - r * r) / disc);
        let mut radial = 0.0f32;
        let mut towards = V(0.0, 0.0, 0.0);
        if rho > 1e-12 * (h + r) {
            radial = h / (2.0 * rho) * ((h2 + rho * rho + r * r) / disc - 1.0);
            towards = rho_vec.scale(-1.0 / rho);
        }
        let f = axial * nr.dot(ne.neg()) + radial * nr.dot(towards);
        return (3.141_592_7 * f).max(0.0);
    }
    let (e1, e2) = basis(ne);
    let rr = r * DISK_AREA_SCALE;
    let mut corners = [V(0.0, 0.0, 0.0); DISK_SIDES];
    for (k, cs) in DISK_CORNERS.iter().enumerate() {
        corners[k] = c.add(e1.scale(cs[0] * rr)).add(e2.scale(cs[1] * rr)).sub(x);
    }
    clipped_factor(&corners, nr, DISK_SIDES + 2)
}

/// Rotates v by the inverse of unit quaternion q = (x, y, z, w).
fn rotate_inverse(q: [f32; 4], v: V) -> V {
    let u = V(-q[0], -q[1], -q[2]);
    let t = u.cross(v).scale(2.0);
    v.add(t.scale(q[3])).add(u.cross(t))
}

fn profile_value(light: &GpuLight, tables: &[f32], local: V) -> f32 {
    let cos_theta = -local.2;
    match light.profile {
        PROFILE_ISOTROPIC => 1.0,
        PROFILE_LAMBERTIAN => cos_theta.max(0.0),
        PROFILE_SPOT => {
            let (ci, co) = (light.d[0], light.d[1]);
            let scale = 1.0 / (ci - co).max(1e-4);
            let a = ((cos_theta - co) * scale).clamp(0.0, 1.0);
            a * a
        }
        _ => {
            let sin_gamma = (local.0 * local.0 + local.1 * local.1).sqrt();
            let gamma = atan2_pos(sin_gamma, cos_theta);
            let mut c = atan2_pos(local.1.abs(), local.0);
            if local.1 < 0.0 {
                c = 6.283_185_5 - c;
            }
            let rows = (PROFILE_ROWS - 1) as f32;
            let columns = (PROFILE_COLUMNS - 1) as f32;
            let fy = (gamma * (rows / 3.141_592_7)).clamp(0.0, rows);
            let fx = (c * (columns / 6.283_185_5)).clamp(0.0, columns);
            let y0 = fy.floor().min(rows - 1.0);
            let x0 = fx.floor().min(columns - 1.0);
            let ty = fy - y0;
            let tx = fx - x0;
            let (i0, j0) = (y0 as usize, x0 as usize);
            let base = light.table_offset as usize;
            let at = |i: usize, j: usize| tables[base + i * PROFILE_COLUMNS + j];
            let top = at(i0, j0) * (1.0 - tx) + at(i0, j0 + 1) * tx;
            let bottom = at(i0 + 1, j0) * (1.0 - tx) + at(i0 + 1, j0 + 1) * tx;
            top * (1.0 - ty) + bottom * ty
        }
    }
}

/// What multiplies a light's power to give its unoccluded irradiance at (x, n) (0 where it
/// gives none): the same for two lights of the same shape, whatever their power.
fn geometric(light: &GpuLight, batch: &PackedBatch, x: V, n: V) -> f32 {
    match light.kind {
        KIND_POINT => {
            let p = V::of(light.a);
            let d = p.sub(x);
            let len2 = d.dot(d);
            if len2 == 0.0 {
                return 0.0;
            }
            let to_light = d.scale(1.0 / len2.sqrt());
            let cos = n.dot(to_light);
            if cos <= 0.0 {
                return 0.0;
            }
            let local = rotate_inverse(light.b, to_light.neg());
            let md = light.a[3];
            let dist2 = len2.max(md * md).max(1e-12);
            let rel = profile_value(light, &batch.tables, local);
            let e = rel * cos / dist2;
            e * crate::scene::light::range_window(len2, light.d[2])
        }
        KIND_DIRECTIONAL => {
            let cos = n.dot(V::of(light.a).neg());
            cos.max(0.0)
        }
        KIND_POLYGON => {
            let ne = V::of(light.a);
            let first = light.vertex_offset as usize;
            let count = light.vertex_count as usize;
            if count < 3 {
                return 0.0;
            }
            let v0 = V::of(batch.vertices[first]);
            let h = ne.dot(x.sub(v0));
            if h <= 0.0 || on_emitter_plane(ne, n, h, x) {
                return 0.0;
            }
            let mut rel = [V(0.0, 0.0, 0.0); MAX_CLIPPED];
            for (k, r) in rel.iter_mut().enumerate().take(count) {
                *r = V::of(batch.vertices[first + k]).sub(x);
            }
            clipped_factor(&rel[..count], n, MAX_CLIPPED)
        }
        _ => {
            let c = V::of(light.a);
            disk_factor(c, V::of(light.b), light.a[3], x, n)
        }
    }
}

/// Whether a receiver at (x, n), `h` in front of a polygon emitter's plane (normal `ne`),
/// faces the way the emitter does and lies in that plane up to rounding: then the whole
/// emitter is on its horizon and sends it nothing. Clipping would keep the emitter's
/// rounding noise above the horizon (a clustered polygon's vertices are coplanar only to
/// a few ulp), and a receiver inside the polygon would see it as its whole hemisphere (π·L:
/// a cluster of a surface's VPLs lit its own surface, found at the Cornell box's tall box).
/// Same-facing within 0.8°, in the plane within 2⁻¹⁶ of the coordinates' magnitude (15 µm at
/// 1 m); where either fails the exact clip decides.
fn on_emitter_plane(ne: V, n: V, h: f32, x: V) -> bool {
    let m = x.0.abs().max(x.1.abs()).max(x.2.abs());
    n.dot(ne) >= 0.9999 && h <= 1.525_878_9e-5 * (1.0 + m)
}

// ---- traversal, as the WGSL ----

fn safe_inverse(d: V) -> V {
    let f = |x: f32| {
        if x.abs() < 1.175_494_4e-38 {
            if x < 0.0 {
                -3.402_823_5e38
            } else {
                3.402_823_5e38
            }
        } else {
            1.0 / x
        }
    };
    V(f(d.0), f(d.1), f(d.2))
}

/// Whether the ray o + t·dir (`inv`: [`safe_inverse`] of its direction) meets the node's box
/// for some 0 ≤ t ≤ t_max. `numbers` says that no t below is NaN (a finite ray, whose
/// inverse direction is then finite and nonzero, against boxes without NaN bounds: a
/// difference with an infinite bound is infinite, its product infinite, never NaN). Then
/// plain comparisons stand in for the WGSL's min and max: the answer is a comparison, in
/// which the zeros' signs do not count, and `f32::min`'s NaN handling was a tenth of a power
/// change's time on warehouse 2.
#[inline(always)]
fn slab(node: &GpuBvhNode, o: V, inv: V, t_max: f32, numbers: bool) -> bool {
    let t0 = V(node.min[0], node.min[1], node.min[2]).sub(o).mul(inv);
    let t1 = V(node.max[0], node.max[1], node.max[2]).sub(o).mul(inv);
    if numbers {
        let min = |a: f32, b: f32| if a < b { a } else { b };
        let max = |a: f32, b: f32| if a > b { a } else { b };
        let near = max(
            max(max(min(t0.0, t1.0), min(t0.1, t1.1)), min(t0.2, t1.2)),
            0.0,
        );
        let far = min(
            min(min(max(t0.0, t1.0), max(t0.1, t1.1)), max(t0.2, t1.2)),
            t_max,
        );
        return near <= far;
    }
    // WGSL min/max of NaN-free values.
    let lo = V(t0.0.min(t1.0), t0.1.min(t1.1), t0.2.min(t1.2));
    let hi = V(t0.0.max(t1.0), t0.1.max(t1.1), t0.2.max(t1.2));
    let near = lo.0.max(lo.1).max(lo.2).max(0.0);
    let far = hi.0.min(hi.1).min(hi.2).min(t_max);
    near <= far
}

/// Whether a ray's origin and direction are finite: with NaN-free boxes, its slab tests
/// then see no NaN ([`slab`]'s `numbers`).
fn finite_ray(o: V, d: V) -> bool {
    [o.0, o.1, o.2, d.0, d.1, d.2].iter().all(|v| v.is_finite())
}

fn hits_triangle(o: V, d: V, v0: V, v1: V, v2: V, t_max: f32) -> bool {
    let e1 = v1.sub(v0);
    let e2 = v2.sub(v0);
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det == 0.0 {
        return false;
    }
    let inv = 1.0 / det;
    let s = o.sub(v0);
    let u = s.dot(p) * inv;
    // Written as the WGSL (a NaN passes both comparisons there too).
    #[allow(clippy::manual_range_contains)]
    if u < -EDGE_SLACK || u > 1.0 + EDGE_SLACK {
        return false;
    }
    let q = s.cross(e1);
    let v = d.dot(q) * inv;
    if v < -EDGE_SLACK || u + v > 1.0 + EDGE_SLACK {
        return false;
    }
    let t = e2.dot(q) * inv;
    t > 0.0 && t < t_max
}

fn apply_rows(m: &[[f32; 4]; 3], p: V, w: f32) -> V {
    let r = |i: usize| m[i][0] * p.0 + m[i][1] * p.1 + m[i][2] * p.2 + m[i][3] * w;
    V(r(0), r(1), r(2))
}

/// Where a walk found a segment blocked: the instance, the top-level leaf it was reached
/// through, the bottom-level leaf and the triangle (indices into the layout).
#[derive(Clone, Copy)]
pub struct Blocker {
    instance: u32,
    top_leaf: u32,
    bottom_leaf: u32,
    triangle: u32,
}

#[cfg(test)]
impl Blocker {
    pub(super) fn for_tests(instance: u32, top_leaf: u32, bottom_leaf: u32, triangle: u32) -> Self {
        Blocker {
            instance,
            top_leaf,
            bottom_leaf,
            triangle,
        }
    }
}

/// Whether anything in the layout but the instances whose object `skip` marks (indexed by
/// object id) blocks origin + t·dir for 0 < t < t_max (the WGSL's `any_hit`, which skips
/// nothing, where `skip` is empty).
fn any_hit_skipping(epoch: &EpochLayout, skip: &[bool], origin: V, dir: V, t_max: f32) -> bool {
    first_blocker(epoch, skip, origin, dir, t_max).is_some()
}

/// The walk of [`any_hit_skipping`] (the WGSL's `any_hit`), giving where it stopped: the
/// first blocker in the WGSL's order (which blocker it is changes no answer: any blocks
/// the segment).
fn first_blocker(
    epoch: &EpochLayout,
    skip: &[bool],
    origin: V,
    dir: V,
    t_max: f32,
) -> Option<Blocker> {
    let layout = &epoch.layout;
    if layout.tlas_nodes.is_empty() {
        return None;
    }
    let numbers = epoch.boxes_are_numbers && finite_ray(origin, dir);
    let inv_w = safe_inverse(dir);
    let mut top = [0u32; STACK];
    let mut top_len = 1usize;
    while top_len > 0 {
        top_len -= 1;
        let at = top[top_len];
        let node = &layout.tlas_nodes[at as usize];
        if !slab(node, origin, inv_w, t_max, numbers) {
            continue;
        }
        if node.count == 0 {
            if top_len + 2 <= STACK {
                top[top_len] = node.index;
                top[top_len + 1] = node.index + 1;
                top_len += 2;
            }
            continue;
        }
        for k in node.index..node.index + node.count {
            let inst = &layout.instances[k as usize];
            if skip.get(inst.object_id as usize).copied().unwrap_or(false) {
                continue;
            }
            if let Some((bottom_leaf, triangle)) = instance_blocker(epoch, inst, origin, dir, t_max)
            {
                return Some(Blocker {
                    instance: k,
                    top_leaf: at,
                    bottom_leaf,
                    triangle,
                });
            }
        }
    }
    None
}

/// Whether `b`, a blocker found in this layout, blocks origin + t·dir for 0 < t < t_max as
/// the walk would find it: its top-level leaf's box, then in the instance's space its
/// bottom-level leaf's box and its triangle, with the walk's arithmetic. True implies the
/// walk finds the segment blocked where the layout's boxes nest and its stack drops
/// nothing ([`super::shadow_hints`]); false says nothing.
fn blocks(epoch: &EpochLayout, b: Blocker, origin: V, dir: V, t_max: f32) -> bool {
    let layout = &epoch.layout;
    let numbers = epoch.boxes_are_numbers;
    let top = &layout.tlas_nodes[b.top_leaf as usize];
    let world = numbers && finite_ray(origin, dir);
    if !slab(top, origin, safe_inverse(dir), t_max, world) {
        return false;
    }
    let inst = &layout.instances[b.instance as usize];
    let o = apply_rows(&inst.object_from_world, origin, 1.0);
    let d = apply_rows(&inst.object_from_world, dir, 0.0);
    let bottom = &layout.blas_nodes[b.bottom_leaf as usize];
    if !slab(
        bottom,
        o,
        safe_inverse(d),
        t_max,
        numbers && finite_ray(o, d),
    ) {
        return false;
    }
    let t = &layout.triangles[b.triangle as usize];
    hits_triangle(o, d, V::of(t.v0), V::of(t.v1), V::of(t.v2), t_max)
}

/// Whether one instance blocks origin + t·dir for 0 < t < t_max (its bottom level, as
/// [`first_blocker`] tests it once the top level reaches it).
fn instance_hit(epoch: &EpochLayout, inst: &GpuInstance, origin: V, dir: V, t_max: f32) -> bool {
    instance_blocker(epoch, inst, origin, dir, t_max).is_some()
}

/// The walk of [`instance_hit`], giving the bottom-level leaf and the triangle it stopped
/// at.
fn instance_blocker(
    epoch: &EpochLayout,
    inst: &GpuInstance,
    origin: V,
    dir: V,
    t_max: f32,
) -> Option<(u32, u32)> {
    let layout = &epoch.layout;
    let o = apply_rows(&inst.object_from_world, origin, 1.0);
    let d = apply_rows(&inst.object_from_world, dir, 0.0);
    let numbers = epoch.boxes_are_numbers && finite_ray(o, d);
    let inv = safe_inverse(d);
    let mut bottom = [0u32; STACK];
    let mut len = 1usize;
    bottom[0] = inst.blas_root;
    while len > 0 {
        len -= 1;
        let at = bottom[len];
        let b = &layout.blas_nodes[at as usize];
        if !slab(b, o, inv, t_max, numbers) {
            continue;
        }
        if b.count == 0 {
            if len + 2 <= STACK {
                bottom[len] = b.index;
                bottom[len + 1] = b.index + 1;
                len += 2;
            }
            continue;
        }
        for j in b.index..b.index + b.count {
            let t = &layout.triangles[j as usize];
            let (v0, v1, v2) = (V::of(t.v0), V::of(t.v1), V::of(t.v2));
            if hits_triangle(o, d, v0, v1, v2, t_max) {
                return Some((at, j));
            }
        }
    }
    None
}

/// Whether one of `instances` (instance index, the top-level leaf holding it) blocks the
/// segment, each tested as [`first_blocker`] would: its leaf's box, then its bottom level. A
/// leaf's box lies inside its ancestors' in f32 too (min and max are exact, subtraction
/// and the multiply by the inverse are monotone), so the leaf alone decides.
fn instances_hit(
    epoch: &EpochLayout,
    instances: &[(u32, u32)],
    origin: V,
    dir: V,
    t_max: f32,
) -> bool {
    let layout = &epoch.layout;
    let numbers = epoch.boxes_are_numbers && finite_ray(origin, dir);
    let inv_w = safe_inverse(dir);
    instances.iter().any(|&(k, leaf)| {
        slab(
            &layout.tlas_nodes[leaf as usize],
            origin,
            inv_w,
            t_max,
            numbers,
        ) && instance_hit(epoch, &layout.instances[k as usize], origin, dir, t_max)
    })
}

/// Wächter–Binder origin offset, as `trace::offset_ray_origin` and the WGSL.
fn offset_origin(p: V, n: V) -> V {
    let f = |pc: f32, nc: f32| {
        let of_i = (nc * 256.0) as i32;
        let bits = pc.to_bits() as i32;
        let step = if pc < 0.0 { -of_i } else { of_i };
        let p_i = f32::from_bits(bits.wrapping_add(step) as u32);
        if pc.abs() < 1.0 / 32.0 {
            pc + (1.0 / 65536.0) * nc
        } else {
            p_i
        }
    };
    V(f(p.0, n.0), f(p.1, n.1), f(p.2, n.2))
}

/// One epoch as the kernel sees it: its flat BVH and, per object id, the instance that
/// places it (u32::MAX where the object is absent).
pub struct EpochLayout {
    pub layout: GpuSceneLayout,
    pub object_instance: Vec<u32>,
    /// Per instance, the top-level leaf node that holds it.
    pub instance_leaf: Vec<u32>,
    /// Whether [`ShadowHints`] may be used in this epoch ([`shadow_hints::hints_are_exact`]).
    pub hints_exact: bool,
    /// Whether no node box has a NaN bound ([`slab`]'s `numbers`).
    pub boxes_are_numbers: bool,
}

impl EpochLayout {
    pub fn new(layout: GpuSceneLayout) -> EpochLayout {
        let len = layout
            .instances
            .iter()
            .map(|i| i.object_id as usize + 1)
            .max()
            .unwrap_or(0);
        let mut object_instance = vec![u32::MAX; len];
        for (k, i) in layout.instances.iter().enumerate() {
            object_instance[i.object_id as usize] = k as u32;
        }
        let mut instance_leaf = vec![0; layout.instances.len()];
        for (n, node) in layout.tlas_nodes.iter().enumerate() {
            for k in node.index..node.index + node.count {
                instance_leaf[k as usize] = n as u32;
            }
        }
        let no_nan = |nodes: &[GpuBvhNode]| {
            nodes
                .iter()
                .all(|b| b.min.iter().chain(&b.max).all(|v| !v.is_nan()))
        };
        EpochLayout {
            hints_exact: shadow_hints::hints_are_exact(&layout),
            boxes_are_numbers: no_nan(&layout.tlas_nodes) && no_nan(&layout.blas_nodes),
            layout,
            object_instance,
            instance_leaf,
        }
    }

    /// The instances of the objects `changed` marks, with the top-level leaf of each.
    pub fn instances_of(&self, changed: &[bool]) -> Vec<(u32, u32)> {
        self.layout
            .instances
            .iter()
            .enumerate()
            .filter(|(_, i)| changed.get(i.object_id as usize).copied().unwrap_or(false))
            .map(|(k, _)| (k as u32, self.instance_leaf[k]))
            .collect()
    }
}

/// Quantizes as the WGSL: floor(e·scale + 0.5), clamped to ±2^62, as an i64.
pub fn quantize(e: f32, scale: f32) -> i64 {
    let v = floor(e * scale + 0.5);
    if (0.0..4_294_967_296.0).contains(&v) {
        // The split below gives hi = 0 and lo = v for these (v · 2⁻³² is exact and below
        // 1), most terms: skipping it took a warehouse 2 power change's steps from 3.31 s
        // to 2.99 s (three edits, the CPU backend).
        return v as i64;
    }
    let limit = 4.611_686e18f32;
    if v.is_nan() {
        return 0;
    }
    let v = v.clamp(-limit, limit);
    // Split as the kernel does (exact for |v| < 2^63): hi = floor(v / 2^32), lo = v − hi·2^32.
    let hi = floor(v * (1.0 / 4_294_967_296.0));
    let lo = v - hi * 4_294_967_296.0;
    ((hi as i64) << 32).wrapping_add(lo as i64)
}

/// The largest integer not above `v`, exactly `f32::floor` (NaN, infinities and the sign
/// of zero included) without the call into libm that `floor` becomes on x86-64 without
/// SSE4.1. Two per channel of every term: `floorf` was 7% of the cornell power change's
/// profile, and [`quantize`] of 10 M values takes 137 ms with this against 155 ms.
#[inline]
fn floor(v: f32) -> f32 {
    // From 2^23 up every f32 is an integer; NaN stays NaN.
    if v.is_nan() || v.abs() >= 8_388_608.0 {
        return v;
    }
    // Truncation toward zero is exact here; one less below zero where it rounded up.
    let t = v as i32 as f32;
    let r = if t > v { t - 1.0 } else { t };
    // −0.0 stays −0.0 (and (−1, 0) gives −1 either way).
    r.copysign(v)
}

/// [`quantize`] per channel.
fn quantize_rgb(e: V, scale: f32) -> [i64; 3] {
    [
        quantize(e.0, scale),
        quantize(e.1, scale),
        quantize(e.2, scale),
    ]
}

/// World position and unit normal of a texel in an epoch (None: absent object, invalid
/// texel or degenerate normal).
fn place(texel: &GpuTexel, epoch: &EpochLayout) -> Option<(V, V)> {
    if texel.valid == 0 {
        return None;
    }
    let k = *epoch.object_instance.get(texel.object as usize)?;
    if k == u32::MAX {
        return None;
    }
    let inst = &epoch.layout.instances[k as usize];
    let p = V(texel.position[0], texel.position[1], texel.position[2]);
    let nl = V(texel.normal[0], texel.normal[1], texel.normal[2]);
    let x = apply_rows(&inst.world_from_object, p, 1.0);
    // Normal matrix = transpose of object_from_world's 3×3.
    let m = &inst.object_from_world;
    let nw = V(
        m[0][0] * nl.0 + m[1][0] * nl.1 + m[2][0] * nl.2,
        m[0][1] * nl.0 + m[1][1] * nl.1 + m[2][1] * nl.2,
        m[0][2] * nl.0 + m[1][2] * nl.1 + m[2][2] * nl.2,
    );
    let len = nw.dot(nw).sqrt();
    if len == 0.0 {
        return None;
    }
    Some((x, nw.scale(1.0 / len)))
}

/// A texel's world position, normal and shadow-ray origin in an epoch ([`place`]).
fn place_with_origin(texel: &GpuTexel, epoch: &EpochLayout) -> Option<(V, V, V)> {
    let (x, n) = place(texel, epoch)?;
    Some((x, n, offset_origin(x, n)))
}

/// Irradiance × visibility of one light at (x, n), or None where it is zero.
fn lit(
    light: &GpuLight,
    batch: &PackedBatch,
    epoch: &EpochLayout,
    x: V,
    n: V,
    origin: V,
    hints: &mut ShadowHints,
) -> Option<V> {
    let (g, f) = lit_factors(light, batch, epoch, x, n, origin, hints)?;
    Some(powered(light.c, g, f))
}

/// The two factors of a light's irradiance × visibility at (x, n): the [`geometric`]
/// factor g and the visible fraction f, None where the light gives nothing. Neither depends
/// on the light's power: the light gives [`powered`]`(c, g, f)`.
fn lit_factors(
    light: &GpuLight,
    batch: &PackedBatch,
    epoch: &EpochLayout,
    x: V,
    n: V,
    origin: V,
    hints: &mut ShadowHints,
) -> Option<(f32, f32)> {
    let g = geometric(light, batch, x, n);
    let e = V::of(light.c).scale(g);
    if e.0 <= 0.0 && e.1 <= 0.0 && e.2 <= 0.0 {
        return None;
    }
    Some((
        g,
        visible_fraction(light, batch, epoch, x, n, origin, hints)?,
    ))
}

/// Irradiance × visibility from power `c` and the factors of [`lit_factors`]: (c·g)·f, the
/// order the kernel multiplies in.
fn powered(c: [f32; 4], g: f32, f: f32) -> V {
    V::of(c).scale(g).scale(f)
}

/// The fixed-point contribution of a light of power `c` (packed, as [`pack`] writes it)
/// whose factors at a texel are g and f ([`texel_sum_recording`]): the bits an evaluation
/// of that light there gives.
pub fn quantized_term(c: [f32; 4], g: f32, f: f32, scale: f32) -> [i64; 3] {
    quantize_rgb(powered(c, g, f), scale)
}

/// Whether a shadow target (a point, or a direction where w ≠ 0) is above the horizon of
/// the receiver at x with normal n (false for NaN), as the WGSL's `target_faces`.
fn target_faces(tg: &[f32; 4], x: V, n: V) -> bool {
    if tg[3] == 0.0 {
        n.dot(V::of(*tg).sub(x)) > 0.0
    } else {
        n.dot(V::of(*tg)) > 0.0
    }
}

/// Whether a shadow target's ray from `origin` is blocked in an epoch: the WGSL's
/// `any_hit`'s answer, found first by the target's hint where that proves it (`target`:
/// its index in the batch's targets).
fn target_blocked(
    epoch: &EpochLayout,
    origin: V,
    tg: &[f32; 4],
    target: u32,
    hints: &mut ShadowHints,
) -> bool {
    let (dir, t_max) = if tg[3] == 0.0 {
        (V::of(*tg).sub(origin), SHADOW_T_MAX)
    } else {
        (V::of(*tg), 3.402_823_5e38)
    };
    hints.on(epoch);
    if let Some(b) = hints.get(target) {
        if blocks(epoch, b, origin, dir, t_max) {
            hints.taken += 1;
            return true;
        }
    }
    match first_blocker(epoch, &[], origin, dir, t_max) {
        Some(b) => {
            hints.put(target, b);
            true
        }
        None => false,
    }
}

/// E/L of cell `t` of a weighted light at (x, n): its exact irradiance clipped to the
/// receiver's horizon, the weight of that cell's shadow ray.
fn cell_weight(light: &GpuLight, cells: &[[f32; 4]], t: u32, x: V, n: V) -> f32 {
    let base = light.cell_offset as usize;
    let header = cells[base + t as usize];
    let count = (header[0].to_bits() as usize).min(DISK_SIDES);
    let first = base + header[1].to_bits() as usize;
    let mut rel = [V(0.0, 0.0, 0.0); DISK_SIDES];
    for (k, r) in rel.iter_mut().enumerate().take(count) {
        *r = V::of(cells[first + k]).sub(x);
    }
    clipped_factor(&rel[..count], n, DISK_SIDES + 2)
}

/// Most targets one round of [`weighted_fraction`] traces (a 16 × 16 grid): the bits of
/// its open mask.
const MASK_WORDS: usize = 8;

/// A weighted light's visible fraction at (x, n), None where nothing is open. One loop of
/// rounds, as the WGSL's:
/// 1. the penumbra detector's rays (the first `coarse_count` targets, or with none the
///    cells' own rays), each where its aim is above the receiver's horizon: where they all
///    agree the fraction is 1 (all open) or none (all blocked);
/// 2. with a detector that disagrees, the cells' rays, decided the same way where they agree;
/// 3. else Σ over cells whose ray is open of their weights (E/L of the cell clipped to the
///    horizon) over Σ over all cells, in target order; a cell whose aim is below the horizon
///    is left out, one wholly below it weighs 0; where no aim of the cells is above the
///    horizon, every cell's ray is traced and counts.
///
/// `open(t)` says whether target t's ray is open. The weights are computed only in a
/// penumbra, and every ray is traced at most once.
fn weighted_fraction(
    light: &GpuLight,
    batch: &PackedBatch,
    x: V,
    n: V,
    mut open: impl FnMut(u32) -> bool,
) -> Option<f32> {
    let (count, coarse) = (light.target_count, light.coarse_count);
    let (mut first, mut end) = (0, if coarse > 0 { coarse } else { count });
    let faces = |t: u32| target_faces(&batch.targets[(light.target_offset + t) as usize], x, n);
    // Every target of the round, horizon or not: where none of the cells' aims is above it.
    let mut all = false;
    let mut mask;
    loop {
        mask = [0u32; MASK_WORDS];
        let (mut some_open, mut some_blocked) = (false, false);
        for t in first..end.min(first + 32 * MASK_WORDS as u32) {
            if !all && !faces(t) {
                continue;
            }
            if open(t) {
                let k = t - first;
                mask[(k / 32) as usize] |= 1 << (k % 32);
                some_open = true;
            } else {
                some_blocked = true;
            }
        }
        if some_open && !some_blocked {
            return Some(1.0);
        }
        if some_blocked && !some_open {
            return None;
        }
        if first == 0 && coarse > 0 && coarse < count {
            // The detector disagrees, or saw nothing above the horizon: the cells decide.
            (first, end) = (coarse, count);
            continue;
        }
        if !some_open && !all {
            all = true;
            continue;
        }
        break;
    }
    if first == 0 && coarse > 0 {
        // A detector with no cells after it: nothing weighs its rays.
        return None;
    }
    // A cell whose aim is below the horizon says nothing of the light's visibility (its ray
    // would only meet the receiver's own surface): it is left out, as a target below the
    // horizon is for lights without cells.
    let (mut total, mut seen) = (0.0f32, 0.0f32);
    for t in first..end.min(first + 32 * MASK_WORDS as u32) {
        if !all && !faces(t) {
            continue;
        }
        let w = cell_weight(light, &batch.cells, t, x, n);
        if w.is_nan() || w <= 0.0 {
            continue;
        }
        total += w;
        let k = t - first;
        if mask[(k / 32) as usize] & (1 << (k % 32)) != 0 {
            seen += w;
        }
    }
    // A fraction that underflows to 0 is none open, as in the WGSL.
    Some(seen / total).filter(|&f| f > 0.0)
}

/// A light's visibility seen from (x, n) (ray origin `origin`), None where nothing of it is
/// open: a weighted light's [`weighted_fraction`], else the open fraction of its targets.
fn visible_fraction(
    light: &GpuLight,
    batch: &PackedBatch,
    epoch: &EpochLayout,
    x: V,
    n: V,
    origin: V,
    hints: &mut ShadowHints,
) -> Option<f32> {
    let first = light.target_offset;
    if light.weighted == 1 {
        let targets = &batch.targets[first as usize..];
        return weighted_fraction(light, batch, x, n, |t| {
            !target_blocked(epoch, origin, &targets[t as usize], first + t, hints)
        });
    }
    // Visibility is the open fraction of the targets above the receiver's horizon (all of
    // them if none is): a target below it sends the receiver no light, so it says nothing
    // of the light's visibility. A cluster of ground VPLs spanning a wall otherwise counts
    // its targets behind the wall as blocked for the wall's receivers, though the horizon
    // already takes that part away: the bounce on a wall came out at half its value.
    let targets = &batch.targets[first as usize..(first + light.target_count) as usize];
    let facing = |tg: &[f32; 4]| target_faces(tg, x, n);
    let above = targets.iter().filter(|tg| facing(tg)).count() as u32;
    let mut open = 0u32;
    for (t, tg) in (first..).zip(targets) {
        if above > 0 && !facing(tg) {
            continue;
        }
        if !target_blocked(epoch, origin, tg, t, hints) {
            open += 1;
        }
    }
    if open == 0 {
        return None;
    }
    let considered = if above > 0 { above } else { light.target_count };
    Some(open as f32 / considered as f32)
}

/// Adds (or subtracts) a quantized contribution, wrapping as the kernel's u32 pairs do.
fn add_signed(sum: &mut [i64; 3], q: [i64; 3], subtract: bool) {
    for c in 0..3 {
        sum[c] = if subtract {
            sum[c].wrapping_sub(q[c])
        } else {
            sum[c].wrapping_add(q[c])
        };
    }
}

/// The summed fixed-point contribution to one texel of several sets of the batch's lights
/// (indices; signs applied, integer sums, so which lights are left out changes nothing of
/// the rest), the texel placed once: per set, its sum (all zero where the texel is absent
/// from the epoch). Also
/// records, as [`texel_sum_recording`] does, the factors (light, g, f) of every pair where a
/// light `record` marks lit the texel with g > 0. `hints` are the thread's
/// ([`ShadowHints`]: they change no bit).
#[allow(clippy::too_many_arguments)] // the twin's inputs, the record marks, two outputs, hints
pub fn texel_sums_of<S>(
    texel: &GpuTexel,
    batch: &PackedBatch,
    sets: impl Iterator<Item = S>,
    epoch: &EpochLayout,
    scale: f32,
    record: &[bool],
    out: &mut Vec<[i64; 3]>,
    terms: &mut Vec<(usize, f32, f32)>,
    hints: &mut ShadowHints,
) where
    S: Iterator<Item = usize>,
{
    out.clear();
    let placed = place_with_origin(texel, epoch);
    for set in sets {
        let mut sum = [0i64; 3];
        if let Some((x, n, origin)) = placed {
            for i in set {
                let light = &batch.lights[i];
                let Some((g, f)) = lit_factors(light, batch, epoch, x, n, origin, hints) else {
                    continue;
                };
                if g > 0.0 && record.get(i).copied().unwrap_or(false) {
                    terms.push((i, g, f));
                }
                add_signed(
                    &mut sum,
                    quantize_rgb(powered(light.c, g, f), scale),
                    light.subtract == 1,
                );
            }
        }
        out.push(sum);
    }
}

/// The summed fixed-point contribution of the batch's lights `lights` (indices; a culling
/// list's entries) to one texel, signs applied, recording the factors
/// (light index, g, f) of every pair where a light in `record` lit the texel with g > 0 —
/// where g ≤ 0 or NaN, or no target is open, a light gives zero at any power. `hints` are
/// the thread's ([`ShadowHints`]: they change no bit).
#[allow(clippy::too_many_arguments)] // the twin's inputs, the record marks, the output, hints
pub fn texel_sum_recording(
    texel: &GpuTexel,
    batch: &PackedBatch,
    lights: &[u32],
    epoch: &EpochLayout,
    scale: f32,
    record: &[bool],
    terms: &mut Vec<(u32, f32, f32)>,
    hints: &mut ShadowHints,
) -> [i64; 3] {
    let mut sum = [0i64; 3];
    let Some((x, n, origin)) = place_with_origin(texel, epoch) else {
        return sum;
    };
    for &entry in lights {
        let (i, unoccluded) = list_entry(entry);
        let light = &batch.lights[i as usize];
        let factors = if unoccluded {
            unoccluded_factors(light, batch, x, n)
        } else {
            lit_factors(light, batch, epoch, x, n, origin, hints)
        };
        let Some((g, f)) = factors else {
            continue;
        };
        if g > 0.0 && record.get(i as usize).copied().unwrap_or(false) {
            terms.push((i, g, f));
        }
        let q = quantize_rgb(powered(light.c, g, f), scale);
        add_signed(&mut sum, q, light.subtract == 1);
    }
    sum
}

/// A block light list's entry: the light's index, and whether culling proved the pair
/// unoccluded ([`super::cull::UNOCCLUDED`]).
fn list_entry(entry: u32) -> (u32, bool) {
    (
        entry & !super::cull::UNOCCLUDED,
        entry & super::cull::UNOCCLUDED != 0,
    )
}

/// [`lit_factors`] of a pair nothing stands between: visibility 1 without a ray (what every
/// open ray gives: the weighted sum over itself, or an open count over itself).
fn unoccluded_factors(light: &GpuLight, batch: &PackedBatch, x: V, n: V) -> Option<(f32, f32)> {
    let g = geometric(light, batch, x, n);
    let e = V::of(light.c).scale(g);
    if e.0 <= 0.0 && e.1 <= 0.0 && e.2 <= 0.0 {
        return None;
    }
    Some((g, 1.0))
}

/// The net fixed-point change of a texel when lights are re-powered: `lights` (indices into
/// the batch, which holds the new lights) each replace a light of the same shape whose
/// power was `old_power[i]` (the packed `c` of light i before). Geometry and visibility are
/// evaluated once and both powers quantized from them — the very f32 operations two
/// separate evaluations would do, so the bits equal subtracting the old and adding the new.
/// `hints` are the thread's ([`ShadowHints`]: they change no bit).
#[allow(clippy::too_many_arguments)] // the twin's inputs, the old powers, the output, hints
pub fn texel_relit_of(
    texel: &GpuTexel,
    batch: &PackedBatch,
    old_power: &[[f32; 4]],
    lights: &[u32],
    epoch: &EpochLayout,
    scale: f32,
    terms: &mut Vec<(u32, f32, f32)>,
    hints: &mut ShadowHints,
) -> [i64; 3] {
    let mut sum = [0i64; 3];
    let Some((x, n, origin)) = place_with_origin(texel, epoch) else {
        return sum;
    };
    let q = |e: V| quantize_rgb(e, scale);
    let lit_by = |e: V| e.0 > 0.0 || e.1 > 0.0 || e.2 > 0.0;
    for &entry in lights {
        let (i, unoccluded) = list_entry(entry);
        let light = &batch.lights[i as usize];
        let g = geometric(light, batch, x, n);
        let (new, old) = (
            V::of(light.c).scale(g),
            V::of(old_power[i as usize]).scale(g),
        );
        if !lit_by(new) && !lit_by(old) {
            continue;
        }
        let f = if unoccluded {
            Some(1.0)
        } else {
            visible_fraction(light, batch, epoch, x, n, origin, hints)
        };
        let Some(f) = f else {
            continue;
        };
        if g > 0.0 {
            terms.push((i, g, f));
        }
        let qn = if lit_by(new) { q(new.scale(f)) } else { [0; 3] };
        let qo = if lit_by(old) { q(old.scale(f)) } else { [0; 3] };
        for c in 0..3 {
            sum[c] = sum[c].wrapping_add(qn[c]).wrapping_sub(qo[c]);
        }
    }
    sum
}

/// Whether the segment origin + t·dir, 0 < t < t_max, meets the box [min, max].
fn segment_meets_box(origin: V, dir: V, t_max: f32, b: &[f32; 6]) -> bool {
    let inv = safe_inverse(dir);
    let t0 = V(b[0], b[1], b[2]).sub(origin).mul(inv);
    let t1 = V(b[3], b[4], b[5]).sub(origin).mul(inv);
    let lo = V(t0.0.min(t1.0), t0.1.min(t1.1), t0.2.min(t1.2));
    let hi = V(t0.0.max(t1.0), t0.1.max(t1.1), t0.2.max(t1.2));
    let near = lo.0.max(lo.1).max(lo.2).max(0.0);
    let far = hi.0.min(hi.1).min(hi.2).min(t_max);
    near <= far
}

/// The changed objects of a differential (per object id) and their instances in its two
/// epochs ([`EpochLayout::instances_of`]).
pub struct ChangedInstances {
    pub objects: Vec<bool>,
    pub old: Vec<(u32, u32)>,
    pub new: Vec<(u32, u32)>,
}

/// The net fixed-point change of a texel whose object did not change when the same lights
/// move from epoch `old` to `new`, evaluating only where it can differ (differential
/// re-evaluation; a changed object's texels are evaluated in full in each epoch instead),
/// visibility first. A light is looked at only if one of its shadow rays meets a changed
/// object's box (`boxes`, old and new places, padded); elsewhere both epochs give the same
/// bits. Then each ray the kernel would trace is tested against the changed instances
/// alone, in both epochs: where no ray meets one in one epoch and not the other, the
/// visibility is the same in both and so are the bits. Only where one does is the rest of
/// the scene traced (once per ray for the open counts of unweighted lights; for weighted
/// lights once per ray and epoch, as `weighted_fraction` asks in each), and the geometric
/// factor evaluated, once for both epochs.
///
/// For each light `record` marks whose visibility changed, pushes to `revisited` its index
/// and its factors (g, f) in the new epoch where it lights the texel there with g > 0
/// (None otherwise). Returns the change and the texel-light pairs looked at.
#[allow(clippy::too_many_arguments)]
pub fn texel_differential_of(
    texel: &GpuTexel,
    batch: &PackedBatch,
    lights: &[u32],
    old: &EpochLayout,
    new: &EpochLayout,
    changed: &ChangedInstances,
    boxes: &[[f32; 6]],
    scale: f32,
    record: &[bool],
    revisited: &mut Vec<(u32, Option<(f32, f32)>)>,
) -> ([i64; 3], u64) {
    let mut sum = [0i64; 3];
    // The object is in both epochs at the same place: one position, one origin.
    let (Some((x, n)), Some(_)) = (place(texel, new), place(texel, old)) else {
        return (sum, 0);
    };
    let origin = offset_origin(x, n);
    let mut looked_at = 0;
    for &i in lights {
        let light = &batch.lights[i as usize];
        let targets = &batch.targets
            [light.target_offset as usize..(light.target_offset + light.target_count) as usize];
        let ray = |tg: &[f32; 4]| {
            if tg[3] == 0.0 {
                (V::of(*tg).sub(origin), SHADOW_T_MAX)
            } else {
                (V::of(*tg), 3.402_823_5e38)
            }
        };
        let affected = targets.iter().any(|tg| {
            let (dir, t_max) = ray(tg);
            boxes
                .iter()
                .any(|b| segment_meets_box(origin, dir, t_max, b))
        });
        if !affected {
            continue;
        }
        looked_at += 1;
        let g = geometric(light, batch, x, n);
        let e = V::of(light.c).scale(g);
        if e.0 <= 0.0 && e.1 <= 0.0 && e.2 <= 0.0 {
            // Unlit in both epochs (lit_factors gives None whatever the visibility).
            continue;
        }
        // Whether the changed instances block a ray in the old and in the new epoch.
        let on_changed = |tg: &[f32; 4]| {
            let (dir, t_max) = ray(tg);
            (
                instances_hit(old, &changed.old, origin, dir, t_max),
                instances_hit(new, &changed.new, origin, dir, t_max),
            )
        };
        // A ray open in an epoch: no changed instance of that epoch blocks it and nothing
        // else does, the rest of the scene being the same in both (traced once, in the new
        // epoch without the changed instances; rays both epochs' changed instances block
        // need no trace). The same passes as the WGSL's `flipped_visibility`.
        let open_in = |tg: &[f32; 4]| {
            let (co, cn) = on_changed(tg);
            if co && cn {
                return (false, false);
            }
            let (dir, t_max) = ray(tg);
            if any_hit_skipping(new, &changed.objects, origin, dir, t_max) {
                return (false, false);
            }
            (!co, !cn)
        };
        let (now, before) = if light.weighted == 1 {
            // Only a ray the changed instances block in one epoch and not the other can
            // change the fraction (a superset of the weighted rays is looked at).
            if targets.iter().all(|tg| {
                let (o, n) = on_changed(tg);
                o == n
            }) {
                continue;
            }
            // Both fractions as `weighted_fraction` finds them in each epoch (a ray may be
            // traced for each, as in the WGSL).
            let open_at = |t: u32, epoch: &EpochLayout, instances: &[(u32, u32)]| {
                let (dir, t_max) = ray(&targets[t as usize]);
                !instances_hit(epoch, instances, origin, dir, t_max)
                    && !any_hit_skipping(new, &changed.objects, origin, dir, t_max)
            };
            let open_old = |t: u32| open_at(t, old, &changed.old);
            let open_new = |t: u32| open_at(t, new, &changed.new);
            let before = weighted_fraction(light, batch, x, n, open_old);
            let now = weighted_fraction(light, batch, x, n, open_new);
            if before == now {
                continue;
            }
            (now, before)
        } else {
            // The rays visible_fraction traces: the targets above the horizon, or all.
            let facing = |tg: &[f32; 4]| target_faces(tg, x, n);
            let above = targets.iter().filter(|tg| facing(tg)).count() as u32;
            let considered = || targets.iter().filter(|tg| above == 0 || facing(tg));
            if considered().all(|tg| {
                let (o, n) = on_changed(tg);
                o == n
            }) {
                continue;
            }
            // Open counts as the kernel finds them in each epoch.
            let (mut open_old, mut open_new) = (0u32, 0u32);
            for tg in considered() {
                let (o, nw) = open_in(tg);
                open_old += o as u32;
                open_new += nw as u32;
            }
            if open_old == open_new {
                continue;
            }
            let count = if above > 0 { above } else { light.target_count };
            let fraction = |open: u32| (open > 0).then(|| open as f32 / count as f32);
            (fraction(open_new), fraction(open_old))
        };
        if record.get(i as usize).copied().unwrap_or(false) {
            revisited.push((i, now.filter(|_| g > 0.0).map(|f| (g, f))));
        }
        let q = |f: Option<f32>| f.map_or([0; 3], |f| quantized_term(light.c, g, f, scale));
        let (qn, qo) = (q(now), q(before));
        for c in 0..3 {
            sum[c] = sum[c].wrapping_add(qn[c]).wrapping_sub(qo[c]);
        }
    }
    (sum, looked_at)
}

/// Irradiance (lx per channel) of a packed batch at an arbitrary point and unit normal, with
/// the same visibility (for probes; signs ignored).
pub fn point_irradiance(x: Vec3, n: Vec3, batch: &PackedBatch, epoch: &EpochLayout) -> Vec3 {
    let (x, n) = (V(x.x, x.y, x.z), V(n.x, n.y, n.z));
    let origin = offset_origin(x, n);
    let mut sum = V(0.0, 0.0, 0.0);
    let mut hints = ShadowHints::new();
    for light in &batch.lights {
        if let Some(e) = lit(light, batch, epoch, x, n, origin, &mut hints) {
            sum = sum.add(e);
        }
    }
    Vec3::new(sum.0, sum.1, sum.2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_is_libms_to_the_bit() {
        let mut edges = vec![
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            8_388_607.5,
            -8_388_607.5,
            8_388_608.0,
            -8_388_608.0,
            16_777_217.0,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            4.611_686e18,
            -4.611_686e18,
        ];
        for k in -40i32..40 {
            let v = k as f32 * 0.25;
            edges.extend([
                v,
                f32::from_bits(v.to_bits() + 1),
                f32::from_bits(v.to_bits().wrapping_sub(1)),
            ]);
        }
        // And a million bit patterns from a fixed sequence (every sign, exponent, mantissa).
        let mut x = 0x9e37_79b9u32;
        for _ in 0..1_000_000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            edges.push(f32::from_bits(x));
        }
        for v in edges {
            let (ours, libm) = (floor(v), v.floor());
            assert!(
                ours.to_bits() == libm.to_bits() || (ours.is_nan() && libm.is_nan()),
                "floor({v:e}): {ours:e} against {libm:e}"
            );
        }
    }

    /// A 1 m square light at y = 2 facing down, packed with S shadow samples, and a floor
    /// receiver under it.
    fn square_light(samples: u32) -> (PackedBatch, V, V) {
        let light = VirtualLight::Polygon {
            vertices: vec![
                Vec3::new(-0.5, 2.0, -0.5),
                Vec3::new(0.5, 2.0, -0.5),
                Vec3::new(0.5, 2.0, 0.5),
                Vec3::new(-0.5, 2.0, 0.5),
            ],
            normal: Vec3::NEG_Y,
            radiance: Vec3::ONE,
            shadow_points: Default::default(),
        };
        let settings = super::super::AccumulateSettings {
            shadow_samples: samples,
            ..Default::default()
        };
        let targets = super::super::shadow_targets(&light, &settings);
        let batch = pack(&[(&light, false, &targets[..])]);
        (batch, V(0.1, 0.0, 0.0), V(0.0, 1.0, 0.0))
    }

    /// Adaptive shadow sampling: a pair in full view or in full shadow traces the detector's
    /// rays alone (S_min) and computes no weight; a penumbra traces the cells as well; every
    /// ray at most once.
    #[test]
    fn only_a_penumbra_traces_the_cells() {
        let (batch, x, n) = square_light(16);
        let light = &batch.lights[0];
        assert_eq!((light.coarse_count, light.target_count), (5, 21));
        let count = |open: &dyn Fn(u32) -> bool| {
            let mut traced = Vec::new();
            let f = weighted_fraction(light, &batch, x, n, |t| {
                traced.push(t);
                open(t)
            });
            let mut unique = traced.clone();
            unique.dedup();
            assert_eq!(unique, traced, "a ray traced twice");
            (traced.len(), f)
        };
        assert_eq!(count(&|_| true), (5, Some(1.0)));
        assert_eq!(count(&|_| false), (5, None));
        // One corner hidden: a penumbra; the cells' rays decide, weighted.
        let (traced, f) = count(&|t| t != 0);
        assert_eq!(traced, 21);
        assert_eq!(f, Some(1.0), "every cell open");
        // Half the cells hidden (those aimed at x < 0): about half the light.
        let aims: Vec<f32> = batch.targets.iter().map(|t| t[0]).collect();
        let (traced, f) = count(&|t| t == 0 || aims[t as usize] > 0.0);
        let f = f.unwrap();
        assert_eq!(traced, 21);
        assert!(f > 0.4 && f < 0.6, "{f}");
        // S = 4: the 2 × 2 cells are their own detector.
        let (batch, x, n) = square_light(4);
        let light = &batch.lights[0];
        assert_eq!((light.coarse_count, light.target_count), (0, 4));
        let mut traced = 0;
        assert_eq!(
            weighted_fraction(light, &batch, x, n, |_| {
                traced += 1;
                true
            }),
            Some(1.0)
        );
        assert_eq!(traced, 4);
    }

    #[test]
    fn quantization_splits_exactly_and_clamps() {
        let s = 2f32.powi(20);
        assert_eq!(quantize(1.0, s), 1 << 20);
        assert_eq!(quantize(-1.0, s), -(1 << 20));
        assert_eq!(quantize(3.0e9, 1.0), 3_000_000_000);
        assert_eq!(quantize(-4_398_047_559_680.0, 1.0), -4_398_047_559_680);
        assert_eq!(quantize(f32::INFINITY, s), 4_611_686_018_427_387_904);
        assert_eq!(quantize(f32::NAN, s), 0);
    }

    /// The split of [`quantize`] as the WGSL does it, for every value (the fast path's
    /// reference).
    fn quantize_by_split(e: f32, scale: f32) -> i64 {
        let v = floor(e * scale + 0.5);
        if v.is_nan() {
            return 0;
        }
        let v = v.clamp(-4.611_686e18, 4.611_686e18);
        let hi = floor(v * (1.0 / 4_294_967_296.0));
        let lo = v - hi * 4_294_967_296.0;
        ((hi as i64) << 32).wrapping_add(lo as i64)
    }

    #[test]
    fn quantization_skips_the_split_only_where_it_gives_the_same() {
        let mut values = vec![0.0f32, -0.0, 0.4, 0.5, 0.6, 1.0, -0.5, -0.6, -1.0];
        for k in [16, 23, 24, 31, 32, 33, 40] {
            let p = 2f32.powi(k);
            values.extend([p, -p, p * 0.999_999_9, p * 1.000_000_1, -p * 0.999_999_9]);
        }
        let mut x = 0x2545_f491u32;
        for _ in 0..100_000 {
            // xorshift: magnitudes over the whole range, both signs.
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            values.push(f32::from_bits(x & 0xdfff_ffff) * if x & 1 == 0 { 1.0 } else { -1.0 });
        }
        for &v in &values {
            for scale in [1.0, 65536.0, 2f32.powi(-20)] {
                assert_eq!(
                    quantize(v, scale),
                    quantize_by_split(v, scale),
                    "{v:e} at {scale}"
                );
            }
        }
    }

    /// A few random values of every kind a slab test meets: ordinary coordinates, zeros of
    /// both signs, tiny and huge magnitudes, infinities (an empty box's bounds).
    fn awkward(x: &mut u32) -> f32 {
        *x ^= *x << 13;
        *x ^= *x >> 17;
        *x ^= *x << 5;
        let pick = [
            0.0,
            -0.0,
            1e-40,
            -3e-39,
            1e30,
            -1e38,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        match *x % 4 {
            0 => pick[(*x >> 8) as usize % pick.len()],
            1 => ((*x >> 8) % 9) as f32 * 0.25 - 1.0,
            _ => ((*x >> 8) as f32 / 16_777_216.0) * 4.0 - 2.0,
        }
    }

    #[test]
    fn slab_comparisons_answer_as_the_twins_min_and_max() {
        let mut x = 0x9e37_79b9u32;
        let mut met = [0usize; 2];
        for _ in 0..200_000 {
            let mut lo = [0.0f32; 3];
            let mut hi = [0.0f32; 3];
            for a in 0..3 {
                let (p, q) = (awkward(&mut x), awkward(&mut x));
                lo[a] = p.min(q);
                hi[a] = p.max(q);
            }
            let node = GpuBvhNode {
                min: lo,
                count: 0,
                max: hi,
                index: 0,
            };
            let finite = |x: &mut u32| loop {
                let v = awkward(x);
                if v.is_finite() {
                    return v;
                }
            };
            let o = V(finite(&mut x), finite(&mut x), finite(&mut x));
            let d = V(finite(&mut x), finite(&mut x), finite(&mut x));
            let t_max = [1.0, SHADOW_T_MAX, 3.402_823_5e38][(x % 3) as usize];
            let inv = safe_inverse(d);
            let twin = slab(&node, o, inv, t_max, false);
            assert_eq!(
                slab(&node, o, inv, t_max, true),
                twin,
                "box {lo:?}–{hi:?}, ray {o:?} + t·{d:?} up to {t_max}"
            );
            met[twin as usize] += 1;
        }
        assert!(met[0] > 10_000 && met[1] > 10_000, "{met:?}");
    }

    /// A demo scene's first epoch as the kernel sees it, twice: as laid out, and with the
    /// shadow hints and the slab's comparisons turned off (the walk as the WGSL's).
    fn epochs_of(scene: &crate::scene::Scene) -> (EpochLayout, EpochLayout) {
        let bvh = crate::trace::SceneBvh::build(scene.current(), None);
        let layout = GpuSceneLayout::from_scene(&bvh);
        let fast = EpochLayout::new(layout.clone());
        let mut twin = EpochLayout::new(layout);
        twin.hints_exact = false;
        twin.boxes_are_numbers = false;
        (fast, twin)
    }

    #[test]
    fn shadow_hints_answer_as_the_walk() {
        for scene in [
            crate::scene::demo::cornell(),
            crate::scene::demo::warehouse(2),
        ] {
            let (fast, twin) = epochs_of(&scene);
            // Real scenes' BVHs meet both preconditions: else the speed-ups are off.
            assert!(fast.hints_exact && fast.boxes_are_numbers);
            let b = scene.current().bounds();
            let at = |u: Vec3| b.min + (b.max - b.min) * u;
            let mut x = 0x1234_5678u32;
            let mut unit = || {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x >> 8) as f32 / 16_777_216.0
            };
            let mut hints = ShadowHints::new();
            let mut fresh_hints = ShadowHints::new();
            let (mut blocked, mut rays) = (0, 0);
            for target in 0..64u32 {
                let tg = at(Vec3::new(unit(), unit(), unit()));
                let tg = [tg.x, tg.y, tg.z, 0.0];
                // Receivers along a short line, as a block's texels see one light; every
                // other line runs through the target and on past it, so that a hinted
                // occluder is also met behind the receiver or past the target.
                let start = at(Vec3::new(unit(), unit(), unit()));
                let end = if target % 2 == 0 {
                    start + (b.max - b.min) * 0.05
                } else {
                    start + (Vec3::new(tg[0], tg[1], tg[2]) - start) * 2.0
                };
                for k in 0..64 {
                    let p = start + (end - start) * (k as f32 / 63.0);
                    let origin = V(p.x, p.y, p.z);
                    let got = target_blocked(&fast, origin, &tg, target, &mut hints);
                    let walk = target_blocked(&twin, origin, &tg, target, &mut fresh_hints);
                    assert_eq!(got, walk, "ray from {p} to {tg:?}");
                    blocked += walk as u32;
                    rays += 1;
                }
            }
            assert_eq!(fresh_hints.taken, 0, "no hint where they are off");
            assert!(
                hints.taken > blocked as u64 / 4 && blocked < rays,
                "{} of {blocked} blocked rays (of {rays}) answered by a hint",
                hints.taken
            );
        }
    }

    #[test]
    fn own_atan2_is_accurate() {
        for i in 0..2000 {
            let a = i as f32 / 2000.0 * std::f32::consts::PI;
            let (y, x) = (a.sin().abs(), a.cos());
            let got = atan2_pos(y, x);
            assert!(
                (got - y.atan2(x)).abs() < 3e-7,
                "{a}: {got} vs {}",
                y.atan2(x)
            );
        }
    }

    #[test]
    fn disk_corner_constants_are_exact_f32() {
        for (k, c) in DISK_CORNERS.iter().enumerate() {
            let phi = k as f64 / DISK_SIDES as f64 * 2.0 * std::f64::consts::PI;
            assert!(
                (c[0] as f64 - phi.cos()).abs() < 1e-7 && (c[1] as f64 - phi.sin()).abs() < 1e-7
            );
        }
        let n = DISK_SIDES as f64;
        let exact =
            (2.0 * std::f64::consts::PI / (n * (2.0 * std::f64::consts::PI / n).sin())).sqrt();
        assert!((DISK_AREA_SCALE as f64 - exact).abs() < 1e-7);
    }

    /// The profile map reproduces a table's own lookup.
    #[test]
    fn profile_map_follows_the_table() {
        let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 1000 1 5 3 1 1 0.5 0.5 0.1\n1 1 100\n\
                   0 30 60 90 120\n0 90 180\n500 800 600 100 0\n400 900 700 200 0\n500 800 600 100 0\n";
        let table = std::sync::Arc::new(
            crate::scene::photometry::PhotometricTable::parse_ies(ies).unwrap(),
        );
        let profile = EmissionProfile::Photometric(table);
        let light = GpuLight {
            profile: PROFILE_TABLE,
            ..Default::default()
        };
        let map = profile_map(&profile);
        for k in 0..500 {
            let a = k as f32 * 0.37;
            let d = Vec3::new(a.cos() * 0.7, (a * 1.3).sin(), -(a * 0.7).cos()).normalize();
            let got = profile_value(&light, &map, V(d.x, d.y, d.z));
            let want = profile.relative_intensity(d);
            assert!((got - want).abs() < 4e-3, "{d}: {got} vs {want}");
        }
    }
}
