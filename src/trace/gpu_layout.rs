//! The flat buffer layout of a [`SceneBvh`] for GPU traversal (WGSL storage buffers): every
//! mesh BVH concatenated into one node array, the top level in another, triangles in leaf
//! order, and one record per instance with both transforms as 3×4 row-major matrices. All
//! records are `#[repr(C)]`, 16-byte aligned and `bytemuck::Pod`, so they upload as they are.
//!
//! Node encoding (32 bytes): `min`, `count`, `max`, `index`. `count == 0` marks an inner node
//! whose children are `index` and `index + 1`; otherwise the node is a leaf covering
//! `count` triangles (bottom level) or instances (top level) from `index` on. Bottom-level
//! indices are absolute into the shared arrays; an instance names its mesh's root node.

use super::{intersect_triangle, Hit, Ray, SceneBvh};
use crate::scene::{MeshId, ObjectId};
use bytemuck::{Pod, Zeroable};
use glam::{Affine3A, Vec3A};
use obvhs::bvh2::Bvh2;
use std::collections::HashMap;
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GpuBvhNode {
    pub min: [f32; 3],
    pub count: u32,
    pub max: [f32; 3],
    pub index: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GpuTriangle {
    /// Corners in object space; the fourth lane of `v0` holds the mesh triangle index as bits.
    pub v0: [f32; 4],
    pub v1: [f32; 4],
    pub v2: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GpuInstance {
    /// Rows of the 3×4 world-from-object matrix.
    pub world_from_object: [[f32; 4]; 3],
    /// Rows of the 3×4 object-from-world matrix.
    pub object_from_world: [[f32; 4]; 3],
    /// Index of the mesh's root node in `blas_nodes`.
    pub blas_root: u32,
    pub object_id: u32,
    pub _pad: [u32; 2],
}

/// The whole two-level hierarchy as flat arrays. The bottom levels (every mesh's nodes and
/// triangles) are shared with the layout of an epoch that has the same mesh BVHs: an edit
/// that moves, adds or removes instances of existing meshes lays out only the top level.
#[derive(Clone, Debug, Default)]
pub struct GpuSceneLayout {
    pub tlas_nodes: Vec<GpuBvhNode>,
    pub instances: Vec<GpuInstance>,
    pub blas_nodes: Arc<Vec<GpuBvhNode>>,
    pub triangles: Arc<Vec<GpuTriangle>>,
    /// The mesh BVHs laid out (id, address), sorted, and each one's root in `blas_nodes`.
    meshes: Arc<Vec<(MeshId, usize)>>,
    roots: Arc<HashMap<MeshId, u32>>,
}

fn rows(m: &Affine3A) -> [[f32; 4]; 3] {
    let c = m.to_cols_array_2d(); // 4 columns of 3
    [0, 1, 2].map(|r| [c[0][r], c[1][r], c[2][r], c[3][r]])
}

fn flatten(bvh: &Bvh2, node_offset: u32, prim_offset: u32, out: &mut Vec<GpuBvhNode>) {
    out.extend(bvh.nodes.iter().map(|n| {
        let leaf = n.prim_count > 0;
        GpuBvhNode {
            min: n.aabb.min.to_array(),
            count: n.prim_count,
            max: n.aabb.max.to_array(),
            index: if leaf {
                n.first_index + prim_offset
            } else {
                n.first_index + node_offset
            },
        }
    }));
}

impl GpuSceneLayout {
    /// Lays out `scene` for upload.
    pub fn from_scene(scene: &SceneBvh) -> GpuSceneLayout {
        GpuSceneLayout::from_scene_after(scene, None)
    }

    /// Lays out `scene`, sharing the bottom levels of `previous` where it laid out the same
    /// mesh BVHs.
    pub fn from_scene_after(scene: &SceneBvh, previous: Option<&GpuSceneLayout>) -> GpuSceneLayout {
        let mut meshes: Vec<(MeshId, usize)> = scene
            .meshes
            .iter()
            .map(|(id, m)| (*id, Arc::as_ptr(m) as usize))
            .collect();
        meshes.sort();
        let mut layout = match previous {
            Some(p) if *p.meshes == meshes => GpuSceneLayout {
                blas_nodes: p.blas_nodes.clone(),
                triangles: p.triangles.clone(),
                meshes: p.meshes.clone(),
                roots: p.roots.clone(),
                ..Default::default()
            },
            _ => GpuSceneLayout::bottom_levels(scene, meshes),
        };
        flatten(&scene.tlas, 0, 0, &mut layout.tlas_nodes);
        let roots = &layout.roots;
        layout.instances = scene
            .instances
            .iter()
            .map(|i| GpuInstance {
                world_from_object: rows(&i.world_from_object),
                object_from_world: rows(&i.object_from_world),
                blas_root: roots[&i.mesh],
                object_id: i.object.0,
                _pad: [0; 2],
            })
            .collect();
        layout
    }

    /// Every mesh BVH's nodes and triangles, concatenated in mesh id order.
    fn bottom_levels(scene: &SceneBvh, meshes: Vec<(MeshId, usize)>) -> GpuSceneLayout {
        let (mut nodes, mut triangles) = (Vec::new(), Vec::new());
        let mut roots = HashMap::new();
        for &(id, _) in &meshes {
            let blas = &scene.meshes[&id];
            let node_offset = nodes.len() as u32;
            let prim_offset = triangles.len() as u32;
            flatten(&blas.bvh, node_offset, prim_offset, &mut nodes);
            triangles.extend(
                blas.triangles
                    .iter()
                    .zip(&blas.triangle_ids)
                    .map(|(t, &id)| GpuTriangle {
                        v0: [t[0].x, t[0].y, t[0].z, f32::from_bits(id)],
                        v1: [t[1].x, t[1].y, t[1].z, 0.0],
                        v2: [t[2].x, t[2].y, t[2].z, 0.0],
                    }),
            );
            roots.insert(id, node_offset);
        }
        GpuSceneLayout {
            blas_nodes: Arc::new(nodes),
            triangles: Arc::new(triangles),
            meshes: Arc::new(meshes),
            roots: Arc::new(roots),
            ..Default::default()
        }
    }

    /// Bytes the layout occupies on the device.
    pub fn byte_size(&self) -> usize {
        std::mem::size_of_val(self.tlas_nodes.as_slice())
            + std::mem::size_of_val(self.instances.as_slice())
            + std::mem::size_of_val(self.blas_nodes.as_slice())
            + std::mem::size_of_val(self.triangles.as_slice())
    }

    /// Closest hit by walking the flat arrays exactly as a GPU kernel does (a plain stack, no
    /// pointers): the executable specification of the layout, checked against [`SceneBvh`].
    pub fn closest_hit(&self, ray: &Ray) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_max = ray.t_max;
        let inv_w = safe_inverse(ray.direction.into());
        walk(
            &self.tlas_nodes,
            0,
            ray.origin.into(),
            inv_w,
            &mut t_max,
            &mut |first, count, t_max| {
                for inst in &self.instances[first as usize..(first + count) as usize] {
                    let m = &inst.object_from_world;
                    let o = apply_rows(m, ray.origin.into(), 1.0);
                    let d = apply_rows(m, ray.direction.into(), 0.0);
                    let inv = safe_inverse(d);
                    walk(
                        &self.blas_nodes,
                        inst.blas_root,
                        o,
                        inv,
                        t_max,
                        &mut |tf, tc, t_max| {
                            for tri in &self.triangles[tf as usize..(tf + tc) as usize] {
                                let corners =
                                    [tri.v0, tri.v1, tri.v2].map(|v| Vec3A::new(v[0], v[1], v[2]));
                                if let Some((t, u, v)) =
                                    intersect_triangle(o, d, &corners, 0.0, *t_max)
                                {
                                    if t < *t_max {
                                        *t_max = t;
                                        best = Some(Hit {
                                            t,
                                            object: ObjectId(inst.object_id),
                                            triangle: tri.v0[3].to_bits(),
                                            u,
                                            v,
                                        });
                                    }
                                }
                            }
                        },
                    );
                }
            },
        );
        best
    }
}

fn apply_rows(m: &[[f32; 4]; 3], p: Vec3A, w: f32) -> Vec3A {
    let r = |i: usize| m[i][0] * p.x + m[i][1] * p.y + m[i][2] * p.z + m[i][3] * w;
    Vec3A::new(r(0), r(1), r(2))
}

fn safe_inverse(d: Vec3A) -> Vec3A {
    d.to_array()
        .map(|x| {
            if x.abs() < f32::MIN_POSITIVE {
                f32::MAX.copysign(x)
            } else {
                1.0 / x
            }
        })
        .into()
}

fn slab(node: &GpuBvhNode, o: Vec3A, inv: Vec3A, t_max: f32) -> bool {
    let t0 = (Vec3A::from(node.min) - o) * inv;
    let t1 = (Vec3A::from(node.max) - o) * inv;
    let near = t0.min(t1).max_element().max(0.0);
    let far = t0.max(t1).min_element().min(t_max);
    near <= far
}

/// Stack traversal of one node array; `leaf(first, count, t_max)` may shrink `t_max`.
fn walk(
    nodes: &[GpuBvhNode],
    root: u32,
    o: Vec3A,
    inv: Vec3A,
    t_max: &mut f32,
    leaf: &mut dyn FnMut(u32, u32, &mut f32),
) {
    if nodes.is_empty() {
        return;
    }
    let mut stack = vec![root];
    while let Some(i) = stack.pop() {
        let node = &nodes[i as usize];
        if !slab(node, o, inv, *t_max) {
            continue;
        }
        if node.count > 0 {
            leaf(node.index, node.count, t_max);
        } else {
            stack.push(node.index);
            stack.push(node.index + 1);
        }
    }
}
