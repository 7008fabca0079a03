//! Accumulation: turning virtual lights into light on the lightmap, forwards and backwards
//! (paper Section 4.4, invariants 1 and 2, docs/invariants.md).
//!
//! A batch is a list of (virtual light, sign, epoch). For every valid texel of the atlas the
//! light's irradiance ([`VirtualLight::irradiance`]) at the texel's position and normal *in
//! that epoch* (the object's transform then; texels of objects absent from the epoch get
//! nothing) times its visibility (the share of its irradiance whose shadow rays are open,
//! each ray weighted by its cell of the light's aperture, traced through that epoch's
//! geometry: [`shadow_targets`]) is quantized ([`kernel`]: `floor(E·scale + 0.5)` in f32) and added or subtracted.
//! Subtracting a light with the epoch it was added under therefore removes exactly what it
//! added, whatever happened to the scene since.
//!
//! The CPU backend is the kernel's twin ([`kernel`]): the same f32 arithmetic as
//! `shaders/accumulate.wgsl`, so it is the oracle the device is tested against.

pub mod abi;
mod backend;
pub mod contribution;
pub mod cull;
pub mod device;
mod differential;
mod epoch;
pub mod gpu;
pub mod kernel;
pub mod moved;
pub mod shadow_hints;

pub use backend::{Backend, BackendError};
pub use device::DeviceError;
pub(crate) use differential::differential;
use differential::subtract_recorded_on_moved;
pub use differential::{
    accumulate_differential, differential_lights, differential_lists, ChangedGeometry,
    DifferentialStats, MovedTexels, RecordCarrier,
};
pub use epoch::Epoch;

use crate::atlas::{Atlas, Texel};
use crate::lightmap::Lightmap;
use crate::scene::{ObjectId, SceneState};
use crate::trace::gpu_layout::GpuSceneLayout;
use crate::trace::SceneBvh;
use crate::virtual_light::VirtualLight;
use glam::{Affine3A, Mat3, Vec3};
use rayon::prelude::*;
use std::sync::Arc;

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
    /// Shadow samples per texel and area light in a penumbra (S): the cells of its aperture
    /// ([`shadow_targets`]: a grid_for(S) × grid_for(S) grid, 2 × 2 from S = 4, 4 × 4 from 16,
    /// 8 × 8 from 64, 16 × 16 from 256; clustered lights a quarter of S). Where the light is
    /// fully in view or fully hidden the penumbra detector's rays alone decide. 1–3 is the
    /// paper's one-point visibility (to the light's centre).
    pub shadow_samples: u32,
    /// Trace the penumbra detector's rays first and the cells' only where they disagree
    /// ([`shadow_targets`]). Off, every cell's ray is traced and weighed: what probes refine
    /// to, catching the shadow of an occluder thinner than the detector's spacing.
    pub penumbra_detector: bool,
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
            // From the accuracy sweep (docs/benchmarks.md): the exact penumbra's worst probe
            // falls from 3.2% (S = 4) to 0.7%, and the cornell bake costs what S = 4 did.
            shadow_samples: 16,
            penumbra_detector: true,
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
    /// Texel-light pairs evaluated without a shadow ray: nothing can stand between them
    /// ([`cull::BatchCull::unoccluded`]), so their visibility is 1.
    pub unoccluded: u64,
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

/// Where a light's shadow rays aim, the same for every texel: a point light's position, a
/// sun's direction. An area light with S ≥ 4 gets one ray per cell of a
/// [`grid_for`](crate::virtual_light::grid_for)`(S)` stratification of its aperture
/// ([`VirtualLight::shadow_cells`]), weighted by the cell, aimed at the cell's sample point
/// or, for a clustered light, at its [`ShadowPoints`](crate::virtual_light::ShadowPoints) for
/// that cell (8 × 8 at most). They come after the penumbra detector's rays, and the kernel
/// traces them only where the detector's rays disagree (adaptive shadow sampling: a fully
/// lit or fully shadowed pair pays the detector alone). The detector aims at the aperture's
/// corners and centre ([`VirtualLight::shadow_corners`]), or for a 2 × 2 grid at its own
/// cells' aims. With S < 4, one ray, to its centre.
pub fn shadow_targets(light: &VirtualLight, settings: &AccumulateSettings) -> Vec<ShadowTarget> {
    let samples = settings.shadow_samples;
    let grid = crate::virtual_light::grid_for(samples);
    let (shadow_points, normal) = match light {
        VirtualLight::Point { position, .. } => return vec![ShadowTarget::Point(*position)],
        VirtualLight::Directional { direction, .. } => {
            return vec![ShadowTarget::Direction(-*direction)]
        }
        VirtualLight::Polygon {
            shadow_points,
            normal,
            ..
        }
        | VirtualLight::Disk {
            shadow_points,
            normal,
            ..
        } => (shadow_points, *normal),
    };
    // Aims on the emitter are lifted off it, so the ray may run to it (kernel::SHADOW_T_MAX).
    let lift = |p| crate::trace::offset_ray_origin(p, normal);
    let clustered = !shadow_points.is_empty();
    // Clustered lights (indirect light, smooth and spread over large shapes) take a quarter
    // of the rays, at least a 2 × 2 grid: their penumbrae are wide and weak, and there are
    // many of them, so the full grid there cost more than it bought.
    let grid = if clustered && grid >= 2 {
        crate::virtual_light::grid_for((samples / 4).max(4))
    } else {
        grid
    };
    let fine = (grid >= 2)
        .then(|| weighted_cells(light, grid, lift))
        .flatten();
    let Some(fine) = fine else {
        let centre = if clustered {
            shadow_points.centre
        } else {
            light.centre().map(lift)
        };
        return centre.into_iter().map(ShadowTarget::Point).collect();
    };
    // A grid with no more cells than the detector has corners is its own detector (the
    // kernel traces its rays first and weighs them only where they disagree).
    if !settings.penumbra_detector || fine.len() <= crate::virtual_light::MAX_DETECTOR_CORNERS + 1 {
        return fine;
    }
    let corners: Vec<Vec3> = if clustered {
        shadow_points.corners.clone()
    } else {
        light.shadow_corners().into_iter().map(lift).collect()
    };
    corners
        .into_iter()
        .map(ShadowTarget::Corner)
        .chain(fine)
        .collect()
}

/// The weighted targets of an area light's cells for a grid (see [`shadow_targets`]); None
/// where the grid leaves fewer than two cells or a clustered light kept no points for it.
fn weighted_cells(
    light: &VirtualLight,
    grid: u32,
    lift: impl Fn(Vec3) -> Vec3,
) -> Option<Vec<ShadowTarget>> {
    let (VirtualLight::Polygon { shadow_points, .. } | VirtualLight::Disk { shadow_points, .. }) =
        light
    else {
        return None;
    };
    let (grid, aims) = if shadow_points.is_empty() {
        (grid, None)
    } else {
        let (grid, aims) = shadow_points.level(grid)?;
        (grid, Some(aims))
    };
    let cells = light.shadow_cells(grid);
    if cells.len() < 2 || aims.is_some_and(|a| a.len() != cells.len()) {
        return None;
    }
    Some(
        cells
            .into_iter()
            .enumerate()
            .map(|(k, cell)| ShadowTarget::Weighted {
                aim: aims.map_or_else(|| lift(cell.sample), |a| a[k]),
                cell: Box::new(cell),
            })
            .collect(),
    )
}

/// Where a shadow ray goes.
#[derive(Clone, Debug, PartialEq)]
pub enum ShadowTarget {
    Point(Vec3),
    /// Towards infinity along this direction.
    Direction(Vec3),
    /// A penumbra detector's ray, to a corner or the centre of an area light: where all of
    /// a light's corner rays agree, they decide its visibility alone (1 or 0); where they
    /// disagree its weighted rays decide.
    Corner(Vec3),
    /// At `aim`, the ray for one cell of a stratified aperture: it counts for the cell's
    /// share of the light's irradiance at the receiver.
    Weighted {
        aim: Vec3,
        cell: Box<crate::virtual_light::ShadowCell>,
    },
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
                .map(|&i| shadow_targets(&batch[i].light, settings))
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
            .map_init(shadow_hints::ShadowHints::new, |hints, block| {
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
                    let free = cull.reaching_marked(&place, &mut lights, &mut culled);
                    let n = block.texels.len() as u64;
                    st.culled += culled * n;
                    st.unoccluded += free * n;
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
                            hints,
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
            stats.unoccluded += st.unoccluded;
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
        .map(|(_, l)| shadow_targets(l, settings))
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
        type BlockOut = (
            Vec<[i64; 3]>,
            u64,
            [u64; 2],
            Vec<(usize, contribution::Term)>,
        );
        let per_block: Vec<BlockOut> = blocks
            .par_iter()
            .map_init(shadow_hints::ShadowHints::new, |hints, block| {
                let Some(place) = epoch.block_place(block) else {
                    return (Vec::new(), 0, [0; 2], Vec::new());
                };
                let (mut lights, mut culled) = (Vec::new(), 0);
                let free = cull.reaching_marked(&place, &mut lights, &mut culled);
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
                                hints,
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
                (
                    sums,
                    lights.len() as u64 * n,
                    [culled * n, free * n],
                    block_terms,
                )
            })
            .collect();
        let mut delta = vec![[0i64; 3]; texels.len()];
        for (block, (sums, evaluated, [culled, free], terms)) in blocks.iter().zip(per_block) {
            stats.count(block.object, evaluated);
            stats.culled += culled;
            stats.unoccluded += free;
            for (&i, s) in block.texels.iter().zip(sums) {
                delta[i as usize] = s;
            }
            contribution::gather(&mut recorded, page as u32, terms);
        }
        lightmap.add_page_delta(page, &delta);
    }
    (stats, recorded)
}
