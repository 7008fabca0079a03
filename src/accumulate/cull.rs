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
use glam::Vec3;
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
    /// In-plane unit normals of the edges, pointing inwards.
    inward: [Vec3; 4],
    count: usize,
    /// How far inside the edges a crossing must be, and how far off the plane the box and
    /// the targets must be (m).
    edge_margin: f32,
    plane_margin: f32,
    area: f32,
}

impl Occluder {
    /// A convex polygon from corners in order (either winding); None if degenerate.
    fn new(corners: &[Vec3]) -> Option<Occluder> {
        let count = corners.len();
        if !(3..=4).contains(&count) {
            return None;
        }
        // Newell's normal: its direction makes the corner order counter-clockwise.
        let mut n = Vec3::ZERO;
        for i in 0..count {
            let (a, b) = (corners[i], corners[(i + 1) % count]);
            n += Vec3::new(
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
        let mut c = [Vec3::ZERO; 4];
        let mut inward = [Vec3::ZERO; 4];
        let mut size = 0.0f32;
        let mut reach = 0.0f32;
        for i in 0..count {
            let (a, b) = (corners[i], corners[(i + 1) % count]);
            let e = b - a;
            size = size.max(e.length());
            reach = reach.max(a.abs().max_element());
            c[i] = a;
            inward[i] = normal.cross(e).normalize_or_zero();
            if inward[i] == Vec3::ZERO {
                return None;
            }
        }
        // Convex: every corner on the inner side of every edge.
        for i in 0..count {
            for (k, &p) in corners.iter().enumerate() {
                if k != i && k != (i + 1) % count && (p - c[i]).dot(inward[i]) < 0.0 {
                    return None;
                }
            }
        }
        let rounding = 4e-6 * (1.0 + reach);
        Some(Occluder {
            normal,
            offset: normal.dot(c[0]),
            corners: c,
            inward,
            count,
            edge_margin: 1e-4 * size + rounding,
            plane_margin: 1e-5 * size + rounding,
            area,
        })
    }

    /// Whether `p` (on the plane) lies inside, at least the edge margin from every edge.
    fn holds(&self, p: Vec3) -> bool {
        (0..self.count).all(|i| (p - self.corners[i]).dot(self.inward[i]) >= self.edge_margin)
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
            for face in faces.iter() {
                let world: Vec<Vec3> = face
                    .iter()
                    .map(|&p| object.transform.transform_point3(p))
                    .collect();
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
                if Occluder::new(&quad).is_some() {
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

/// A batch's lights seen by the occluders: for every light and occluder, the range of its
/// shadow targets' heights over the occluder's plane (±∞ for a direction that leaves or
/// approaches the plane; the whole line where it runs along it).
pub struct BatchCull<'a> {
    occluders: &'a Occluders,
    /// Each light's shadow targets.
    pub targets: Vec<&'a [[f32; 4]]>,
    heights: Vec<[f32; 2]>,
}

/// Work of the culling, in (texel, light) pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CullStats {
    /// Pairs proven in shadow and not evaluated.
    pub occluded: u64,
}

impl<'a> BatchCull<'a> {
    pub fn new(occluders: &'a Occluders, batch: &'a super::kernel::PackedBatch) -> BatchCull<'a> {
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
            heights,
        }
    }

    /// The indices of the batch's lights that may reach some point of the world box
    /// [`min`, `max`] (which must hold every ray origin of the block), in batch order;
    /// `occluded` counts the others.
    pub fn unoccluded(&self, min: Vec3, max: Vec3, out: &mut Vec<u32>, occluded: &mut u64) {
        out.clear();
        let spans = self.spans(min, max);
        let mut last_hit = usize::MAX;
        for l in 0..self.targets.len() {
            if self.blocked(l, &spans, min, max, &mut last_hit) {
                *occluded += 1;
            } else {
                out.push(l as u32);
            }
        }
    }

    /// The height range of the box over each occluder's plane.
    pub fn spans(&self, min: Vec3, max: Vec3) -> Vec<[f32; 2]> {
        let centre = (min + max) * 0.5;
        let half = (max - min) * 0.5;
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
        min: Vec3,
        max: Vec3,
        last_hit: &mut usize,
    ) -> bool {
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
        const T_MARGIN: f32 = 1.0 / 4096.0;
        (0..8).all(|c| {
            let a = Vec3::new(
                if c & 1 == 0 { min.x } else { max.x },
                if c & 2 == 0 { min.y } else { max.y },
                if c & 4 == 0 { min.z } else { max.z },
            );
            let ha = o.normal.dot(a) - o.offset;
            targets.iter().all(|tg| {
                let v = Vec3::new(tg[0], tg[1], tg[2]);
                let (dir, denominator) = if tg[3] == 0.0 {
                    let d = v - a;
                    (d, o.normal.dot(d))
                } else {
                    (v, o.normal.dot(v))
                };
                if denominator == 0.0 {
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
mod tests {
    use super::*;

    #[test]
    fn a_convex_quad_holds_its_inside_and_not_its_edge() {
        let o = Occluder::new(&[
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(2.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ])
        .unwrap();
        assert!(o.holds(Vec3::new(1.0, 0.5, 0.0)));
        assert!(!o.holds(Vec3::new(2.0, 0.5, 0.0)));
        assert!(!o.holds(Vec3::new(-0.1, 0.5, 0.0)));
        // Reversed winding: the same polygon.
        let r = Occluder::new(&[
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(2.0, 1.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 0.0),
        ])
        .unwrap();
        assert!(r.holds(Vec3::new(1.0, 0.5, 0.0)));
        // A dart (non-convex) and a line are refused.
        assert!(Occluder::new(&[
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(0.5, 0.5, 0.0),
            Vec3::new(0.0, 2.0, 0.0),
        ])
        .is_none());
        assert!(Occluder::new(&[Vec3::ZERO, Vec3::X, Vec3::X * 2.0]).is_none());
    }

    #[test]
    fn a_shaft_meets_only_the_boxes_near_it() {
        let target = [[10.0, 0.0, 0.0, 0.0]];
        let (min, max) = (Vec3::new(-0.1, -0.1, -0.1), Vec3::new(0.1, 0.1, 0.1));
        let on_the_way = [[4.0, -0.5, -0.5, 5.0, 0.5, 0.5]];
        let beside = [[4.0, 2.0, -0.5, 5.0, 3.0, 0.5]];
        let beyond = [[11.0, -0.5, -0.5, 12.0, 0.5, 0.5]];
        assert!(shaft_meets_boxes(min, max, &target, &on_the_way));
        assert!(!shaft_meets_boxes(min, max, &target, &beside));
        assert!(!shaft_meets_boxes(min, max, &target, &beyond));
        // Towards infinity along +x, the box beyond is met too.
        let sun = [[1.0, 0.0, 0.0, 1.0]];
        assert!(shaft_meets_boxes(min, max, &sun, &beyond));
        // A box grazing the shaft's edge (within the block's radius) counts.
        let grazing = [[4.0, 0.15, -0.5, 5.0, 1.0, 0.5]];
        assert!(shaft_meets_boxes(min, max, &target, &grazing));
    }

    #[test]
    fn a_box_face_pairs_into_one_quad() {
        let mesh = crate::scene::demo::box_mesh("b", Vec3::ONE, false);
        let faces = planar_faces(&mesh);
        assert_eq!(faces.len(), 6);
        assert!(faces.iter().all(|f| f.len() == 4));
    }
}
