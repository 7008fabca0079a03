//! Similarity clustering inside an octree cell (paper Section 4.1): at most K virtual lights
//! per cell, polygons where VPLs lie on a plane, disks for the rest.
//!
//! 1. Greedy plane clustering on the 4-D vector (n, d̃), d̃ = n·(p − c)·sin σn / σd, with
//!    ε = sin σn: in order of decreasing weight ([`weight`]: the VPL's share of its path's
//!    luminous energy, a stand-in for its flux that no power edit changes), each unassigned VPL seeds a cluster of every
//!    unassigned VPL within ε of it (a hash grid of cell ε makes this linear).
//! 2. Clusters with at least `min_support` VPLs are planes. If all clusters fit in K, every
//!    plane becomes a polygon and every small cluster a disk; otherwise the K − 1 largest
//!    planes become polygons and the remaining VPLs are k-means clustered by normal into
//!    K − (polygons) disks.
//! 3. A polygon is cut from the surfaces its VPLs lie on ([`Surfaces`]): each distinct
//!    triangle (with the side the VPLs face) clipped to the cell, the pieces' convex hull
//!    on their area-weighted mean plane, cut to the VPLs' bounding rectangle on that plane
//!    widened to a grid of an eighth of the cell (at least half a step of margin), its
//!    minimum-area rectangle where it has more than four corners, clipped to the cell
//!    again. Its shadow rays aim at the points of those pieces nearest its stratified
//!    points. So the shape is a function of which triangles hold its VPLs and of their
//!    extent to an eighth of the cell, not of where exactly the VPLs fell or how many there
//!    are: a path re-traced elsewhere on the same surfaces almost always changes only the
//!    cluster's power, which the engine re-powers from recorded contributions instead of
//!    evaluating the light anew. Without the triangles (a scene-less clustering, or VPLs on an object already
//!    deleted whose paths are not re-traced yet) the polygon is fitted to the VPLs: the
//!    minimum-area rectangle of their projections grown by half their spacing, shadow rays
//!    aimed at the member VPLs. Border handling: cell faces within σn of parallel to the
//!    polygon are not clipped against (a polygon on a surface lying along a cell face would
//!    otherwise be cut by rounding).
//! 4. A disk sits at the VPL nearest the cluster's weighted centroid, faces the weighted
//!    mean normal, and has radius √2·(RMS in-plane spread), at least 5% of
//!    the cell's half size (a single VPL is a small disk, never a point).
//!
//! Radiances are chosen so that each light's flux is exactly its VPLs' flux: π·L·A = Φ.
//!
//! One concept: clustering a cell's VPLs into at most K polygon and disk lights, with the
//! fitting that makes the shapes.

use super::clip;
use crate::paths::Vpl;
use crate::scene::{ObjectId, SceneState};
use crate::trace::offset_ray_origin;
use crate::virtual_light::{
    polygon_area, ShadowPoints, VirtualLight, CLUSTER_GRIDS, MAX_POLYGON_VERTICES,
};
use glam::{DVec3, Vec2, Vec3, Vec4};
use std::collections::HashMap;

/// Settings of the per-cell clustering.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimilaritySettings {
    /// Most virtual lights per cell (K).
    pub max_lights: usize,
    /// Normal tolerance σn (radians).
    pub normal_tolerance: f32,
    /// Offset tolerance σd as a fraction of the cell size.
    pub offset_tolerance: f32,
    /// Fewest VPLs a polygon needs (pmin).
    pub min_support: usize,
}

impl Default for SimilaritySettings {
    fn default() -> Self {
        SimilaritySettings {
            max_lights: 4,
            normal_tolerance: 1f32.to_radians(),
            offset_tolerance: 0.01,
            min_support: 10,
        }
    }
}

/// The surfaces VPLs lie on, as the scene has them now.
pub trait Surfaces {
    /// World-space corners of `triangle` of `object`; None where the scene has no such
    /// triangle.
    fn triangle(&self, object: ObjectId, triangle: u32) -> Option<[Vec3; 3]>;
}

impl Surfaces for SceneState {
    fn triangle(&self, object: ObjectId, triangle: u32) -> Option<[Vec3; 3]> {
        self.world_triangle(object, triangle)
    }
}

/// No scene behind the VPLs: every plane cluster's polygon is fitted to its VPLs.
pub struct NoSurfaces;

impl Surfaces for NoSurfaces {
    fn triangle(&self, _: ObjectId, _: u32) -> Option<[Vec3; 3]> {
        None
    }
}

/// The octree cell a clustering works in, with its settings.
#[derive(Clone, Copy)]
struct Cell<'a> {
    min: Vec3,
    size: f32,
    settings: &'a SimilaritySettings,
}

impl Cell<'_> {
    /// Clips a planar polygon to the cell, skipping faces within σn of parallel to its plane
    /// (a polygon on a surface lying along a cell face would otherwise be cut by rounding).
    fn clip(&self, poly: Vec<Vec3>, normal: Vec3) -> Vec<Vec3> {
        let max = self.min + Vec3::splat(self.size);
        let tolerance = self.settings.normal_tolerance;
        let axes = (0..3).filter(|&axis| {
            let mut e = Vec3::ZERO;
            e[axis] = 1.0;
            normal.dot(e).abs() <= tolerance.cos()
        });
        clip::clip_box(poly, axes, &self.min, &max)
    }
}

/// A virtual light made from VPLs, with the exact flux of the VPLs it stands for.
#[derive(Clone, Debug, PartialEq)]
pub struct ClusteredLight {
    pub light: VirtualLight,
    /// Σ flux of its VPLs (lm per channel, summed in f64).
    pub flux: DVec3,
    pub vpl_count: usize,
}

/// Clusters the VPLs of one cell (`vpls` in canonical order) into at most K virtual lights.
pub fn cluster_cell(
    vpls: &[Vpl],
    cell_min: Vec3,
    cell_size: f32,
    s: &SimilaritySettings,
    surfaces: &dyn Surfaces,
) -> Vec<ClusteredLight> {
    let vpls: Vec<&Vpl> = vpls.iter().filter(|v| v.flux.max_element() > 0.0).collect();
    if vpls.is_empty() {
        return Vec::new();
    }
    let center = cell_min + Vec3::splat(cell_size * 0.5);
    let sigma_d = (s.offset_tolerance * cell_size).max(f32::MIN_POSITIVE);
    let eps = s.normal_tolerance.sin();
    let scale = eps / sigma_d;
    let key: Vec<Vec4> = vpls
        .iter()
        .map(|v| v.normal.extend(v.normal.dot(v.position - center) * scale))
        .collect();
    let mut order: Vec<usize> = (0..vpls.len()).collect();
    order.sort_by(|&a, &b| weight(vpls[b]).total_cmp(&weight(vpls[a])).then(a.cmp(&b)));

    // Greedy plane clustering with a hash grid of cell ε over the 4-D keys.
    let cell_of = |k: Vec4| (k / eps).floor().as_ivec4().to_array();
    let mut grid: HashMap<[i32; 4], Vec<usize>> = HashMap::new();
    for (i, &k) in key.iter().enumerate() {
        grid.entry(cell_of(k)).or_default().push(i);
    }
    let mut assigned = vec![false; vpls.len()];
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for &seed in &order {
        if assigned[seed] {
            continue;
        }
        let c = cell_of(key[seed]);
        let mut members = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for dw in -1..=1 {
                        let at = [c[0] + dx, c[1] + dy, c[2] + dz, c[3] + dw];
                        for &j in grid.get(&at).into_iter().flatten() {
                            if !assigned[j] && key[j].distance(key[seed]) <= eps {
                                members.push(j);
                            }
                        }
                    }
                }
            }
        }
        members.sort_unstable();
        for &j in &members {
            assigned[j] = true;
        }
        clusters.push(members);
    }
    // Largest first (ties by first member, which is canonical).
    clusters.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));

    let cell = Cell {
        min: cell_min,
        size: cell_size,
        settings: s,
    };
    let k = s.max_lights.max(1);
    let mut out = Vec::new();
    let mut rest: Vec<usize> = Vec::new();
    if clusters.len() <= k {
        for c in &clusters {
            let polygon = (c.len() >= s.min_support)
                .then(|| polygon_light(&vpls, c, cell, surfaces))
                .flatten();
            // A plane whose clipped polygon has no area still carries its flux, as a disk.
            out.push(polygon.unwrap_or_else(|| disk_light(&vpls, c, cell_size)));
        }
        return out;
    }
    let mut polygons = 0;
    for c in &clusters {
        if polygons < k - 1 && c.len() >= s.min_support {
            if let Some(p) = polygon_light(&vpls, c, cell, surfaces) {
                out.push(p);
                polygons += 1;
                continue;
            }
        }
        rest.extend_from_slice(c);
    }
    rest.sort_unstable();
    if !rest.is_empty() {
        let disks = (k - polygons).max(1);
        for group in kmeans_by_normal(&vpls, &rest, disks) {
            out.push(disk_light(&vpls, &group, cell_size));
        }
    }
    out
}

fn flux_of(vpls: &[&Vpl], members: &[usize]) -> DVec3 {
    members.iter().map(|&i| vpls[i].flux.as_dvec3()).sum()
}

/// What weighs a VPL in its cluster's shape: its share of its path's luminous energy (the
/// surface's reflectance luminance), not its flux. Russian roulette keeps a path's luminous
/// energy, so this follows the flux up to colour, yet no edit of an emitter's power or
/// colour moves a shape: such an edit re-powers every light it touches.
fn weight(v: &Vpl) -> f64 {
    (v.reflectance as f64).max(1e-30)
}

/// What weighs a VPL in a disk's place, normal and size: its luminous flux. A disk stands
/// for VPLs scattered over a curved or cluttered patch, and only the flux says which side of
/// it the light is on: weighted by reflectance, a disk on a column half in sun turned its
/// face half away from the sunlit side, and the ground at the column's foot, 2 cm from a
/// sunlit face, got none of its light (courtyard_sun: 1,747 lx where the reference gives
/// 2,599). So a power edit moves the disks that hold the edited emitter's VPLs (they are
/// evaluated again); polygons keep their shape.
fn disk_weight(v: &Vpl) -> f64 {
    (crate::paths::emitter::luminance(v.flux) as f64).max(1e-30)
}

/// The polygonal light of a plane cluster, cut from its surfaces where the scene has them
/// all, else fitted to its VPLs; None if its clipped polygon has no area.
fn polygon_light(
    vpls: &[&Vpl],
    members: &[usize],
    cell: Cell,
    surfaces: &dyn Surfaces,
) -> Option<ClusteredLight> {
    match surface_pieces(vpls, members, cell, surfaces) {
        Some(pieces) => surface_polygon(vpls, members, &pieces, cell),
        None => fitted_polygon(vpls, members, cell),
    }
}

/// A triangle a plane cluster's VPLs lie on, clipped to the cell, with the side they face.
struct Piece {
    corners: Vec<Vec3>,
    normal: Vec3,
    area: f64,
}

/// The distinct triangles the members lie on (by object, triangle and facing side, in that
/// order), clipped to the cell, those of no area left out; None if the scene lacks any of
/// them or none has area.
fn surface_pieces(
    vpls: &[&Vpl],
    members: &[usize],
    cell: Cell,
    surfaces: &dyn Surfaces,
) -> Option<Vec<Piece>> {
    let mut faces: Vec<(ObjectId, u32, [u32; 3])> = members
        .iter()
        .map(|&i| {
            let v = vpls[i];
            (v.object, v.triangle, v.normal.to_array().map(f32::to_bits))
        })
        .collect();
    faces.sort_unstable();
    faces.dedup();
    let mut pieces = Vec::with_capacity(faces.len());
    for (object, triangle, normal) in faces {
        let corners = surfaces.triangle(object, triangle)?;
        let normal = Vec3::from_array(normal.map(f32::from_bits));
        let corners = cell.clip(corners.to_vec(), normal);
        let area = polygon_area(&corners);
        if corners.len() >= 3 && area > 0.0 {
            pieces.push(Piece {
                corners,
                normal,
                area,
            });
        }
    }
    (!pieces.is_empty()).then_some(pieces)
}

/// The polygon of a plane cluster cut from its surface pieces (module docs, step 3).
fn surface_polygon(
    vpls: &[&Vpl],
    members: &[usize],
    pieces: &[Piece],
    cell: Cell,
) -> Option<ClusteredLight> {
    let total_area: f64 = pieces.iter().map(|p| p.area).sum();
    let normal = pieces
        .iter()
        .map(|p| p.normal.as_dvec3() * p.area)
        .sum::<DVec3>()
        .normalize_or_zero();
    if normal == DVec3::ZERO {
        return None;
    }
    let offset = pieces
        .iter()
        .map(|p| {
            let centroid: DVec3 =
                p.corners.iter().map(|c| c.as_dvec3()).sum::<DVec3>() / p.corners.len() as f64;
            normal.dot(centroid) * p.area
        })
        .sum::<f64>()
        / total_area;
    let n32 = normal.as_vec3();
    let (t, b) = crate::paths::qmc::orthonormal_basis(n32);
    let (t, b) = (t.as_dvec3(), b.as_dvec3());
    let origin = normal * offset;
    let pts: Vec<Vec2> = pieces
        .iter()
        .flat_map(|p| &p.corners)
        .map(|c| {
            let d = c.as_dvec3() - origin;
            Vec2::new(d.dot(t) as f32, d.dot(b) as f32)
        })
        .collect();
    let to3 = |p: Vec2| (origin + t * p.x as f64 + b * p.y as f64).as_vec3();
    let lift_and_clip = |outline: Vec<Vec2>| {
        let lifted = outline.into_iter().map(to3).collect();
        cell.clip(lifted, n32)
    };
    // Only where on the pieces the VPLs fell, to a grid of an eighth of the cell with at
    // least half a step of margin: the light stays where it arrived (a wall lit on one side
    // of a shadow's edge), yet a VPL moving within a grid step changes nothing.
    let step = cell.size as f64 / 8.0;
    let (mut lo, mut hi) = (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY));
    for &i in members {
        let d = vpls[i].position.as_dvec3() - origin;
        let q = Vec2::new(d.dot(t) as f32, d.dot(b) as f32);
        lo = lo.min(q);
        hi = hi.max(q);
    }
    let below = |x: f32| ((x as f64 / step - 0.5).floor() * step) as f32;
    let above = |x: f32| ((x as f64 / step + 0.5).ceil() * step) as f32;
    let (min, max) = (lo.to_array().map(below), hi.to_array().map(above));
    let hull = clip::clip_box(
        convex_hull(&pts),
        0..2,
        &Vec2::from_array(min),
        &Vec2::from_array(max),
    );
    if hull.len() < 3 {
        return None;
    }
    let mut vertices = lift_and_clip(hull.clone());
    if hull.len() > 4 || vertices.len() > MAX_POLYGON_VERTICES {
        // Clipping a rectangle to the cell gives at most 4 + 6 corners.
        let (corner, u, v, extent) = min_area_rectangle(&hull)?;
        vertices = lift_and_clip(vec![
            corner,
            corner + u * extent.x,
            corner + u * extent.x + v * extent.y,
            corner + v * extent.y,
        ]);
    }
    let area = polygon_area(&vertices);
    if vertices.len() < 3 || area <= 0.0 {
        return None;
    }
    let flux = flux_of(vpls, members);
    let radiance = (flux / (std::f64::consts::PI * area)).as_vec3();
    let mut light = VirtualLight::Polygon {
        vertices,
        normal: n32,
        radiance,
        shadow_points: ShadowPoints::default(),
    };
    aim_shadows_at_pieces(&mut light, pieces);
    Some(ClusteredLight {
        light,
        flux,
        vpl_count: members.len(),
    })
}

/// Aims the light's shadow rays at the points of its surface pieces nearest its stratified
/// shape points, each lifted off its surface to the side the VPLs face: points on real
/// surfaces, as [`ShadowPoints`] asks, that no re-traced path moves.
fn aim_shadows_at_pieces(light: &mut VirtualLight, pieces: &[Piece]) {
    aim_shadows(light, |p| {
        let (q, n) = pieces
            .iter()
            .map(|piece| {
                (
                    closest_on_polygon(&piece.corners, piece.normal, p),
                    piece.normal,
                )
            })
            .min_by(|a, b| {
                (a.0 - p)
                    .length_squared()
                    .total_cmp(&(b.0 - p).length_squared())
            })
            .expect("a surface polygon has pieces");
        offset_ray_origin(q, n)
    });
}

/// Sets an area light's shadow targets: `target` of its centre, of its detector's corners and
/// of the sample point of each of its [`VirtualLight::shadow_cells`] for every grid of
/// [`CLUSTER_GRIDS`].
fn aim_shadows(light: &mut VirtualLight, target: impl Fn(Vec3) -> Vec3) {
    let centre = light.centre().map(&target);
    let corners = light.shadow_corners().into_iter().map(&target).collect();
    let levels = CLUSTER_GRIDS
        .iter()
        .map(|&grid| {
            light
                .shadow_cells(grid)
                .iter()
                .map(|c| target(c.sample))
                .collect()
        })
        .collect();
    if let VirtualLight::Polygon { shadow_points, .. } | VirtualLight::Disk { shadow_points, .. } =
        light
    {
        *shadow_points = ShadowPoints {
            centre,
            corners,
            levels,
        };
    }
}

/// The point of a convex planar polygon (unit normal `n`) nearest `p`.
fn closest_on_polygon(corners: &[Vec3], n: Vec3, p: Vec3) -> Vec3 {
    let q = p - n * n.dot(p - corners[0]);
    let k = corners.len();
    let side = |i: usize| n.dot((corners[(i + 1) % k] - corners[i]).cross(q - corners[i]));
    let sides: Vec<f32> = (0..k).map(side).collect();
    if sides.iter().all(|&s| s >= 0.0) || sides.iter().all(|&s| s <= 0.0) {
        return q;
    }
    (0..k)
        .map(|i| {
            let (a, b) = (corners[i], corners[(i + 1) % k]);
            let ab = b - a;
            let t = ((q - a).dot(ab) / ab.length_squared().max(f32::MIN_POSITIVE)).clamp(0.0, 1.0);
            a + ab * t
        })
        .min_by(|a, b| {
            (*a - q)
                .length_squared()
                .total_cmp(&(*b - q).length_squared())
        })
        .expect("a polygon has corners")
}

/// The polygon of a plane cluster fitted to its VPLs (module docs, step 3, without the
/// scene's triangles).
fn fitted_polygon(vpls: &[&Vpl], members: &[usize], cell: Cell) -> Option<ClusteredLight> {
    let flux = flux_of(vpls, members);
    let mut normal = DVec3::ZERO;
    for &i in members {
        normal += vpls[i].normal.as_dvec3() * weight(vpls[i]);
    }
    let normal = normal.normalize_or_zero();
    if normal == DVec3::ZERO {
        return None;
    }
    let total_w: f64 = members.iter().map(|&i| weight(vpls[i])).sum();
    let offset: f64 = members
        .iter()
        .map(|&i| normal.dot(vpls[i].position.as_dvec3()) * weight(vpls[i]))
        .sum::<f64>()
        / total_w;
    let n32 = normal.as_vec3();
    let (t, b) = crate::paths::qmc::orthonormal_basis(n32);
    let origin = normal * offset;
    let pts: Vec<Vec2> = members
        .iter()
        .map(|&i| {
            let p = vpls[i].position.as_dvec3() - origin;
            Vec2::new(p.dot(t.as_dvec3()) as f32, p.dot(b.as_dvec3()) as f32)
        })
        .collect();
    let (corner, axis_u, axis_v, extent) = min_area_rectangle(&pts)?;
    // Grow by half the sample spacing.
    let spacing = ((extent.x.max(1e-6) * extent.y.max(1e-6)) / members.len() as f32).sqrt();
    let grow = 0.5 * spacing;
    let (w, h) = (extent.x + 2.0 * grow, extent.y + 2.0 * grow);
    let c2 = corner - axis_u * grow - axis_v * grow;
    let to3 = |p: Vec2| (origin + t.as_dvec3() * p.x as f64 + b.as_dvec3() * p.y as f64).as_vec3();
    let rect = vec![
        to3(c2),
        to3(c2 + axis_u * w),
        to3(c2 + axis_u * w + axis_v * h),
        to3(c2 + axis_v * h),
    ];
    let clipped = cell.clip(rect, n32);
    let area = polygon_area(&clipped);
    if clipped.len() < 3 || area <= 0.0 {
        return None;
    }
    let radiance = (flux / (std::f64::consts::PI * area)).as_vec3();
    let mut light = VirtualLight::Polygon {
        vertices: clipped,
        normal: n32,
        radiance,
        shadow_points: ShadowPoints::default(),
    };
    aim_shadows_at_vpls(&mut light, vpls, members);
    Some(ClusteredLight {
        light,
        flux,
        vpl_count: members.len(),
    })
}

/// Snaps the light's stratified shape points to the nearest member VPLs (see
/// [`ShadowPoints`]), each lifted off its surface towards the side its light arrived from.
fn aim_shadows_at_vpls(light: &mut VirtualLight, vpls: &[&Vpl], members: &[usize]) {
    aim_shadows(light, |p| {
        let v = members
            .iter()
            .map(|&i| vpls[i])
            .min_by(|a, b| {
                (a.position - p)
                    .length_squared()
                    .total_cmp(&(b.position - p).length_squared())
            })
            .expect("a cluster has members");
        offset_ray_origin(v.position, v.normal)
    });
}

/// Minimum-area enclosing rectangle of 2-D points (rotating calipers over the hull):
/// (corner, unit u axis, unit v axis, (width, height)).
fn min_area_rectangle(pts: &[Vec2]) -> Option<(Vec2, Vec2, Vec2, Vec2)> {
    let hull = convex_hull(pts);
    if hull.is_empty() {
        return None;
    }
    if hull.len() < 3 {
        // Collinear or single: a degenerate rectangle along the points.
        let a = hull[0];
        let b = *hull.last().unwrap();
        let u = (b - a).normalize_or(Vec2::X);
        return Some((a, u, u.perp(), Vec2::new((b - a).length(), 0.0)));
    }
    let mut best: Option<(f32, Vec2, Vec2, Vec2, Vec2)> = None;
    for i in 0..hull.len() {
        let u = (hull[(i + 1) % hull.len()] - hull[i]).normalize_or_zero();
        if u == Vec2::ZERO {
            continue;
        }
        let v = u.perp();
        let (mut lo, mut hi) = (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY));
        for p in &hull {
            let q = Vec2::new(p.dot(u), p.dot(v));
            lo = lo.min(q);
            hi = hi.max(q);
        }
        let ext = hi - lo;
        let area = ext.x * ext.y;
        if best.is_none_or(|b| area < b.0) {
            best = Some((area, u * lo.x + v * lo.y, u, v, ext));
        }
    }
    best.map(|(_, c, u, v, e)| (c, u, v, e))
}

/// Andrew's monotone chain.
fn convex_hull(pts: &[Vec2]) -> Vec<Vec2> {
    let mut p: Vec<Vec2> = pts.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    // Appends `q`, first dropping corners that do not turn left, but never below `floor`.
    let push = |hull: &mut Vec<Vec2>, q: Vec2, floor: usize| {
        while hull.len() >= floor.max(2) {
            let (o, a) = (hull[hull.len() - 2], hull[hull.len() - 1]);
            if (a - o).perp_dot(q - o) > 0.0 {
                break;
            }
            hull.pop();
        }
        hull.push(q);
    };
    let mut hull: Vec<Vec2> = Vec::with_capacity(2 * p.len());
    for &q in &p {
        push(&mut hull, q, 2);
    }
    // The upper chain must not pop into the lower one: a corner of it would be lost.
    let lower = hull.len() + 1;
    for &q in p.iter().rev().skip(1) {
        push(&mut hull, q, lower);
    }
    hull.pop();
    hull
}

/// A disk light for a group of VPLs.
fn disk_light(vpls: &[&Vpl], members: &[usize], cell_size: f32) -> ClusteredLight {
    let flux = flux_of(vpls, members);
    let total_w: f64 = members.iter().map(|&i| disk_weight(vpls[i])).sum();
    let mut centroid = DVec3::ZERO;
    let mut normal = DVec3::ZERO;
    for &i in members {
        let w = disk_weight(vpls[i]);
        centroid += vpls[i].position.as_dvec3() * w;
        normal += vpls[i].normal.as_dvec3() * w;
    }
    centroid /= total_w;
    let normal = normal
        .normalize_or(vpls[members[0]].normal.as_dvec3())
        .as_vec3();
    let anchor = members
        .iter()
        .map(|&i| vpls[i].position)
        .min_by(|a, b| {
            (a.as_dvec3() - centroid)
                .length_squared()
                .total_cmp(&(b.as_dvec3() - centroid).length_squared())
        })
        .unwrap();
    let mut spread = 0.0;
    for &i in members {
        let d = vpls[i].position.as_dvec3() - centroid;
        let in_plane = d - normal.as_dvec3() * d.dot(normal.as_dvec3());
        spread += in_plane.length_squared() * disk_weight(vpls[i]);
    }
    let rms = (spread / total_w).sqrt() as f32;
    let radius = (std::f32::consts::SQRT_2 * rms).max(0.025 * cell_size);
    let radiance =
        (flux / (std::f64::consts::PI * std::f64::consts::PI * (radius as f64).powi(2))).as_vec3();
    let mut light = VirtualLight::Disk {
        center: anchor,
        normal,
        radius,
        radiance,
        shadow_points: ShadowPoints::default(),
    };
    aim_shadows_at_vpls(&mut light, vpls, members);
    ClusteredLight {
        light,
        flux,
        vpl_count: members.len(),
    }
}

/// k-means on normals (angular distance), seeded deterministically by farthest point from
/// the brightest VPL.
fn kmeans_by_normal(vpls: &[&Vpl], members: &[usize], k: usize) -> Vec<Vec<usize>> {
    let k = k.min(members.len()).max(1);
    let brightest = *members
        .iter()
        .max_by(|&&a, &&b| {
            disk_weight(vpls[a])
                .total_cmp(&disk_weight(vpls[b]))
                .then(b.cmp(&a))
        })
        .unwrap();
    let mut centers = vec![vpls[brightest].normal];
    while centers.len() < k {
        let far = members
            .iter()
            .copied()
            .max_by(|&a, &b| {
                let d = |i: usize| {
                    centers
                        .iter()
                        .map(|c| c.dot(vpls[i].normal))
                        .fold(f32::NEG_INFINITY, f32::max)
                };
                d(b).total_cmp(&d(a)).then(b.cmp(&a))
            })
            .unwrap();
        centers.push(vpls[far].normal);
    }
    let mut groups = vec![Vec::new(); k];
    for _ in 0..10 {
        groups.iter_mut().for_each(|g: &mut Vec<usize>| g.clear());
        for &i in members {
            let best = (0..k)
                .max_by(|&a, &b| {
                    centers[a]
                        .dot(vpls[i].normal)
                        .total_cmp(&centers[b].dot(vpls[i].normal))
                        .then(b.cmp(&a))
                })
                .unwrap();
            groups[best].push(i);
        }
        for (c, g) in centers.iter_mut().zip(&groups) {
            if g.is_empty() {
                continue;
            }
            let sum: Vec3 = g
                .iter()
                .map(|&i| vpls[i].normal * disk_weight(vpls[i]) as f32)
                .sum();
            *c = sum.normalize_or(*c);
        }
    }
    groups.retain(|g| !g.is_empty());
    groups
}
