//! An epoch: one scene state's geometry for shading — its BVH in the flat GPU layout, the
//! placement of every object's texels — which baked lights keep alive while they are
//! evaluated against it (invariant 2, docs/invariants.md).

use super::*;

/// The geometry of one epoch as accumulation needs it: the scene state (object transforms)
/// and its ray-tracing hierarchy. Shared by every baked light added under it; dropped with
/// the last of them.
#[derive(Clone)]
pub struct Epoch {
    pub state: Arc<SceneState>,
    pub bvh: Arc<SceneBvh>,
    /// World-from-object transform and normal matrix per object id (None where absent).
    placements: Arc<Vec<Option<(Affine3A, Mat3)>>>,
    /// The flat hierarchy and object placement the kernel and its twin read.
    pub layout: Arc<kernel::EpochLayout>,
    /// The epoch's occluders for culling, found on first use.
    occluders: Arc<std::sync::OnceLock<cull::Occluders>>,
}

impl Epoch {
    pub fn new(state: Arc<SceneState>, bvh: Arc<SceneBvh>) -> Epoch {
        Epoch::after(state, bvh, None)
    }

    /// An epoch that shares the flat bottom levels of `previous` where its mesh BVHs are the
    /// same ones (an edit of instances lays out only the top level).
    pub fn after(state: Arc<SceneState>, bvh: Arc<SceneBvh>, previous: Option<&Epoch>) -> Epoch {
        let len = state
            .objects
            .keys()
            .last()
            .map_or(0, |id| id.0 as usize + 1);
        let mut placements = vec![None; len];
        for (id, o) in state.objects.iter() {
            let normal = Mat3::from(o.transform.matrix3).inverse().transpose();
            placements[id.0 as usize] = Some((o.transform, normal));
        }
        let flat = GpuSceneLayout::from_scene_after(&bvh, previous.map(|p| &p.layout.layout));
        let layout = Arc::new(kernel::EpochLayout::new(flat));
        Epoch {
            state,
            bvh,
            placements: Arc::new(placements),
            layout,
            occluders: Arc::default(),
        }
    }

    /// The epoch's largest planar faces, for occlusion culling ([`cull`]).
    pub fn occluders(&self) -> &cull::Occluders {
        self.occluders
            .get_or_init(|| cull::Occluders::of(&self.state, &self.bvh))
    }

    /// Where a block's texels are in this epoch (None where its object is absent): a world
    /// box that holds every texel's position and shadow-ray origin (the object-space box's
    /// corners placed, padded by the ray-origin offset and rounding), and the cone of their
    /// world normals (exact under a rotation and uniform scale; left open otherwise).
    pub fn block_place(&self, block: &crate::atlas::TexelBlock) -> Option<cull::BlockPlace> {
        let (m, normal) = self.placements.get(block.object.0 as usize)?.as_ref()?;
        let (mut lo, mut hi) = (Vec3::INFINITY, Vec3::NEG_INFINITY);
        for c in 0..8 {
            let p = Vec3::new(
                if c & 1 == 0 { block.min.x } else { block.max.x },
                if c & 2 == 0 { block.min.y } else { block.max.y },
                if c & 4 == 0 { block.min.z } else { block.max.z },
            );
            let w = m.transform_point3(p);
            lo = lo.min(w);
            hi = hi.max(w);
        }
        // World normals keep their angles (and so the cone) under a rotation and uniform
        // scale only.
        let l = Mat3::from(m.matrix3);
        let gram = l.transpose() * l;
        let s2 = (gram.x_axis.x + gram.y_axis.y + gram.z_axis.z) / 3.0;
        let similar = [gram.x_axis, gram.y_axis, gram.z_axis]
            .iter()
            .enumerate()
            .all(|(i, c)| {
                (0..3).all(|j| (c[j] - if i == j { s2 } else { 0.0 }).abs() <= 1e-5 * s2)
            });
        let axis = (*normal * block.normal).normalize_or_zero();
        let spread = if similar && axis != Vec3::ZERO {
            block.spread + 1e-5
        } else {
            2.0
        };
        // The placement rounds by a few ulp; then each ray origin is the position moved
        // along its normal (kernel `offset_origin`): by 2⁻¹⁶·n below 1/32, else by
        // trunc(256·n) ulp. The box takes the range of that shift per axis, so it is tight
        // along the surface (a floor's box is 15 µm thick, not a millimetre).
        let r = 1e-6 * (1.0 + lo.abs().max(hi.abs()).max_element());
        let (mut min, mut max) = (lo, hi);
        for k in 0..3 {
            let (n_lo, n_hi) = if spread >= 2.0 {
                (-1.0f32, 1.0f32)
            } else {
                ((axis[k] - spread).max(-1.0), (axis[k] + spread).min(1.0))
            };
            let (a_lo, a_hi) = if lo[k] <= 0.0 && hi[k] >= 0.0 {
                (0.0, lo[k].abs().max(hi[k].abs()))
            } else {
                (lo[k].abs().min(hi[k].abs()), lo[k].abs().max(hi[k].abs()))
            };
            let (mut s_lo, mut s_hi) = (f32::INFINITY, f32::NEG_INFINITY);
            if a_lo < 1.0 / 32.0 {
                s_lo = s_lo.min(n_lo / 65536.0);
                s_hi = s_hi.max(n_hi / 65536.0);
            }
            if a_hi >= 1.0 / 32.0 {
                let ulp = |x: f32| f32::from_bits(x.to_bits() + 1) - x;
                let (u_lo, u_hi) = (ulp(a_lo.max(1.0 / 32.0)), ulp(a_hi));
                for of in [(n_lo * 256.0).trunc(), (n_hi * 256.0).trunc()] {
                    for u in [u_lo, u_hi] {
                        s_lo = s_lo.min(of * u);
                        s_hi = s_hi.max(of * u);
                    }
                }
            }
            min[k] += s_lo - r;
            max[k] += s_hi + r;
        }
        Some(cull::BlockPlace {
            min,
            max,
            positions: (lo - r, hi + r),
            normal: axis,
            spread,
        })
    }

    /// Builds the hierarchy too.
    pub fn of_state(state: Arc<SceneState>) -> Epoch {
        let bvh = Arc::new(SceneBvh::build(&state, None));
        Epoch::new(state, bvh)
    }

    /// World position and unit normal of a texel in this epoch.
    pub fn place(&self, t: &Texel) -> Option<(Vec3, Vec3)> {
        let (m, n) = self.placements.get(t.object.0 as usize)?.as_ref()?;
        Some((
            m.transform_point3(t.position),
            (*n * t.normal).normalize_or_zero(),
        ))
    }

    pub fn has_object(&self, id: ObjectId) -> bool {
        self.placements
            .get(id.0 as usize)
            .is_some_and(|p| p.is_some())
    }

    /// Approximate memory of what this epoch holds beyond the shared meshes (bytes): the
    /// top-level hierarchy, instance records and placements (the flat bottom levels are
    /// shared between epochs with the same meshes, and counted by none).
    pub fn memory(&self) -> usize {
        let flat = &self.layout.layout;
        std::mem::size_of_val(&self.bvh.tlas.nodes[..])
            + std::mem::size_of_val(&self.bvh.instances[..])
            + self.placements.len() * std::mem::size_of::<Option<(Affine3A, Mat3)>>()
            + std::mem::size_of_val(&flat.tlas_nodes[..])
            + std::mem::size_of_val(&flat.instances[..])
            + self.layout.object_instance.len() * 4
    }

    /// Whether two handles name the same epoch.
    pub fn same(&self, other: &Epoch) -> bool {
        Arc::ptr_eq(&self.state, &other.state)
    }

    /// Whether two epochs hold the same objects with the same meshes and transforms: the
    /// accumulation reads nothing else of a scene (no material, no light), so any light
    /// gives the same bits under both.
    pub fn same_geometry(&self, other: &Epoch) -> bool {
        let (a, b) = (&self.state.objects, &other.state.objects);
        Arc::ptr_eq(a, b)
            || (a.len() == b.len()
                && a.iter().zip(b.iter()).all(|((ia, oa), (ib, ob))| {
                    ia == ib
                        && (Arc::ptr_eq(oa, ob)
                            || (oa.mesh == ob.mesh && oa.transform == ob.transform))
                        && match (
                            self.state.meshes.get(&oa.mesh),
                            other.state.meshes.get(&ob.mesh),
                        ) {
                            (Some(x), Some(y)) => Arc::ptr_eq(x, y),
                            _ => false,
                        }
                }))
    }
}
