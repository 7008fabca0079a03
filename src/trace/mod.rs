//! Ray tracing: one obvhs BVH per mesh (object space, shared by every object that instances
//! the mesh and by every epoch), a top-level BVH over the object instances of one scene state,
//! CPU closest-hit and any-hit queries in world space, self-intersection offsets, and the flat
//! buffer layout of the same two-level hierarchy for GPU traversal ([`gpu_layout`]).

pub mod gpu_layout;
mod offset;

pub use offset::offset_ray_origin;

use crate::scene::{MeshId, ObjectId, SceneState};
use glam::{Affine3A, Vec3, Vec3A};
use obvhs::aabb::Aabb;
use obvhs::bvh2::builder::{build_bvh2, build_bvh2_from_tris};
use obvhs::bvh2::Bvh2;
use obvhs::ray::{Ray as BvhRay, RayHit};
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

/// A world-space ray segment `origin + t·direction`, `t` in `(0, t_max]`. `direction` need
/// not be unit length; `t` is measured in multiples of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    pub direction: Vec3,
    pub t_max: f32,
}

impl Ray {
    pub fn new(origin: Vec3, direction: Vec3, t_max: f32) -> Ray {
        Ray {
            origin,
            direction,
            t_max,
        }
    }
}

/// The closest surface a ray meets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit.
    pub t: f32,
    pub object: ObjectId,
    /// Triangle index within the object's mesh.
    pub triangle: u32,
    /// Barycentric coordinates of the hit: position = (1−u−v)·p0 + u·p1 + v·p2.
    pub u: f32,
    pub v: f32,
}

/// Ray/triangle intersection (Möller–Trumbore) shared by the BVH traversal and the
/// brute-force reference. Returns (t, u, v) for hits with `t_min < t <= t_max`. Degenerate
/// (zero-area) triangles are never hit. Both faces are hit: diffuse surfaces block light
/// either way.
#[inline(always)]
pub fn intersect_triangle(
    origin: Vec3A,
    dir: Vec3A,
    tri: &[Vec3A; 3],
    t_min: f32,
    t_max: f32,
) -> Option<(f32, f32, f32)> {
    let e1 = tri[1] - tri[0];
    let e2 = tri[2] - tri[0];
    let p = dir.cross(e2);
    let det = e1.dot(p);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let inv = 1.0 / det;
    let s = origin - tri[0];
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = dir.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > t_min && t <= t_max).then_some((t, u, v))
}

/// The BVH of one mesh, in object space, with its triangles reordered into leaf order.
pub struct MeshBvh {
    pub bvh: Bvh2,
    /// Triangle corners in leaf order: leaf primitive `i` is `triangles[i]`.
    pub triangles: Vec<[Vec3A; 3]>,
    /// Original mesh triangle index of each entry of `triangles`.
    pub triangle_ids: Vec<u32>,
}

impl MeshBvh {
    /// Builds the BVH of a mesh. Returns None for a mesh without triangles.
    pub fn build(positions: &[Vec3], triangles: &[[u32; 3]]) -> Option<MeshBvh> {
        if triangles.is_empty() {
            return None;
        }
        let tris: Vec<Triangle> = triangles
            .iter()
            .map(|&[a, b, c]| Triangle {
                v0: positions[a as usize].into(),
                v1: positions[b as usize].into(),
                v2: positions[c as usize].into(),
            })
            .collect();
        let bvh = build_bvh2_from_tris(&tris, build_params(), &mut Duration::default());
        let triangle_ids = bvh.primitive_indices.clone();
        let reordered = triangle_ids
            .iter()
            .map(|&i| {
                let t = tris[i as usize];
                [t.v0, t.v1, t.v2]
            })
            .collect();
        Some(MeshBvh {
            bvh,
            triangles: reordered,
            triangle_ids,
        })
    }
}

fn build_params() -> BvhBuildParams {
    // Pre-splits would duplicate triangle references; the flat GPU layout and the
    // leaf-order triangle array assume each triangle appears once.
    let mut p = BvhBuildParams::medium_build();
    p.pre_split = false;
    p.max_prims_per_leaf = 4;
    p
}

/// One object placed in the top level.
#[derive(Clone, Debug)]
pub struct Instance {
    pub object: ObjectId,
    pub mesh: MeshId,
    pub world_from_object: Affine3A,
    pub object_from_world: Affine3A,
}

impl Instance {
    /// The ray's origin and direction in this instance's object space. The direction is
    /// not renormalized, so ray parameters `t` stay comparable across instances.
    fn to_object_space(&self, ray: &Ray) -> (Vec3A, Vec3A) {
        (
            self.object_from_world.transform_point3a(ray.origin.into()),
            self.object_from_world
                .transform_vector3a(ray.direction.into()),
        )
    }
}

/// The two-level hierarchy of one scene state.
pub struct SceneBvh {
    pub meshes: HashMap<MeshId, Arc<MeshBvh>>,
    /// Instances in top-level leaf order.
    pub instances: Vec<Instance>,
    pub tlas: Bvh2,
}

impl SceneBvh {
    /// Builds the hierarchy of `state`, reusing mesh BVHs from `previous` (meshes never
    /// change, so an edit only rebuilds the small top level).
    pub fn build(state: &SceneState, previous: Option<&SceneBvh>) -> SceneBvh {
        let mut meshes: HashMap<MeshId, Arc<MeshBvh>> = HashMap::new();
        for object in state.objects.values() {
            if meshes.contains_key(&object.mesh) {
                continue;
            }
            let reused = previous.and_then(|p| p.meshes.get(&object.mesh)).cloned();
            let built = reused.or_else(|| {
                let mesh = state.meshes.get(&object.mesh)?;
                MeshBvh::build(&mesh.positions, &mesh.triangles).map(Arc::new)
            });
            if let Some(b) = built {
                meshes.insert(object.mesh, b);
            }
        }
        let mut instances = Vec::new();
        let mut boxes = Vec::new();
        for (&id, object) in state.objects.iter() {
            let Some(blas) = meshes.get(&object.mesh) else {
                continue;
            };
            let inv = object.transform.inverse();
            if !inv.is_finite() {
                continue; // a singular transform has no volume to hit
            }
            let local = blas.bvh.nodes[0].aabb;
            boxes.push(transform_aabb(&object.transform, &local));
            instances.push(Instance {
                object: id,
                mesh: object.mesh,
                world_from_object: object.transform,
                object_from_world: inv,
            });
        }
        let tlas = if boxes.is_empty() {
            Bvh2::default()
        } else {
            build_bvh2(&boxes, build_params(), &mut Duration::default())
        };
        let instances = tlas
            .primitive_indices
            .iter()
            .map(|&i| instances[i as usize].clone())
            .collect();
        SceneBvh {
            meshes,
            instances,
            tlas,
        }
    }

    /// The closest hit along the ray (`t <= t_max`), if any. Hits at exactly the same `t`
    /// (coincident faces, shared edges) go to the lowest (object, triangle): the answer
    /// depends only on the geometry, never on the order the hierarchy visits it, so a path
    /// traced in one epoch and re-validated in another finds the same surface.
    pub fn closest_hit(&self, ray: &Ray) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let world = BvhRay::new(
            ray.origin.into(),
            ray.direction.into(),
            0.0,
            prune_limit(ray.t_max),
        );
        let mut stack_hit = RayHit::none();
        self.tlas.ray_traverse(world, &mut stack_hit, |_, leaf| {
            let limit = best.map_or(ray.t_max, |b| b.t);
            if let Some(h) = self.closest_hit_on_instance(leaf, ray, limit) {
                if best.is_none_or(|b| precedes(&h, &b)) {
                    best = Some(h);
                }
            }
            best.map_or(f32::INFINITY, |b| prune_limit(b.t))
        });
        best
    }

    /// The closest hit of the ray on one instance (index into `instances`) with
    /// `t <= t_limit`, ties to the lowest triangle: the same arithmetic as
    /// [`SceneBvh::closest_hit`], so a hit found here has exactly the `t` the full query gives.
    pub fn closest_hit_on_instance(&self, instance: usize, ray: &Ray, t_limit: f32) -> Option<Hit> {
        let inst = &self.instances[instance];
        let blas = &self.meshes[&inst.mesh];
        let (o, d) = inst.to_object_space(ray);
        let local = BvhRay::new(o, d, 0.0, prune_limit(t_limit));
        let mut h = RayHit::none();
        let mut best: Option<(f32, u32, f32, f32)> = None;
        blas.bvh.ray_traverse(local, &mut h, |_, p| {
            let limit = best.map_or(t_limit, |b| b.0);
            if let Some((t, u, v)) = intersect_triangle(o, d, &blas.triangles[p], 0.0, limit) {
                let id = blas.triangle_ids[p];
                if best.is_none_or(|b| t < b.0 || (t == b.0 && id < b.1)) {
                    best = Some((t, id, u, v));
                }
            }
            best.map_or(f32::INFINITY, |b| prune_limit(b.0))
        });
        best.map(|(t, triangle, u, v)| Hit {
            t,
            object: inst.object,
            triangle,
            u,
            v,
        })
    }

    /// World box of one instance.
    pub fn instance_bounds(&self, instance: usize) -> Aabb {
        let inst = &self.instances[instance];
        transform_aabb(
            &inst.world_from_object,
            &self.meshes[&inst.mesh].bvh.nodes[0].aabb,
        )
    }

    /// Whether anything blocks the ray before `t_max`.
    pub fn any_hit(&self, ray: &Ray) -> bool {
        let world = BvhRay::new(ray.origin.into(), ray.direction.into(), 0.0, ray.t_max);
        let miss = self.tlas.ray_traverse_miss(world, |_, leaf| {
            let inst = &self.instances[leaf];
            let blas = &self.meshes[&inst.mesh];
            let (o, d) = inst.to_object_space(ray);
            let local = BvhRay::new(o, d, 0.0, ray.t_max);
            let blas_miss = blas.bvh.ray_traverse_miss(local, |_, p| {
                intersect_triangle(o, d, &blas.triangles[p], 0.0, ray.t_max)
                    .map_or(f32::INFINITY, |h| h.0)
            });
            if blas_miss {
                f32::INFINITY
            } else {
                0.0
            }
        });
        !miss
    }

    /// Total number of triangles over all instances.
    pub fn instanced_triangle_count(&self) -> usize {
        self.instances
            .iter()
            .map(|i| self.meshes[&i.mesh].triangles.len())
            .sum()
    }
}

/// Whether hit `a` wins over hit `b`: nearer, or as near on a lower (object, triangle).
pub fn precedes(a: &Hit, b: &Hit) -> bool {
    (a.t, a.object, a.triangle) < (b.t, b.object, b.triangle)
}

/// The node-pruning distance for a best hit at `t`: a little beyond it, so that box tests
/// rounded up by a few ulps never prune a node holding a hit at exactly `t` (which the
/// tie rule may prefer). Only pruning uses it; hits are compared exactly.
fn prune_limit(t: f32) -> f32 {
    t + t.abs() * 1e-5
}

/// World-space box of an object-space box under an affine transform (Arvo's method).
pub fn transform_aabb(m: &Affine3A, b: &Aabb) -> Aabb {
    let center = m.transform_point3a((b.min + b.max) * 0.5);
    let half = (b.max - b.min) * 0.5;
    let abs = glam::Mat3A::from_cols(
        m.matrix3.x_axis.abs(),
        m.matrix3.y_axis.abs(),
        m.matrix3.z_axis.abs(),
    );
    let extent = abs * half;
    Aabb::new(center - extent, center + extent)
}

/// Brute force over every triangle of every object: the reference the BVH must agree with.
pub fn brute_force_closest_hit(state: &SceneState, ray: &Ray) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    for (&id, object) in state.objects.iter() {
        let Some(mesh) = state.meshes.get(&object.mesh) else {
            continue;
        };
        let inv = object.transform.inverse();
        let o = inv.transform_point3a(ray.origin.into());
        let d = inv.transform_vector3a(ray.direction.into());
        for t in 0..mesh.triangles.len() {
            let tri = mesh.triangle_positions(t).map(Vec3A::from);
            let limit = best.map_or(ray.t_max, |b| b.t);
            if let Some((th, u, v)) = intersect_triangle(o, d, &tri, 0.0, limit) {
                if best.is_none_or(|b| th < b.t) {
                    best = Some(Hit {
                        t: th,
                        object: id,
                        triangle: t as u32,
                        u,
                        v,
                    });
                }
            }
        }
    }
    best
}
