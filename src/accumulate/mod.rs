//! Accumulation: turning virtual lights into light on the lightmap, forwards and backwards
//! (paper Section 4.4, invariants 1 and 2, docs/invariants.md).
//!
//! A batch is a list of (virtual light, sign, epoch). For every valid texel of the atlas the
//! light's irradiance ([`VirtualLight::irradiance`]) at the texel's position and normal *in
//! that epoch* (the object's transform then; texels of objects absent from the epoch get
//! nothing) times its visibility (S shadow rays to points spread over the light, traced
//! through that epoch's geometry) is quantized ([`kernel`]: `floor(E·scale + 0.5)` in f32) and added or subtracted.
//! Subtracting a light with the epoch it was added under therefore removes exactly what it
//! added, whatever happened to the scene since.
//!
//! The CPU backend is the kernel's twin ([`kernel`]): the same f32 arithmetic as
//! `shaders/accumulate.wgsl`, so it is the oracle the device is tested against.

pub mod abi;
pub mod contribution;
pub mod cull;
pub mod device;
pub mod gpu;
pub mod kernel;
pub mod moved;

use crate::atlas::{Atlas, Texel};
use crate::lightmap::Lightmap;
use crate::scene::{ObjectId, SceneState};
use crate::trace::gpu_layout::GpuSceneLayout;
use crate::trace::SceneBvh;
use crate::virtual_light::VirtualLight;
use glam::{Affine3A, Mat3, Vec3};
use rayon::prelude::*;
use std::sync::Arc;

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

/// One entry of a batch.
#[derive(Clone)]
pub struct BatchEntry {
    pub light: VirtualLight,
    /// +1 adds the light, −1 subtracts it.
    pub sign: i8,
    pub epoch: Epoch,
}

/// Settings of the accumulation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AccumulateSettings {
    /// Shadow rays per texel and area light (S). 1 is the paper's one-point visibility (to
    /// the light's centre).
    pub shadow_samples: u32,
    /// Skip (texel block, light) pairs proven to give nothing: facing away or behind an
    /// occluder ([`cull`]). Exact: off gives the same bits, evaluating every pair (kept for
    /// the tests that show it).
    pub culling: bool,
    /// Memory (MiB) for the engine's record of what each baked light put on the lightmap
    /// ([`contribution`]): taking a recorded light out, or re-powering it, then traces no
    /// ray. 0 records nothing (a one-shot bake, which never takes a light out).
    pub contribution_cache_mib: u32,
}

impl Default for AccumulateSettings {
    fn default() -> Self {
        AccumulateSettings {
            shadow_samples: 4,
            culling: true,
            contribution_cache_mib: 1024,
        }
    }
}

/// Work done by an accumulation.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AccumulateStats {
    /// Texel-light pairs evaluated.
    pub evaluations: u64,
    /// Texel-light pairs culled ([`cull`]: facing away or proven in shadow), not evaluated.
    pub culled: u64,
    /// Texel-light pairs evaluated on each object's texels (indexed by object id; CPU
    /// backend): what proves an edit's work stays where the edit is.
    pub by_object: Vec<u64>,
}

impl AccumulateStats {
    /// Counts `n` pairs evaluated on `object`'s texels.
    fn count(&mut self, object: ObjectId, n: u64) {
        let i = object.0 as usize;
        if self.by_object.len() <= i {
            self.by_object.resize(i + 1, 0);
        }
        self.by_object[i] += n;
        self.evaluations += n;
    }
}

/// Points on a light its shadow rays aim at, the same for every texel: a point light's
/// position, a sun's direction, a clustered light's [`ShadowPoints`] (at most
/// [`crate::virtual_light::MAX_SHADOW_POINTS`]) or stratified points on an emitter's shape.
pub fn shadow_targets(light: &VirtualLight, samples: u32) -> Vec<ShadowTarget> {
    let s = samples.max(1);
    match light {
        VirtualLight::Point { position, .. } => vec![ShadowTarget::Point(*position)],
        VirtualLight::Directional { direction, .. } => vec![ShadowTarget::Direction(-*direction)],
        VirtualLight::Polygon { shadow_points, .. } | VirtualLight::Disk { shadow_points, .. }
            if !shadow_points.is_empty() =>
        {
            let spread = &shadow_points.spread;
            let points: Vec<Vec3> = if s == 1 || spread.is_empty() {
                shadow_points
                    .centre
                    .or(spread.first().copied())
                    .into_iter()
                    .collect()
            } else {
                spread.iter().take(s as usize).copied().collect()
            };
            points.into_iter().map(ShadowTarget::Point).collect()
        }
        VirtualLight::Polygon { normal, .. } | VirtualLight::Disk { normal, .. } => light
            .shape_points(s)
            .into_iter()
            // Lifted off the emitter, so the ray may run to it (kernel::SHADOW_T_MAX).
            .map(|p| ShadowTarget::Point(crate::trace::offset_ray_origin(p, *normal)))
            .collect(),
    }
}

/// Where a shadow ray goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ShadowTarget {
    Point(Vec3),
    /// Towards infinity along this direction.
    Direction(Vec3),
}

/// The batch's entries grouped by epoch, packed for the kernel: (epoch, packed lights).
pub fn pack_by_epoch(
    batch: &[BatchEntry],
    settings: &AccumulateSettings,
) -> Vec<(Epoch, kernel::PackedBatch)> {
    pack_groups(batch, settings)
        .into_iter()
        .map(|(epoch, _, packed)| (epoch, packed))
        .collect()
}

/// [`pack_by_epoch`] with the batch index of each packed light: (epoch, indices, lights).
fn pack_groups(
    batch: &[BatchEntry],
    settings: &AccumulateSettings,
) -> Vec<(Epoch, Vec<usize>, kernel::PackedBatch)> {
    let mut groups: Vec<(Epoch, Vec<usize>)> = Vec::new();
    for (i, e) in batch.iter().enumerate() {
        match groups.iter_mut().find(|(ep, _)| ep.same(&e.epoch)) {
            Some((_, v)) => v.push(i),
            None => groups.push((e.epoch.clone(), vec![i])),
        }
    }
    groups
        .into_iter()
        .map(|(epoch, idx)| {
            let targets: Vec<Vec<ShadowTarget>> = idx
                .iter()
                .map(|&i| shadow_targets(&batch[i].light, settings.shadow_samples))
                .collect();
            let lights: Vec<(&VirtualLight, bool, &[ShadowTarget])> = idx
                .iter()
                .zip(&targets)
                .map(|(&i, t)| (&batch[i].light, batch[i].sign < 0, &t[..]))
                .collect();
            let packed = kernel::pack(&lights);
            (epoch, idx, packed)
        })
        .collect()
}

/// The kernel's texel records of an atlas page.
pub fn page_texels(atlas: &Atlas, page: usize) -> Vec<kernel::GpuTexel> {
    atlas.pages[page]
        .texels
        .iter()
        .map(|t| kernel::GpuTexel::of(t.as_ref()))
        .collect()
}

/// Accumulates a batch into the lightmap on the CPU — the kernel's twin, rayon over texel
/// blocks — and marks the tiles it changed. Each block evaluates only the lights that no
/// occluder proves hidden from it ([`cull`]: exact, the skipped pairs would give zero). The
/// whole batch lands at once: callers see states between batches only.
pub fn accumulate(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    batch: &[BatchEntry],
    settings: &AccumulateSettings,
) -> AccumulateStats {
    accumulate_recording(lightmap, atlas, batch, settings, &[]).0
}

/// [`accumulate`], recording the terms ([`contribution`]) of the entries `record` marks:
/// for each batch entry its (page, terms), empty where not recorded.
pub fn accumulate_recording(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    batch: &[BatchEntry],
    settings: &AccumulateSettings,
    record: &[bool],
) -> (AccumulateStats, Vec<contribution::PageTerms>) {
    let groups = pack_groups(batch, settings);
    let none = cull::Occluders::default();
    let culls: Vec<cull::BatchCull> = groups
        .iter()
        .map(|(epoch, _, packed)| {
            let occluders = if settings.culling {
                epoch.occluders()
            } else {
                &none
            };
            cull::BatchCull::new(occluders, packed, settings.culling)
        })
        .collect();
    // Per group, which of its packed lights to record.
    let marks: Vec<Vec<bool>> = groups
        .iter()
        .map(|(_, idx, _)| {
            idx.iter()
                .map(|&i| record.get(i).copied().unwrap_or(false))
                .collect()
        })
        .collect();
    let scale = lightmap.scale;
    let mut stats = AccumulateStats::default();
    let mut recorded: Vec<contribution::PageTerms> = vec![Vec::new(); batch.len()];
    for page in 0..atlas.pages.len() {
        let texels = page_texels(atlas, page);
        let blocks = &atlas.pages[page].blocks;
        type BlockOut = (
            Vec<[i64; 3]>,
            AccumulateStats,
            Vec<(usize, contribution::Term)>,
        );
        let per_block: Vec<BlockOut> = blocks
            .par_iter()
            .map(|block| {
                let mut sums = vec![[0i64; 3]; block.texels.len()];
                let mut st = AccumulateStats::default();
                let mut lights = Vec::new();
                let mut terms = Vec::new();
                let mut block_terms = Vec::new();
                for (((epoch, idx, packed), cull), mark) in groups.iter().zip(&culls).zip(&marks) {
                    let Some(place) = epoch.block_place(block) else {
                        continue;
                    };
                    let mut culled = 0;
                    cull.reaching(&place, &mut lights, &mut culled);
                    let n = block.texels.len() as u64;
                    st.culled += culled * n;
                    st.evaluations += lights.len() as u64 * n;
                    if lights.is_empty() {
                        continue;
                    }
                    for (sum, &i) in sums.iter_mut().zip(&block.texels) {
                        let s = kernel::texel_sum_recording(
                            &texels[i as usize],
                            packed,
                            &lights,
                            &epoch.layout,
                            scale,
                            mark,
                            &mut terms,
                        );
                        for c in 0..3 {
                            sum[c] = sum[c].wrapping_add(s[c]);
                        }
                        block_terms.extend(terms.drain(..).map(|(l, g, f)| {
                            (idx[l as usize], contribution::Term { texel: i, g, f })
                        }));
                    }
                }
                (sums, st, block_terms)
            })
            .collect();
        let mut delta = vec![[0i64; 3]; texels.len()];
        for (block, (sums, st, terms)) in blocks.iter().zip(per_block) {
            stats.count(block.object, st.evaluations);
            stats.culled += st.culled;
            for (&i, s) in block.texels.iter().zip(sums) {
                delta[i as usize] = s;
            }
            contribution::gather(&mut recorded, page as u32, terms);
        }
        lightmap.add_page_delta(page, &delta);
    }
    (stats, recorded)
}

/// Re-powers lights under one epoch: each pair is (the light as baked, a light of the same
/// shape with another power, [`VirtualLight::same_shape`]). The same bits as subtracting the
/// old lights and adding the new ones, at one evaluation per texel and pair instead of two
/// ([`kernel::texel_relit_of`]); culled per block like [`accumulate`]. CPU backend.
///
/// Records the terms ([`contribution`]) of the new lights `record` marks: per pair its
/// (page, terms), empty where not recorded.
pub fn accumulate_relit(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    pairs: &[(VirtualLight, VirtualLight)],
    epoch: &Epoch,
    settings: &AccumulateSettings,
    record: &[bool],
) -> (AccumulateStats, Vec<contribution::PageTerms>) {
    let mut stats = AccumulateStats::default();
    let mut recorded: Vec<contribution::PageTerms> = vec![Vec::new(); pairs.len()];
    if pairs.is_empty() {
        return (stats, recorded);
    }
    let targets: Vec<Vec<ShadowTarget>> = pairs
        .iter()
        .map(|(_, l)| shadow_targets(l, settings.shadow_samples))
        .collect();
    let pack_of = |old: bool| {
        let entries: Vec<(&VirtualLight, bool, &[ShadowTarget])> = pairs
            .iter()
            .zip(&targets)
            .map(|((o, n), t)| (if old { o } else { n }, false, &t[..]))
            .collect();
        kernel::pack(&entries)
    };
    let packed = pack_of(false);
    let old_power: Vec<[f32; 4]> = pack_of(true).lights.iter().map(|l| l.c).collect();
    let none = cull::Occluders::default();
    let occluders = if settings.culling {
        epoch.occluders()
    } else {
        &none
    };
    let cull = cull::BatchCull::new(occluders, &packed, settings.culling);
    let scale = lightmap.scale;
    for page in 0..atlas.pages.len() {
        let texels = page_texels(atlas, page);
        let blocks = &atlas.pages[page].blocks;
        type BlockOut = (Vec<[i64; 3]>, u64, u64, Vec<(usize, contribution::Term)>);
        let per_block: Vec<BlockOut> = blocks
            .par_iter()
            .map(|block| {
                let Some(place) = epoch.block_place(block) else {
                    return (Vec::new(), 0, 0, Vec::new());
                };
                let (mut lights, mut culled) = (Vec::new(), 0);
                cull.reaching(&place, &mut lights, &mut culled);
                let n = block.texels.len() as u64;
                let mut terms = Vec::new();
                let mut block_terms = Vec::new();
                let sums = if lights.is_empty() {
                    Vec::new()
                } else {
                    block
                        .texels
                        .iter()
                        .map(|&i| {
                            let s = kernel::texel_relit_of(
                                &texels[i as usize],
                                &packed,
                                &old_power,
                                &lights,
                                &epoch.layout,
                                scale,
                                &mut terms,
                            );
                            block_terms.extend(
                                terms
                                    .drain(..)
                                    .filter(|t| record.get(t.0 as usize).copied().unwrap_or(false))
                                    .map(|(l, g, f)| {
                                        (l as usize, contribution::Term { texel: i, g, f })
                                    }),
                            );
                            s
                        })
                        .collect()
                };
                (sums, lights.len() as u64 * n, culled * n, block_terms)
            })
            .collect();
        let mut delta = vec![[0i64; 3]; texels.len()];
        for (block, (sums, evaluated, culled, terms)) in blocks.iter().zip(per_block) {
            stats.count(block.object, evaluated);
            stats.culled += culled;
            for (&i, s) in block.texels.iter().zip(sums) {
                delta[i as usize] = s;
            }
            contribution::gather(&mut recorded, page as u32, terms);
        }
        lightmap.add_page_delta(page, &delta);
    }
    (stats, recorded)
}

/// Work done by a differential re-evaluation.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DifferentialStats {
    /// Texel-light evaluations a full subtract-and-add would do.
    pub full_evaluations: u64,
    /// Those actually done, in all and per object.
    pub done: AccumulateStats,
}

/// The objects that differ between two epochs (mesh, transform, presence) and their boxes
/// in both: what differential re-evaluation and the error estimates test shadow rays against.
pub struct ChangedGeometry {
    /// Per object id, whether it changed.
    pub changed: Vec<bool>,
    /// World boxes (min xyz, max xyz) of the changed objects' instances in either epoch,
    /// padded so that rounding in a box test never misses a triangle an exact test would hit.
    pub boxes: Vec<[f32; 6]>,
}

impl ChangedGeometry {
    pub fn between(old: &Epoch, new: &Epoch) -> ChangedGeometry {
        let mut changed: Vec<bool> = Vec::new();
        let mut boxes: Vec<[f32; 6]> = Vec::new();
        let note = |id: ObjectId, changed: &mut Vec<bool>| {
            if changed.len() <= id.0 as usize {
                changed.resize(id.0 as usize + 1, false);
            }
            changed[id.0 as usize] = true;
        };
        let (o, n) = (&old.state.objects, &new.state.objects);
        for (id, a) in o.iter() {
            match n.get(id) {
                Some(b)
                    if Arc::ptr_eq(a, b) || (a.mesh == b.mesh && a.transform == b.transform) => {}
                _ => note(*id, &mut changed),
            }
        }
        for id in n.keys() {
            if !o.contains_key(id) {
                note(*id, &mut changed);
            }
        }
        for epoch in [old, new] {
            for (i, inst) in epoch.bvh.instances.iter().enumerate() {
                if changed
                    .get(inst.object.0 as usize)
                    .copied()
                    .unwrap_or(false)
                {
                    let b = epoch.bvh.instance_bounds(i);
                    let (min, max): (Vec3, Vec3) = (b.min.into(), b.max.into());
                    let pad = (max - min).max_element() * 1e-4
                        + 1e-6
                        + min.abs().max(max.abs()).max_element() * 1e-6;
                    boxes.push([
                        min.x - pad,
                        min.y - pad,
                        min.z - pad,
                        max.x + pad,
                        max.y + pad,
                        max.z + pad,
                    ]);
                }
            }
        }
        ChangedGeometry { changed, boxes }
    }

    pub fn object_changed(&self, id: ObjectId) -> bool {
        self.changed.get(id.0 as usize).copied().unwrap_or(false)
    }
}

/// Moves `lights`, baked under `old`, to `new` by evaluating only what can differ (beyond the
/// paper; see [`kernel::texel_differential_of`]): the same bits as subtracting them with `old`
/// and adding them with `new`, at the cost of the texels the changed objects affect. Per
/// texel block: a block on a changed object evaluates, in each epoch, the lights no occluder
/// hides from it there; any other block only the lights [`differential_lights`] keeps, and
/// then per texel only where a shadow ray meets a changed object's box.
///
/// A light with a record under the old epoch (`priors`) is taken off a changed object's
/// texels from its record instead of evaluated there in the old epoch, and the differential
/// returns what it found of it ([`contribution::Revisit`]), from which its record is carried
/// into the new epoch ([`RecordCarrier`]).
pub fn accumulate_differential(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    lights: &[VirtualLight],
    priors: &[Option<&contribution::Contribution>],
    old: &Epoch,
    new: &Epoch,
    settings: &AccumulateSettings,
) -> (DifferentialStats, Vec<contribution::Revisit>) {
    differential(lightmap, atlas, lights, priors, old, new, settings, false)
}

/// [`accumulate_differential`]; with `off_moved` on every texel but those of the changed
/// objects (their revisits hold nothing of them): what the engine runs for lights whose
/// change there its moved-object preview already holds ([`moved`]).
#[allow(clippy::too_many_arguments)] // the entry point's arguments and the choice
pub(crate) fn differential(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    lights: &[VirtualLight],
    priors: &[Option<&contribution::Contribution>],
    old: &Epoch,
    new: &Epoch,
    settings: &AccumulateSettings,
    off_moved: bool,
) -> (DifferentialStats, Vec<contribution::Revisit>) {
    let record: Vec<bool> = (0..lights.len())
        .map(|l| priors.get(l).is_some_and(|p| p.is_some()))
        .collect();
    let record = &record[..];
    let targets: Vec<Vec<ShadowTarget>> = lights
        .iter()
        .map(|l| shadow_targets(l, settings.shadow_samples))
        .collect();
    let entries: Vec<(&VirtualLight, bool, &[ShadowTarget])> = lights
        .iter()
        .zip(&targets)
        .map(|(l, t)| (l, false, &t[..]))
        .collect();
    let packed = kernel::pack(&entries);
    let none = cull::Occluders::default();
    let (occ_old, occ_new) = if settings.culling {
        (old.occluders(), new.occluders())
    } else {
        (&none, &none)
    };
    let (cull_old, cull_new) = (
        cull::BatchCull::new(occ_old, &packed, settings.culling),
        cull::BatchCull::new(occ_new, &packed, settings.culling),
    );
    let geometry = ChangedGeometry::between(old, new);
    let moved = MovedTexels::of(atlas, &geometry);
    let (changed, boxes) = (&geometry.changed, &geometry.boxes);
    let instances = kernel::ChangedInstances {
        objects: changed.clone(),
        old: old.layout.instances_of(changed),
        new: new.layout.instances_of(changed),
    };
    let scale = lightmap.scale;
    let mut stats = DifferentialStats::default();
    let mut revisits = vec![contribution::Revisit::default(); lights.len()];
    /// A block's change, pairs evaluated, new terms (light, term) and revisited texels
    /// (light, texel) of recorded lights.
    type BlockOut = (
        Vec<[i64; 3]>,
        u64,
        Vec<(usize, contribution::Term)>,
        Vec<(u32, u32)>,
    );
    for page in 0..atlas.pages.len() {
        let texels = page_texels(atlas, page);
        let blocks = &atlas.pages[page].blocks;
        let lists = differential_lists(blocks, old, new, &cull_old, &cull_new, &geometry);
        let per_block: Vec<BlockOut> = blocks
            .par_iter()
            .zip(&lists)
            .map(|(block, kept)| {
                let mut sums = vec![[0i64; 3]; block.texels.len()];
                let mut evaluated = 0u64;
                let n = block.texels.len() as u64;
                let mut list = Vec::new();
                let mut terms = Vec::new();
                let mut found = Vec::new();
                let mut again = Vec::new();
                if changed
                    .get(block.object.0 as usize)
                    .copied()
                    .unwrap_or(false)
                {
                    if off_moved {
                        return (sums, 0, terms, again);
                    }
                    // Moved, added or removed: its texels are elsewhere (or nowhere) in each
                    // epoch, so each is evaluated in full there (and recorded in the new).
                    for (epoch, cull, sign) in [(new, &cull_new, 1i64), (old, &cull_old, -1)] {
                        let Some(place) = epoch.block_place(block) else {
                            continue;
                        };
                        cull.reaching(&place, &mut list, &mut 0);
                        if sign < 0 {
                            // Recorded lights come off these texels from their records.
                            list.retain(|&l| !record[l as usize]);
                        }
                        evaluated += list.len() as u64 * n;
                        let marks: &[bool] = if sign > 0 { record } else { &[] };
                        for (sum, &i) in sums.iter_mut().zip(&block.texels) {
                            let s = kernel::texel_sum_recording(
                                &texels[i as usize],
                                &packed,
                                &list,
                                &epoch.layout,
                                scale,
                                marks,
                                &mut found,
                            );
                            terms.extend(found.drain(..).map(|(l, g, f)| {
                                (l as usize, contribution::Term { texel: i, g, f })
                            }));
                            for c in 0..3 {
                                sum[c] = sum[c].wrapping_add(s[c].wrapping_mul(sign));
                            }
                        }
                    }
                    return (sums, evaluated, terms, again);
                }
                if kept.is_empty() {
                    return (sums, 0, terms, again);
                }
                let mut revisited = Vec::new();
                for (sum, &i) in sums.iter_mut().zip(&block.texels) {
                    let (s, e) = kernel::texel_differential_of(
                        &texels[i as usize],
                        &packed,
                        kept,
                        &old.layout,
                        &new.layout,
                        &instances,
                        boxes,
                        scale,
                        record,
                        &mut revisited,
                    );
                    for (l, now) in revisited.drain(..) {
                        again.push((l, i));
                        if let Some((g, f)) = now {
                            terms.push((l as usize, contribution::Term { texel: i, g, f }));
                        }
                    }
                    *sum = s;
                    evaluated += e;
                }
                (sums, evaluated, terms, again)
            })
            .collect();
        let mut delta = vec![[0i64; 3]; texels.len()];
        for (block, (sums, e, terms, again)) in blocks.iter().zip(per_block) {
            stats.full_evaluations += 2 * block.texels.len() as u64 * lights.len() as u64;
            stats.done.count(block.object, e);
            for (&i, s) in block.texels.iter().zip(sums) {
                delta[i as usize] = s;
            }
            for (l, t) in again {
                revisits[l as usize].evaluated(page as u32, t);
            }
            for (l, term) in terms {
                let pages = &mut revisits[l].terms;
                match pages.last_mut() {
                    Some((p, v)) if *p == page as u32 => v.push(term),
                    _ => pages.push((page as u32, vec![term])),
                }
            }
        }
        if !off_moved {
            subtract_recorded_on_moved(&mut delta, page, &moved, &packed, priors, scale);
        }
        lightmap.add_page_delta(page, &delta);
    }
    revisits.iter_mut().for_each(contribution::Revisit::finish);
    (stats, revisits)
}

/// The texels of the objects that changed between two epochs, page by page: where a
/// recorded light is taken off them from its record, and where its record is replaced.
pub struct MovedTexels {
    /// Per page, a mask over its texels; None where the page holds none of them.
    pages: Vec<Option<Vec<bool>>>,
}

impl MovedTexels {
    pub fn of(atlas: &Atlas, changed: &ChangedGeometry) -> MovedTexels {
        let pages = atlas
            .pages
            .iter()
            .map(|p| {
                if !p.blocks.iter().any(|b| changed.object_changed(b.object)) {
                    return None;
                }
                Some(
                    p.texels
                        .iter()
                        .map(|t| t.as_ref().is_some_and(|t| changed.object_changed(t.object)))
                        .collect(),
                )
            })
            .collect();
        MovedTexels { pages }
    }

    /// Whether the page holds any.
    pub fn on_page(&self, page: u32) -> bool {
        self.pages[page as usize].is_some()
    }

    pub fn contains(&self, page: u32, texel: u32) -> bool {
        self.pages[page as usize]
            .as_ref()
            .is_some_and(|m| m[texel as usize])
    }
}

/// Takes the recorded lights (`priors`, by packed light) off the moved texels of a page:
/// what evaluating them there in the old epoch and subtracting would do, from their terms
/// ([`kernel::quantized_term`] of each light's packed power).
pub(super) fn subtract_recorded_on_moved(
    delta: &mut [[i64; 3]],
    page: usize,
    moved: &MovedTexels,
    packed: &kernel::PackedBatch,
    priors: &[Option<&contribution::Contribution>],
    scale: f32,
) {
    let page = page as u32;
    if !moved.on_page(page) {
        return;
    }
    for (light, prior) in packed.lights.iter().zip(priors) {
        let Some(prior) = prior else {
            continue;
        };
        let Some((_, terms)) = prior.pages().iter().find(|(p, _)| *p == page) else {
            continue;
        };
        for t in terms.iter().filter(|t| moved.contains(page, t.texel)) {
            let q = kernel::quantized_term(light.c, t.g, t.f, scale);
            let d = &mut delta[t.texel as usize];
            for c in 0..3 {
                d[c] = d[c].wrapping_sub(q[c]);
            }
        }
    }
}

/// Carries records through one differential re-evaluation ([`contribution::carried`]).
pub struct RecordCarrier {
    moved: MovedTexels,
}

impl RecordCarrier {
    pub fn new(atlas: &Atlas, old: &Epoch, new: &Epoch) -> RecordCarrier {
        RecordCarrier {
            moved: MovedTexels::of(atlas, &ChangedGeometry::between(old, new)),
        }
    }

    /// The record of a light the differential moved, from its record before and what the
    /// differential found of it; None where the record before stays exactly true (nothing
    /// of it was evaluated again and no term lies on a changed object).
    pub fn carry(
        &self,
        prior: &contribution::Contribution,
        revisit: &contribution::Revisit,
    ) -> Option<contribution::PageTerms> {
        let touched = prior.pages().iter().any(|(p, _)| self.moved.on_page(*p));
        if !touched && revisit.texels.is_empty() && revisit.terms.is_empty() {
            return None;
        }
        Some(contribution::carried(
            prior,
            |page, texel| self.moved.contains(page, texel),
            revisit,
        ))
    }
}

/// Blocks tested together first by [`differential_lists`]: neighbours on the page, mostly
/// neighbours in the scene.
const DIFFERENTIAL_GROUP: usize = 16;

/// Per block of a page, the lights (indices into the packed batch) whose move from the old
/// epoch to the new can change the block, for blocks whose object did not change (empty for
/// the others): [`differential_lights`] of each block, among the lights whose shaft to the
/// box of the block's group of [`DIFFERENTIAL_GROUP`] neighbours may meet a changed box (a
/// shaft from a larger box holds the block's). The decision the CPU twin and the device
/// share.
pub fn differential_lists(
    blocks: &[crate::atlas::TexelBlock],
    old: &Epoch,
    new: &Epoch,
    cull_old: &cull::BatchCull,
    cull_new: &cull::BatchCull,
    changed: &ChangedGeometry,
) -> Vec<Vec<u32>> {
    blocks
        .par_chunks(DIFFERENTIAL_GROUP)
        .flat_map_iter(|group| {
            let places: Vec<Option<cull::BlockPlace>> = group
                .iter()
                .map(|b| {
                    if changed.object_changed(b.object) {
                        return None;
                    }
                    let place = new.block_place(b)?;
                    old.block_place(b).map(|_| place)
                })
                .collect();
            let (mut lo, mut hi) = (Vec3::INFINITY, Vec3::NEG_INFINITY);
            for p in places.iter().flatten() {
                lo = lo.min(p.min);
                hi = hi.max(p.max);
            }
            let near: Vec<u32> = if lo.x <= hi.x {
                (0..cull_new.targets.len() as u32)
                    .filter(|&l| {
                        cull::shaft_meets_boxes(
                            lo,
                            hi,
                            cull_new.targets[l as usize],
                            &changed.boxes,
                        )
                    })
                    .collect()
            } else {
                Vec::new()
            };
            places
                .into_iter()
                .map(|place| {
                    let mut list = Vec::new();
                    if let Some(place) = place {
                        if !near.is_empty() {
                            differential_lights(
                                &place,
                                cull_old,
                                cull_new,
                                &changed.boxes,
                                &near,
                                &mut list,
                            );
                        }
                    }
                    list
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Of the `candidates` (indices into the packed batch), the lights whose move from the old
/// epoch to the new can change a block whose object did not change, so that it is in the
/// same place in both: those not facing away from it, whose shaft to the block may meet a
/// changed object's box ([`cull::shaft_meets_boxes`]) and that an occluder does not hide in
/// both epochs.
pub fn differential_lights(
    place: &cull::BlockPlace,
    cull_old: &cull::BatchCull,
    cull_new: &cull::BatchCull,
    boxes: &[[f32; 6]],
    candidates: &[u32],
    list: &mut Vec<u32>,
) {
    list.clear();
    let (spans_old, spans_new) = (cull_old.spans(place), cull_new.spans(place));
    let (mut hit_old, mut hit_new) = (usize::MAX, usize::MAX);
    for &l in candidates {
        let l = l as usize;
        if cull::shaft_meets_boxes(place.min, place.max, cull_new.targets[l], boxes)
            // In the same place in both epochs, a light facing away gives nothing in either.
            && !cull_new.faces_away(l, place)
            && !(cull_old.blocked(l, &spans_old, place, &mut hit_old)
                && cull_new.blocked(l, &spans_new, place, &mut hit_new))
        {
            list.push(l as u32);
        }
    }
}

/// Where accumulation runs.
pub enum Backend {
    /// The kernel's CPU twin on rayon threads.
    Cpu,
    /// The kernel on a wgpu device.
    Gpu(Box<gpu::GpuAccumulator>),
}

impl Backend {
    /// Picks a backend for `--device auto|gpu|cpu` and says why. `auto` takes a hardware GPU
    /// when there is one; on a software adapter (llvmpipe) the CPU twin is faster (see
    /// docs/benchmarks.md), so it stays on the CPU. `gpu` takes any adapter, Vulkan first,
    /// then GL.
    pub fn choose(device: &str) -> Result<(Backend, String), String> {
        let cpu_note = || format!("CPU (rayon, {} threads)", rayon::current_num_threads());
        match device {
            "cpu" => Ok((Backend::Cpu, format!("{}: asked for", cpu_note()))),
            "gpu" => {
                let mut errors = Vec::new();
                for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL] {
                    match gpu::GpuAccumulator::new(backends) {
                        Ok(g) => {
                            let why = format!(
                                "GPU {} ({:?}, {:?}): asked for",
                                g.device.info.name, g.device.info.backend, g.device.info.device_type
                            );
                            return Ok((Backend::Gpu(Box::new(g)), why));
                        }
                        Err(e) => errors.push(e),
                    }
                }
                Err(format!("--device gpu: no usable adapter ({})", errors.join("; ")))
            }
            "auto" => match gpu::GpuAccumulator::new(wgpu::Backends::VULKAN) {
                Ok(g) if g.device.is_hardware() => {
                    let why = format!(
                        "GPU {} ({:?}): a hardware adapter",
                        g.device.info.name, g.device.info.backend
                    );
                    Ok((Backend::Gpu(Box::new(g)), why))
                }
                Ok(g) => Ok((
                    Backend::Cpu,
                    format!(
                        "{}: the only adapter is the software rasterizer {}, slower than the CPU twin",
                        cpu_note(),
                        g.device.info.name
                    ),
                )),
                Err(e) => Ok((Backend::Cpu, format!("{}: no GPU adapter ({e})", cpu_note()))),
            },
            other => Err(format!("--device: '{other}' is not one of auto, cpu, gpu")),
        }
    }

    /// Accumulates a batch with this backend.
    pub fn accumulate(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
    ) -> Result<AccumulateStats, String> {
        match self {
            Backend::Cpu => Ok(accumulate(lightmap, atlas, batch, settings)),
            Backend::Gpu(g) => g.accumulate(lightmap, atlas, batch, settings),
        }
    }

    /// Accumulates a batch, recording the terms of the entries `record` marks
    /// ([`accumulate_recording`]).
    pub fn accumulate_recording(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), String> {
        match self {
            Backend::Cpu => Ok(accumulate_recording(
                lightmap, atlas, batch, settings, record,
            )),
            Backend::Gpu(g) => g.accumulate_recording(lightmap, atlas, batch, settings, record),
        }
    }

    /// Re-powers lights under one epoch ([`accumulate_relit`]), recording the terms of the
    /// new lights `record` marks.
    pub fn accumulate_relit(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        pairs: &[(VirtualLight, VirtualLight)],
        epoch: &Epoch,
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), String> {
        match self {
            Backend::Cpu => Ok(accumulate_relit(
                lightmap, atlas, pairs, epoch, settings, record,
            )),
            Backend::Gpu(g) => g.accumulate_relit(lightmap, atlas, pairs, epoch, settings, record),
        }
    }

    /// Moves lights from one epoch to another by differential re-evaluation
    /// ([`accumulate_differential`]), with what it found of the lights with `priors`; with
    /// `off_moved`, on every texel but the changed objects' ([`differential`]).
    #[allow(clippy::too_many_arguments)] // the twin's arguments and the backend
    pub fn accumulate_differential(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        lights: &[VirtualLight],
        priors: &[Option<&contribution::Contribution>],
        old: &Epoch,
        new: &Epoch,
        settings: &AccumulateSettings,
        off_moved: bool,
    ) -> Result<(DifferentialStats, Vec<contribution::Revisit>), String> {
        match self {
            Backend::Cpu => Ok(differential(
                lightmap, atlas, lights, priors, old, new, settings, off_moved,
            )),
            Backend::Gpu(g) => g.accumulate_differential(
                lightmap, atlas, lights, priors, old, new, settings, off_moved,
            ),
        }
    }
}
