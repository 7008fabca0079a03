//! Occlusion culling of (texel block, light) pairs: proving, before any shadow ray is cast,
//! that a wall stands between a piece of surface and a light.
//!
//! The accumulation traces S shadow rays per texel and light. In a building most lights are
//! in other rooms: every texel of a closed room used to trace rays to every light of every
//! other room only to find each one blocked. Here the scene's large planar faces (triangles,
//! and coplanar triangle pairs forming a convex quad: a wall's side) are *occluders*. A
//! block of texels ([`crate::atlas::TexelBlock`], placed in the epoch) and a light are
//! skipped when one occluder's plane has the block's box strictly on one side and all the
//! light's shadow targets strictly on the other, and every segment from the box to a target
//! crosses the plane inside the occluder. The crossings of all such segments form the convex
//! hull of the crossings of the segments from the box's 8 corners to the targets (the box and
//! the targets are on opposite sides, so the edges of their joint hull that meet the plane
//! run from a corner to a target), so testing those 8 × S crossings against the convex
//! occluder, shrunk by a margin, proves every shadow ray of every texel of the block blocked.
//! The kernel would then give those pairs exactly nothing (`lit` returns `None` when no
//! target is open), so culling them changes no bit: it is exact, not an approximation, and
//! adding and subtracting see the same decision.
//!
//! The margins keep the proof valid in the kernel's f32 arithmetic: the box is padded by the
//! ray-origin offset and rounding, crossings must lie well inside the occluder (the kernel
//! even counts 2⁻¹⁶ past a triangle's edges as a hit) and well inside the ray's extent.

use crate::scene::SceneState;
use crate::trace::SceneBvh;
use glam::{DVec3, Vec3};
use std::collections::HashMap;

/// Occluders kept per epoch: the largest faces. Each costs two comparisons per (block,
/// light) pair, so a few hundred are cheap against the rays they save.
pub const MAX_OCCLUDERS: usize = 256;

/// Faces smaller than this fraction of the scene's diagonal (squared) are not occluders:
/// a small face rarely covers a whole shaft, and would only cost comparisons.
const MIN_SIDE_OF_DIAGONAL: f32 = 0.02;

/// A convex planar polygon (3 or 4 corners) in world space.
#[derive(Clone, Debug)]
pub struct Occluder {
    /// Unit normal and plane offset (n·x = c on the plane).
    pub normal: Vec3,
    pub offset: f32,
    corners: [Vec3; 4],
    /// The exact plane, corners and in-plane inward edge normals in f64, for the proof.
    exact_normal: DVec3,
    exact_offset: f64,
    exact_corners: [DVec3; 4],
    inward: [DVec3; 4],
    count: usize,
    /// How far inside the edges a crossing must be (m): a few ulp of the coordinates, the
    /// rounding of the world corners; the kernel itself counts 2⁻¹⁶ past an edge as a hit.
    edge_margin: f64,
    /// How far off the plane (m) the f32 pre-test wants the box and the targets.
    plane_margin: f32,
    area: f32,
}

impl Occluder {
    /// A convex polygon from corners in order (either winding); None if degenerate.
    fn new(corners: &[DVec3]) -> Option<Occluder> {
        let count = corners.len();
        if !(3..=4).contains(&count) {
            return None;
        }
        // Newell's normal: its direction makes the corner order counter-clockwise.
        let mut n = DVec3::ZERO;
        for i in 0..count {
            let (a, b) = (corners[i], corners[(i + 1) % count]);
            n += DVec3::new(
                (a.y - b.y) * (a.z + b.z),
                (a.z - b.z) * (a.x + b.x),
                (a.x - b.x) * (a.y + b.y),
            );
        }
        let area = n.length() * 0.5;
        if !(area.is_finite() && area > 0.0) {
            return None;
        }
        let normal = n.normalize();
        let mut c = [DVec3::ZERO; 4];
        let mut inward = [DVec3::ZERO; 4];
        let mut reach = 0.0f64;
        for i in 0..count {
            let (a, b) = (corners[i], corners[(i + 1) % count]);
            reach = reach.max(a.abs().max_element());
            c[i] = a;
            inward[i] = normal.cross(b - a).normalize_or_zero();
            if inward[i] == DVec3::ZERO {
                return None;
            }
        }
        // Planar and convex: every corner on the plane and on the inner side of every edge.
        for i in 0..count {
            for (k, &p) in corners.iter().enumerate() {
                if (p - c[0]).dot(normal).abs() > 1e-7 * (1.0 + reach)
                    || (k != i && k != (i + 1) % count && (p - c[i]).dot(inward[i]) < 0.0)
                {
                    return None;
                }
            }
        }
        let offset = normal.dot(c[0]);
        let f = |v: DVec3| v.as_vec3();
        Some(Occluder {
            normal: f(normal),
            offset: offset as f32,
            corners: c.map(f),
            exact_normal: normal,
            exact_offset: offset,
            exact_corners: c,
            inward,
            count,
            edge_margin: 4e-7 * (1.0 + reach),
            plane_margin: (4e-6 * (1.0 + reach)) as f32,
            area: area as f32,
        })
    }

    /// Whether `p` (on the plane) lies inside, at least the edge margin from every edge.
    fn holds(&self, p: DVec3) -> bool {
        (0..self.count).all(|i| (p - self.exact_corners[i]).dot(self.inward[i]) >= self.edge_margin)
    }
}

/// The occluders of one epoch: its largest planar faces in world space.
#[derive(Clone, Debug, Default)]
pub struct Occluders {
    pub list: Vec<Occluder>,
}

impl Occluders {
    /// The largest faces of the epoch's instances (at most [`MAX_OCCLUDERS`]).
    pub fn of(state: &SceneState, bvh: &SceneBvh) -> Occluders {
        let b = state.bounds();
        let diagonal = (b.max - b.min).length();
        let min_area = (MIN_SIDE_OF_DIAGONAL * diagonal).powi(2);
        let mut by_mesh: HashMap<crate::scene::MeshId, Vec<Vec<Vec3>>> = HashMap::new();
        let mut list = Vec::new();
        for inst in &bvh.instances {
            let Some(object) = state.objects.get(&inst.object) else {
                continue;
            };
            let Some(mesh) = state.meshes.get(&object.mesh) else {
                continue;
            };
            let faces = by_mesh
                .entry(object.mesh)
                .or_insert_with(|| planar_faces(mesh));
            // The world corners exactly (f64) from the f32 transform the kernel inverts.
            let m = object.transform;
            let l = glam::Mat3::from(m.matrix3);
            let l = glam::DMat3::from_cols(
                l.x_axis.as_dvec3(),
                l.y_axis.as_dvec3(),
                l.z_axis.as_dvec3(),
            );
            let t = glam::Vec3::from(m.translation).as_dvec3();
            for face in faces.iter() {
                let world: Vec<DVec3> = face.iter().map(|&p| l * p.as_dvec3() + t).collect();
                if let Some(o) = Occluder::new(&world) {
                    if o.area >= min_area {
                        list.push(o);
                    }
                }
            }
        }
        // Largest first; ties by position, so the choice depends on the geometry alone.
        list.sort_by(|a, b| {
            b.area
                .total_cmp(&a.area)
                .then(a.offset.total_cmp(&b.offset))
                .then(a.corners[0].x.total_cmp(&b.corners[0].x))
                .then(a.corners[0].y.total_cmp(&b.corners[0].y))
                .then(a.corners[0].z.total_cmp(&b.corners[0].z))
        });
        list.truncate(MAX_OCCLUDERS);
        Occluders { list }
    }
}

/// A mesh's faces as convex polygons: coplanar triangle pairs sharing an edge whose union is
/// a convex quad, and every other triangle alone (object space).
fn planar_faces(mesh: &crate::scene::Mesh) -> Vec<Vec<Vec3>> {
    let key = |p: Vec3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
    let tri = |t: usize| mesh.triangles[t].map(|i| mesh.positions[i as usize]);
    let mut edges: HashMap<([u32; 3], [u32; 3]), Vec<usize>> = HashMap::new();
    for t in 0..mesh.triangles.len() {
        let v = tri(t);
        for e in 0..3 {
            let (a, b) = (key(v[e]), key(v[(e + 1) % 3]));
            edges.entry((a.min(b), a.max(b))).or_default().push(t);
        }
    }
    let mut paired = vec![false; mesh.triangles.len()];
    let mut faces = Vec::new();
    for t in 0..mesh.triangles.len() {
        if paired[t] {
            continue;
        }
        let v = tri(t);
        let n = (v[1] - v[0]).cross(v[2] - v[0]);
        let size = (v[1] - v[0]).length().max((v[2] - v[0]).length());
        if n.length_squared() == 0.0 {
            continue;
        }
        let n = n.normalize();
        let mut merged = false;
        for e in 0..3 {
            let (p, q, apex) = (v[e], v[(e + 1) % 3], v[(e + 2) % 3]);
            let (a, b) = (key(p), key(q));
            let Some(others) = edges.get(&(a.min(b), a.max(b))) else {
                continue;
            };
            for &u in others {
                if u == t || paired[u] {
                    continue;
                }
                let w = tri(u);
                let Some(other_apex) = w.iter().copied().find(|&x| key(x) != a && key(x) != b)
                else {
                    continue;
                };
                if n.dot(other_apex - p).abs() > 1e-6 * size {
                    continue;
                }
                let quad = [p, other_apex, q, apex];
                if Occluder::new(&quad.map(|v| v.as_dvec3())).is_some() {
                    paired[t] = true;
                    paired[u] = true;
                    faces.push(quad.to_vec());
                    merged = true;
                    break;
                }
            }
            if merged {
                break;
            }
        }
        if !merged {
            faces.push(v.to_vec());
        }
    }
    faces
}

/// Where a texel block is in an epoch ([`crate::accumulate::Epoch::block_place`]): a world
/// box holding every texel's shadow-ray origin, one holding every texel's position, and the
/// cone of its world normals (every texel's unit normal within `spread` of the unit
/// `normal`; spread 2 says nothing).
#[derive(Clone, Copy, Debug)]
pub struct BlockPlace {
    pub min: Vec3,
    pub max: Vec3,
    pub positions: (Vec3, Vec3),
    pub normal: Vec3,
    pub spread: f32,
}

/// Where a light's emission can come from, for the facing tests.
#[derive(Clone, Debug)]
enum Reach {
    /// A point light (its profile may still give nothing; that is left to the kernel), with
    /// its KHR_lights_punctual range if it has one.
    Point(Vec3, Option<f32>),
    /// Travelling along this direction.
    Directional(Vec3),
    /// A one-sided emitter: its corners (polygon) or centre and radius (disk) on the plane
    /// n·x = c, emitting towards +n.
    Polygon { corners: Vec<Vec3>, normal: Vec3 },
    Disk {
        centre: Vec3,
        normal: Vec3,
        radius: f32,
    },
}

impl Reach {
    fn of(light: &super::kernel::GpuLight, batch: &super::kernel::PackedBatch) -> Reach {
        let v = |a: [f32; 4]| Vec3::new(a[0], a[1], a[2]);
        match light.kind {
            super::kernel::KIND_POINT => Reach::Point(
                v(light.a),
                (light.d[2] > 0.0).then(|| 1.0 / light.d[2].sqrt()),
            ),
            super::kernel::KIND_DIRECTIONAL => Reach::Directional(v(light.a)),
            super::kernel::KIND_POLYGON => Reach::Polygon {
                corners: (0..light.vertex_count as usize)
                    .map(|k| v(batch.vertices[light.vertex_offset as usize + k]))
                    .collect(),
                normal: v(light.a),
            },
            _ => Reach::Disk {
                centre: v(light.a),
                normal: v(light.b),
                radius: light.a[3],
            },
        }
    }

    /// Whether the light gives nothing anywhere in the block: every texel is behind a
    /// one-sided emitter, or the whole light is below every texel's horizon (the kernel's
    /// irradiance is then zero: `ne·(x − v0) ≤ 0`, a disk's `h ≤ 0` or `s0 + r·g ≤ 0`, a
    /// polygon clipped to nothing, a point's or sun's cos ≤ 0), or the block is beyond a
    /// point light's range.
    fn faces_away(&self, b: &BlockPlace) -> bool {
        let (min, max) = b.positions;
        let centre = (min + max) * 0.5;
        let half = (max - min) * 0.5;
        let box_radius = half.length();
        let reach = centre.abs().max_element() + box_radius;
        // Heights over a plane: the box's extreme along a unit vector.
        let highest = |n: Vec3| n.dot(centre) + n.abs().dot(half);
        let lowest = |n: Vec3| n.dot(centre) - n.abs().dot(half);
        // The light as points p with |p − x| ≤ dist for every x in the box, and the largest
        // n·p over it for a unit n.
        let below_horizon = |top: f32, far: Vec3, far_radius: f32| {
            let dist = (far - centre).length() + far_radius + box_radius;
            let margin = 1e-5 * (1.0 + reach + far.abs().max_element() + far_radius);
            top - lowest(b.normal) + b.spread * dist <= -margin
        };
        match self {
            Reach::Point(p, range) => {
                // Beyond its range the window is exactly 0: (d/range)⁴ ≥ 1 with room for
                // the rounding of d² and 1/range².
                let beyond = range.is_some_and(|r| {
                    let nearest = p.clamp(min, max).distance(*p);
                    nearest > r * (1.0 + 1e-4) + 1e-6 * (1.0 + p.abs().max_element())
                });
                beyond || below_horizon(b.normal.dot(*p), *p, 0.0)
            }
            Reach::Directional(d) => {
                // Towards the sun is −d for every texel.
                -b.normal.dot(*d) + b.spread <= -1e-6
            }
            Reach::Polygon { corners, normal } => {
                let Some(&v0) = corners.first() else {
                    return true;
                };
                let margin = 1e-5 * (1.0 + reach + v0.abs().max_element());
                if highest(*normal) - normal.dot(v0) <= -margin {
                    return true;
                }
                let top = corners
                    .iter()
                    .map(|c| b.normal.dot(*c))
                    .fold(f32::NEG_INFINITY, f32::max);
                let mid = corners.iter().copied().sum::<Vec3>() / corners.len() as f32;
                let r = corners
                    .iter()
                    .map(|c| (*c - mid).length())
                    .fold(0.0, f32::max);
                below_horizon(top, mid, r)
            }
            Reach::Disk {
                centre: c,
                normal,
                radius,
            } => {
                let margin = 1e-5 * (1.0 + reach + c.abs().max_element() + radius);
                if highest(*normal) - normal.dot(*c) <= -margin {
                    return true;
                }
                let in_plane = (b.normal - *normal * b.normal.dot(*normal)).length();
                below_horizon(b.normal.dot(*c) + radius * in_plane, *c, *radius)
            }
        }
    }
}

/// A batch's lights seen by the culling: where each can emit from ([`Reach`]) and, for
/// every light and occluder, the range of its shadow targets' heights over the occluder's
/// plane (±∞ for a direction that leaves or approaches the plane; the whole line where it
/// runs along it).
pub struct BatchCull<'a> {
    occluders: &'a Occluders,
    /// Each light's shadow targets.
    pub targets: Vec<&'a [[f32; 4]]>,
    reach: Vec<Reach>,
    heights: Vec<[f32; 2]>,
    /// False: nothing is culled (every pair is left to the kernel).
    enabled: bool,
}

impl<'a> BatchCull<'a> {
    pub fn new(
        occluders: &'a Occluders,
        batch: &'a super::kernel::PackedBatch,
        enabled: bool,
    ) -> BatchCull<'a> {
        let targets: Vec<&[[f32; 4]]> = batch
            .lights
            .iter()
            .map(|l| {
                &batch.targets
                    [l.target_offset as usize..(l.target_offset + l.target_count) as usize]
            })
            .collect();
        let mut heights = Vec::with_capacity(targets.len() * occluders.list.len());
        for t in &targets {
            for o in &occluders.list {
                let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                for tg in t.iter() {
                    let v = Vec3::new(tg[0], tg[1], tg[2]);
                    let h = if tg[3] == 0.0 {
                        o.normal.dot(v) - o.offset
                    } else {
                        // A direction reaches infinity on the side it points to.
                        let s = o.normal.dot(v);
                        if s > 1e-6 {
                            f32::INFINITY
                        } else if s < -1e-6 {
                            f32::NEG_INFINITY
                        } else {
                            lo = f32::NEG_INFINITY;
                            hi = f32::INFINITY;
                            continue;
                        }
                    };
                    lo = lo.min(h);
                    hi = hi.max(h);
                }
                if t.is_empty() {
                    // No target: nothing to prove blocked (the kernel sees no open target
                    // either, but the pair is left to it).
                    lo = f32::NEG_INFINITY;
                    hi = f32::INFINITY;
                }
                heights.push([lo, hi]);
            }
        }
        BatchCull {
            occluders,
            targets,
            reach: batch.lights.iter().map(|l| Reach::of(l, batch)).collect(),
            heights,
            enabled,
        }
    }

    /// Whether light `l` gives nothing anywhere in the block ([`Reach::faces_away`]).
    pub fn faces_away(&self, l: usize, place: &BlockPlace) -> bool {
        self.enabled && self.reach[l].faces_away(place)
    }

    /// The indices of the batch's lights that may give some texel of the block light, in
    /// batch order; `skipped` counts the others (facing away, or behind an occluder).
    pub fn reaching(&self, place: &BlockPlace, out: &mut Vec<u32>, skipped: &mut u64) {
        out.clear();
        let spans = self.spans(place);
        let mut last_hit = usize::MAX;
        for l in 0..self.targets.len() {
            if self.faces_away(l, place) || self.blocked(l, &spans, place, &mut last_hit) {
                *skipped += 1;
            } else {
                out.push(l as u32);
            }
        }
    }

    /// The height range of the block's box over each occluder's plane.
    pub fn spans(&self, place: &BlockPlace) -> Vec<[f32; 2]> {
        let centre = (place.min + place.max) * 0.5;
        let half = (place.max - place.min) * 0.5;
        self.occluders
            .list
            .iter()
            .map(|o| {
                let c = o.normal.dot(centre) - o.offset;
                let r = o.normal.abs().dot(half);
                [c - r, c + r]
            })
            .collect()
    }

    /// Whether one occluder proves light `l` hidden from every point of the box, whose
    /// [`BatchCull::spans`] are given. `last_hit`, the occluder that blocked the previous
    /// light, is tried first (neighbouring lights are often behind the same wall); the
    /// answer does not depend on the order.
    pub fn blocked(
        &self,
        l: usize,
        spans: &[[f32; 2]],
        place: &BlockPlace,
        last_hit: &mut usize,
    ) -> bool {
        let (min, max) = (place.min, place.max);
        let occ = &self.occluders.list;
        let heights = &self.heights[l * occ.len()..(l + 1) * occ.len()];
        let targets = self.targets[l];
        let blocks = |k: usize| {
            let (o, [bl, bh], [tl, th]) = (&occ[k], spans[k], heights[k]);
            let m = o.plane_margin;
            let separated = (bh < -m && tl > m) || (bl > m && th < -m);
            separated && self.crossings_inside(o, min, max, targets)
        };
        if *last_hit < occ.len() && blocks(*last_hit) {
            return true;
        }
        match (0..occ.len()).find(|&k| k != *last_hit && blocks(k)) {
            Some(k) => {
                *last_hit = k;
                true
            }
            None => false,
        }
    }

    /// Whether every segment from a corner of the box to a target (or ray along a target
    /// direction) crosses the occluder's plane inside it, well within the ray's extent.
    fn crossings_inside(&self, o: &Occluder, min: Vec3, max: Vec3, targets: &[[f32; 4]]) -> bool {
        // Rays run to 1 − 2⁻¹⁶ of the way (kernel::SHADOW_T_MAX); the crossing must be
        // clearly before that and clearly after the origin.
        const T_MARGIN: f64 = 1.0 / 4096.0;
        let (min, max) = (min.as_dvec3(), max.as_dvec3());
        let n = o.exact_normal;
        (0..8).all(|c| {
            let a = DVec3::new(
                if c & 1 == 0 { min.x } else { max.x },
                if c & 2 == 0 { min.y } else { max.y },
                if c & 4 == 0 { min.z } else { max.z },
            );
            let ha = n.dot(a) - o.exact_offset;
            targets.iter().all(|tg| {
                let v = DVec3::new(tg[0] as f64, tg[1] as f64, tg[2] as f64);
                let dir = if tg[3] == 0.0 { v - a } else { v };
                let denominator = n.dot(dir);
                if denominator == 0.0 || ha == 0.0 || (ha > 0.0) == (denominator > 0.0) {
                    return false;
                }
                let t = -ha / denominator;
                let in_extent = if tg[3] == 0.0 {
                    t > T_MARGIN && t < 1.0 - T_MARGIN
                } else {
                    t > 0.0 && t.is_finite()
                };
                in_extent && o.holds(a + dir * t)
            })
        })
    }
}

/// Whether some segment from a point of the world box [`min`, `max`] to one of `targets`
/// (or ray along a target direction) may meet one of `boxes` (min xyz, max xyz): the shaft
/// lies within the capsule of the box's half-diagonal around the segments from its centre,
/// so each box grown by that radius is tested against those. Conservative: false proves no
/// shadow ray of a texel in the box meets a box.
pub fn shaft_meets_boxes(min: Vec3, max: Vec3, targets: &[[f32; 4]], boxes: &[[f32; 6]]) -> bool {
    let centre = (min + max) * 0.5;
    let radius = (max - min).length() * 0.5 * (1.0 + 1e-5) + 1e-6;
    targets.iter().any(|tg| {
        let v = Vec3::new(tg[0], tg[1], tg[2]);
        let (dir, t_max) = if tg[3] == 0.0 {
            (v - centre, 1.0)
        } else {
            (v, f32::INFINITY)
        };
        boxes.iter().any(|b| {
            let pad = radius + 1e-5 * (1.0 + centre.abs().max_element());
            let lo = Vec3::new(b[0], b[1], b[2]) - pad;
            let hi = Vec3::new(b[3], b[4], b[5]) + pad;
            segment_meets(centre, dir, t_max, lo, hi)
        })
    })
}

/// Whether origin + t·dir, 0 ≤ t ≤ t_max, meets the box [lo, hi] (slabs; a zero component
/// of `dir` tests the origin's coordinate against the slab).
fn segment_meets(origin: Vec3, dir: Vec3, t_max: f32, lo: Vec3, hi: Vec3) -> bool {
    let (mut near, mut far) = (0.0f32, t_max);
    for k in 0..3 {
        if dir[k] == 0.0 {
            if origin[k] < lo[k] || origin[k] > hi[k] {
                return false;
            }
            continue;
        }
        let (a, b) = ((lo[k] - origin[k]) / dir[k], (hi[k] - origin[k]) / dir[k]);
        near = near.max(a.min(b));
        far = far.min(a.max(b));
        if near > far {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests;
