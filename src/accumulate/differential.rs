//! Differential re-evaluation: moving a baked light from an older epoch to the current one
//! by evaluating again only the texel-light pairs the changed geometry can affect (shaft
//! tests per block), on either backend, carrying recorded contributions along.

use super::shadow_hints::ShadowHints;
use super::*;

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
    let targets: Vec<Vec<ShadowTarget>> =
        lights.iter().map(|l| shadow_targets(l, settings)).collect();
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
            .map_init(
                Default::default,
                |hints: &mut [ShadowHints; 2], (block, kept)| {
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
                        for (k, (epoch, cull, sign)) in
                            [(new, &cull_new, 1i64), (old, &cull_old, -1)]
                                .into_iter()
                                .enumerate()
                        {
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
                                    &mut hints[k],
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
                },
            )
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
pub(super) const DIFFERENTIAL_GROUP: usize = 16;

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
    let (sides_old, sides_new) = (cull_old.block_sides(place), cull_new.block_sides(place));
    let (mut hit_old, mut hit_new) = (usize::MAX, usize::MAX);
    for &l in candidates {
        let l = l as usize;
        if cull::shaft_meets_boxes(place.min, place.max, cull_new.targets[l], boxes)
            // In the same place in both epochs, a light facing away gives nothing in either.
            && !cull_new.faces_away(l, place)
            && !(cull_old.blocked(l, &sides_old, place, &mut hit_old)
                && cull_new.blocked(l, &sides_new, place, &mut hit_new))
        {
            list.push(l as u32);
        }
    }
}
