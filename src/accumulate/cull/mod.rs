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

/// A set of an epoch's occluders (bit k: occluder k).
type OccluderMask = [u64; MAX_OCCLUDERS / 64];

fn set_bit(mask: &mut OccluderMask, k: usize) {
    mask[k / 64] |= 1 << (k % 64);
}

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
    /// A world box holding the polygon (padded well past the rounding of its corners to
    /// f32): a crossing [`Occluder::holds`] lies in it.
    bounds: (Vec3, Vec3),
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
        let pad = Vec3::splat((1e-5 * (1.0 + reach)) as f32);
        let (lo, hi) = c[..count]
            .iter()
            .fold((DVec3::INFINITY, DVec3::NEG_INFINITY), |(lo, hi), &p| {
                (lo.min(p), hi.max(p))
            });
        Some(Occluder {
            bounds: (f(lo) - pad, f(hi) + pad),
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

/// The occluders of one epoch: its largest planar faces in world space; and its geometry,
/// for the proof that nothing stands between a block and a light.
#[derive(Clone, Default)]
pub struct Occluders {
    pub list: Vec<Occluder>,
    scene: Option<std::sync::Arc<SceneBvh>>,
}

impl std::fmt::Debug for Occluders {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Occluders")
            .field("list", &self.list.len())
            .field(
                "instances",
                &self.scene.as_ref().map_or(0, |s| s.instances.len()),
            )
            .finish()
    }
}

/// A block's light list entry with this bit set: every shadow ray of the pair is proven
/// open ([`BatchCull::unoccluded`]), so its visibility is 1 and no ray is traced. The
/// index is the entry without it.
pub const UNOCCLUDED: u32 = 1 << 31;

impl Occluders {
    /// The largest faces of the epoch's instances (at most [`MAX_OCCLUDERS`]).
    pub fn of(state: &SceneState, bvh: &std::sync::Arc<SceneBvh>) -> Occluders {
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
        Occluders {
            list,
            scene: Some(bvh.clone()),
        }
    }

    /// Whether every piece of geometry (each instance's bottom-level node boxes, placed in
    /// the world) that meets the box [lo, hi] is `behind` a plane that no segment of the
    /// shaft reaches. Walks the top level's boxes, the instances' boxes, then the bottom
    /// levels of those that meet it and are not behind, down to leaves (at most 4 triangles
    /// each).
    fn shaft_clear(&self, lo: Vec3, hi: Vec3, behind: impl Fn(Vec3, Vec3) -> bool) -> bool {
        let Some(scene) = &self.scene else {
            return false;
        };
        let apart = |a: Vec3, b: Vec3| b.cmplt(lo).any() || a.cmpgt(hi).any();
        let skip = |a: Vec3, b: Vec3| apart(a, b) || behind(a, b);
        // The top level first: most of a large scene is pruned by its boxes.
        let tlas = &scene.tlas;
        if tlas.nodes.is_empty() {
            return true;
        }
        let (mut top, mut stack) = (vec![0usize], Vec::new());
        while let Some(k) = top.pop() {
            let node = &tlas.nodes[k];
            if skip(Vec3::from(node.aabb.min), Vec3::from(node.aabb.max)) {
                continue;
            }
            if node.prim_count == 0 {
                top.push(node.first_index as usize);
                top.push(node.first_index as usize + 1);
                continue;
            }
            // Leaves hold instances in leaf order (`SceneBvh::instances`).
            for i in node.first_index..node.first_index + node.prim_count {
                let inst = &scene.instances[i as usize];
                let b = scene.instance_bounds(i as usize);
                if skip(Vec3::from(b.min), Vec3::from(b.max)) {
                    continue;
                }
                let bvh = &scene.meshes[&inst.mesh].bvh;
                stack.clear();
                stack.push(0usize);
                while let Some(k) = stack.pop() {
                    let node = &bvh.nodes[k];
                    let w = crate::trace::transform_aabb(&inst.world_from_object, &node.aabb);
                    if skip(Vec3::from(w.min), Vec3::from(w.max)) {
                        continue;
                    }
                    if node.prim_count > 0 {
                        return false;
                    }
                    stack.push(node.first_index as usize);
                    stack.push(node.first_index as usize + 1);
                }
            }
        }
        true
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
/// every light, the occluders whose plane has all its shadow targets on one side.
pub struct BatchCull<'a> {
    occluders: &'a Occluders,
    /// Each light's shadow targets.
    pub targets: Vec<&'a [[f32; 4]]>,
    reach: Vec<Reach>,
    /// Per light, the occluders all of whose targets lie above their plane, and those they
    /// all lie below (each by the occluder's plane margin).
    sides: Vec<[OccluderMask; 2]>,
    /// Each light's shadow targets' box and, for a one-sided emitter, its normal and the
    /// least height of its targets along it; None where a target is a direction.
    target_boxes: Vec<Option<TargetBox>>,
    /// False: nothing is culled (every pair is left to the kernel).
    enabled: bool,
}

/// A block's place against the occluders' planes ([`BatchCull::block_sides`]).
pub struct BlockSides {
    /// The occluders whose plane the box is wholly above, and those it is wholly below
    /// (each by the occluder's plane margin).
    sides: [OccluderMask; 2],
}

/// Where a light's shadow rays end, for [`BatchCull::unoccluded`].
#[derive(Clone, Copy, Debug)]
struct TargetBox {
    min: Vec3,
    max: Vec3,
    /// A one-sided emitter's normal and its targets' least height along it.
    emitter: Option<(Vec3, f32)>,
}

impl<'a> BatchCull<'a> {
    pub fn new(
        occluders: &'a Occluders,
        batch: &'a super::kernel::PackedBatch,
        enabled: bool,
    ) -> BatchCull<'a> {
        BatchCull::among(occluders, batch, enabled, None)
    }

    /// A batch's culling for the lights `wanted` marks (all with None): another light's
    /// sides are not worked out, and [`BatchCull::reaching_among`] must not be asked about it.
    pub fn among(
        occluders: &'a Occluders,
        batch: &'a super::kernel::PackedBatch,
        enabled: bool,
        wanted: Option<&[bool]>,
    ) -> BatchCull<'a> {
        let targets: Vec<&[[f32; 4]]> = batch
            .lights
            .iter()
            .map(|l| {
                &batch.targets
                    [l.target_offset as usize..(l.target_offset + l.target_count) as usize]
            })
            .collect();
        // Per light and occluder, the range of the targets' heights over its plane (±∞ for
        // a direction that leaves or approaches it; the whole line where one runs along it),
        // kept as the side of the plane they are all on.
        let sides = (targets.iter().enumerate())
            .map(|(l, t)| {
                let mut sides = [[0; MAX_OCCLUDERS / 64]; 2];
                if wanted.is_some_and(|w| !w[l]) || t.is_empty() {
                    // Never separated from anything: blocked by no occluder. (With no target
                    // there is nothing to prove blocked; the kernel sees no open target
                    // either, but the pair is left to it.)
                    return sides;
                }
                for (k, o) in occluders.list.iter().enumerate() {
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
                    let m = o.plane_margin;
                    if lo > m {
                        set_bit(&mut sides[0], k);
                    }
                    if hi < -m {
                        set_bit(&mut sides[1], k);
                    }
                }
                sides
            })
            .collect();
        let target_boxes = targets
            .iter()
            .zip(&batch.lights)
            .map(|(t, light)| {
                if t.is_empty() || t.iter().any(|tg| tg[3] != 0.0) {
                    return None;
                }
                let pts = t.iter().map(|tg| Vec3::new(tg[0], tg[1], tg[2]));
                let (min, max) = pts
                    .clone()
                    .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                        (lo.min(p), hi.max(p))
                    });
                let normal = match light.kind {
                    super::kernel::KIND_POLYGON => {
                        Some(Vec3::new(light.a[0], light.a[1], light.a[2]))
                    }
                    super::kernel::KIND_DISK => Some(Vec3::new(light.b[0], light.b[1], light.b[2])),
                    _ => None,
                };
                let emitter =
                    normal.map(|n| (n, pts.map(|p| n.dot(p)).fold(f32::INFINITY, f32::min)));
                Some(TargetBox { min, max, emitter })
            })
            .collect();
        BatchCull {
            occluders,
            targets,
            reach: batch.lights.iter().map(|l| Reach::of(l, batch)).collect(),
            sides,
            target_boxes,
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
        self.reaching_among(place, 0..self.targets.len() as u32, out, skipped);
    }

    /// [`BatchCull::reaching`] over the lights `candidates` (batch indices, in order) alone.
    pub fn reaching_among(
        &self,
        place: &BlockPlace,
        candidates: impl IntoIterator<Item = u32>,
        out: &mut Vec<u32>,
        skipped: &mut u64,
    ) {
        out.clear();
        let sides = self.block_sides(place);
        let mut last_hit = usize::MAX;
        for l in candidates {
            let k = l as usize;
            if self.faces_away(k, place) || self.blocked(k, &sides, place, &mut last_hit) {
                *skipped += 1;
            } else {
                out.push(l);
            }
        }
    }

    /// As [`BatchCull::reaching`], with [`UNOCCLUDED`] set on the entries of lights that
    /// nothing can hide from the block ([`BatchCull::unoccluded`]); returns how many.
    pub fn reaching_marked(
        &self,
        place: &BlockPlace,
        out: &mut Vec<u32>,
        skipped: &mut u64,
    ) -> u64 {
        self.reaching(place, out, skipped);
        let mut marked = 0;
        for l in out.iter_mut() {
            if self.unoccluded(*l as usize, place) {
                *l |= UNOCCLUDED;
                marked += 1;
            }
        }
        marked
    }

    /// Whether no shadow ray from the block to light `l` can meet anything: proven where
    /// the block is flat, every target is well in front of it (at least 1.1° above its plane
    /// from every origin, so a ray leaves the surface clearly), and every instance whose
    /// world box meets the box of the origins and targets lies wholly behind the block's
    /// plane (the receiver's own floor or face: every point of a segment from an origin to a
    /// target is above that plane) or wholly behind a one-sided emitter's targets (the
    /// ceiling a light hangs from: every point of such a segment is in front of them). The
    /// kernel's visibility is then exactly 1, so skipping the rays changes no bit.
    pub fn unoccluded(&self, l: usize, place: &BlockPlace) -> bool {
        if !self.enabled || place.spread > 2e-5 {
            return false;
        }
        let Some(t) = self.target_boxes[l] else {
            return false;
        };
        let n = place.normal;
        let corners = |lo: Vec3, hi: Vec3| {
            (0..8).map(move |c| {
                Vec3::new(
                    if c & 1 == 0 { lo.x } else { hi.x },
                    if c & 2 == 0 { lo.y } else { hi.y },
                    if c & 4 == 0 { lo.z } else { hi.z },
                )
            })
        };
        let extent = |lo: Vec3, hi: Vec3, d: Vec3| {
            corners(lo, hi).fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), c| {
                let h = d.dot(c);
                (a.min(h), b.max(h))
            })
        };
        let scale = 1.0
            + place
                .max
                .abs()
                .max_element()
                .max(place.min.abs().max_element())
            + t.max.abs().max_element().max(t.min.abs().max_element());
        // Two ulp of the coordinates: the rounding of a height; far below the ray-origin
        // offset (256 ulp, or 2⁻¹⁶ near 0) that lifts the origins off their surface.
        let margin = 2.4e-7 * scale;
        let (origin_low, origin_high) = extent(place.min, place.max, n);
        // The texels' own plane: the origins are lifted off it along their normals.
        let surface = extent(place.positions.0, place.positions.1, n).0;
        // Every target well above the block's plane, seen from the farthest origin.
        let (target_low, _) = extent(t.min, t.max, n);
        let span = (t.max.max(place.max) - t.min.min(place.min)).length();
        if origin_low < surface || target_low - origin_high < 0.02 * span + margin {
            return false;
        }
        let emitter = t.emitter.filter(|&(ne, least)| {
            // The origins in front of the emitter's targets.
            extent(place.min, place.max, ne).0 > least + margin
        });
        let (lo, hi) = (
            place.min.min(t.min) - Vec3::splat(margin),
            place.max.max(t.max) + Vec3::splat(margin),
        );
        self.occluders.shaft_clear(lo, hi, |bmin, bmax| {
            // Behind the texels' plane: every segment point is above it by the offset.
            extent(bmin, bmax, n).1 <= surface
                || emitter.is_some_and(|(ne, least)| extent(bmin, bmax, ne).1 < least - margin)
        })
    }

    /// The occluders whose plane the block's box is wholly above, and those it is wholly
    /// below.
    pub fn block_sides(&self, place: &BlockPlace) -> BlockSides {
        let centre = (place.min + place.max) * 0.5;
        let half = (place.max - place.min) * 0.5;
        let mut sides = [[0; MAX_OCCLUDERS / 64]; 2];
        for (k, o) in self.occluders.list.iter().enumerate() {
            // The box's height range over the plane.
            let c = o.normal.dot(centre) - o.offset;
            let r = o.normal.abs().dot(half);
            let m = o.plane_margin;
            if c - r > m {
                set_bit(&mut sides[0], k);
            }
            if c + r < -m {
                set_bit(&mut sides[1], k);
            }
        }
        BlockSides { sides }
    }

    /// Whether one occluder proves light `l` hidden from every point of the box, whose
    /// [`BatchCull::block_sides`] are given. `last_hit`, the occluder that blocked the previous
    /// light, is tried first (neighbouring lights are often behind the same wall); the
    /// answer does not depend on the order.
    pub fn blocked(
        &self,
        l: usize,
        block: &BlockSides,
        place: &BlockPlace,
        last_hit: &mut usize,
    ) -> bool {
        let (min, max) = (place.min, place.max);
        let occ = &self.occluders.list;
        let targets = self.targets[l];
        // The occluders whose plane has the box on one side and every target on the other:
        // below and above, or above and below (a word of bits at a time).
        let [targets_above, targets_below] = &self.sides[l];
        let [box_above, box_below] = &block.sides;
        let separated: OccluderMask = std::array::from_fn(|w| {
            (box_below[w] & targets_above[w]) | (box_above[w] & targets_below[w])
        });
        let is_separated = |k: usize| separated[k / 64] & (1 << (k % 64)) != 0;
        // Every crossing lies in the box of the block's box and the targets (where they
        // are points): an occluder whose box misses it holds none of them.
        let shaft = self.target_boxes[l].map(|t| (min.min(t.min), max.max(t.max)));
        let proves = |k: usize| {
            let o = &occ[k];
            shaft.is_none_or(|(lo, hi)| {
                let (olo, ohi) = o.bounds;
                olo.cmple(hi).all() && ohi.cmpge(lo).all()
            }) && self.crossings_inside(o, min, max, targets)
        };
        if *last_hit < occ.len() && is_separated(*last_hit) && proves(*last_hit) {
            return true;
        }
        for (w, &word) in separated.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let k = w * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                if k != *last_hit && proves(k) {
                    *last_hit = k;
                    return true;
                }
            }
        }
        false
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
