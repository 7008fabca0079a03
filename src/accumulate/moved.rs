//! What moving groups of baked lights from an older epoch to a newer one changes on the
//! texels of the objects that changed between the two (issue 21): the part of a differential
//! re-evaluation ([`super::accumulate_differential`]) that lands on a moved object's own
//! texels, found ahead of it, group by group.
//!
//! On a moved (added, removed, reshaped) object's texels every light changes at once: the
//! texel is elsewhere. Applied node by node, a texel there passes through states where some
//! lights reach it at its old place and others at its new one — a dark hole where the lights
//! that lit the old place leave first, doubled light where those of the new place come
//! first. The engine shows these changes for every node at once instead
//! ([`crate::engine`], the moved-object preview) and takes each node's share back at its own
//! update, which then adds exactly the same bits.

use super::shadow_hints::ShadowHints;
use super::{
    cull, kernel, page_texels, shadow_targets, AccumulateSettings, AccumulateStats, Epoch,
};
use crate::atlas::Atlas;
use crate::virtual_light::VirtualLight;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// One group of [`moved_texel_changes`]: lights as baked, with what each recorded under the
/// older epoch where it did ([`super::contribution`]), and the lights it has now.
pub struct MovedGroup<'a> {
    pub baked: &'a [VirtualLight],
    /// Per baked light (or empty: none recorded).
    pub records: &'a [Option<std::sync::Arc<super::contribution::Contribution>>],
    pub now: &'a [VirtualLight],
    /// Whether to record the terms of each light now on the moved texels in the newer
    /// epoch (or empty: none), what an evaluation there records ([`super::contribution`]).
    pub record_now: &'a [bool],
}

/// What [`moved_texel_changes`] found of one group.
#[derive(Default)]
pub struct MovedShare {
    pub changes: Vec<TexelChange>,
    /// Per light now (or empty where none was recorded), its terms on the moved texels in
    /// the newer epoch.
    pub terms: Vec<super::contribution::PageTerms>,
}

/// A fixed-point change of one texel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TexelChange {
    pub page: u32,
    pub texel: u32,
    pub delta: [i64; 3],
}

/// Per group (its lights as baked under `old`, its lights now), the change that replacing
/// the first under `old` by the second under `new` makes on the texels of the objects
/// `moved` marks (by object id; nonzero changes only, by page and texel): each texel's light
/// from the second in `new` (nothing where the object is absent there) minus its light from
/// the first in `old`, per pair quantized and summed as the kernel does — exactly the bits
/// the group's update (differential re-evaluation, or subtract-and-add) puts there. A baked
/// light with a record is taken off from it instead of evaluated in `old` (the same bits). Culled
/// per block like every accumulation (exact). Also returns the texel-light pairs evaluated and
/// culled.
pub fn moved_texel_changes(
    atlas: &Atlas,
    moved: &[bool],
    groups: &[MovedGroup],
    old: &Epoch,
    new: &Epoch,
    settings: &AccumulateSettings,
    scale: f32,
) -> (Vec<MovedShare>, AccumulateStats) {
    let mut out: Vec<MovedShare> = groups.iter().map(|_| MovedShare::default()).collect();
    let on_moved = |o: crate::scene::ObjectId| moved.get(o.0 as usize).copied().unwrap_or(false);
    let moved: Vec<(usize, usize)> = atlas
        .pages
        .iter()
        .enumerate()
        .flat_map(|(p, page)| {
            page.blocks
                .iter()
                .enumerate()
                .filter(|(_, b)| on_moved(b.object))
                .map(move |(b, _)| (p, b))
        })
        .collect();
    if moved.is_empty()
        || groups
            .iter()
            .all(|g| g.baked.is_empty() && g.now.is_empty())
    {
        return (out, AccumulateStats::default());
    }
    // One packed batch over every group, each group two ranges of it (as baked, as now).
    let lights: Vec<&VirtualLight> = groups
        .iter()
        .flat_map(|g| g.baked.iter().chain(g.now.iter()))
        .collect();
    let targets: Vec<Vec<super::ShadowTarget>> =
        lights.iter().map(|l| shadow_targets(l, settings)).collect();
    let entries: Vec<(&VirtualLight, bool, &[super::ShadowTarget])> = lights
        .iter()
        .zip(&targets)
        .map(|(l, t)| (*l, false, &t[..]))
        .collect();
    let packed = kernel::pack(&entries);
    let mut ranges = Vec::with_capacity(groups.len());
    // Baked lights taken off from their records, by packed index: not evaluated in `old`.
    let mut recorded = vec![false; lights.len()];
    let mut start = 0;
    for g in groups {
        let (a, b) = (start + g.baked.len(), start + g.baked.len() + g.now.len());
        ranges.push([a..b, start..a]);
        for (i, r) in g.records.iter().enumerate().take(g.baked.len()) {
            recorded[start + i] = r.is_some();
        }
        start = b;
    }
    let recorded = &recorded[..];
    // Lights now whose terms in `new` are recorded, by packed index, and their group.
    let mut record = vec![false; lights.len()];
    let mut group_of = vec![0usize; lights.len()];
    for (g, (group, r)) in groups.iter().zip(&ranges).enumerate() {
        for (i, l) in r[0].clone().enumerate() {
            record[l] = group.record_now.get(i).copied().unwrap_or(false);
        }
        group_of[r[1].start..r[0].end].fill(g);
    }
    let (record, group_of) = (&record[..], &group_of[..]);
    let none = cull::Occluders::default();
    let (occ_old, occ_new) = if settings.culling {
        (old.occluders(), new.occluders())
    } else {
        (&none, &none)
    };
    // Each epoch sees only its own side of every group: the lights now in the new epoch,
    // the baked ones not taken off from records in the old. Culled and evaluated there alone.
    let (mut in_new, mut in_old) = (vec![false; lights.len()], vec![false; lights.len()]);
    for r in &ranges {
        r[0].clone().for_each(|l| in_new[l] = true);
        r[1].clone().for_each(|l| in_old[l] = !recorded[l]);
    }
    let candidates = |wanted: &[bool]| -> Vec<u32> {
        (0..lights.len() as u32)
            .filter(|&l| wanted[l as usize])
            .collect()
    };
    let culls = [
        (
            new,
            cull::BatchCull::among(occ_new, &packed, settings.culling, Some(&in_new)),
            false,
            candidates(&in_new),
        ),
        (
            old,
            cull::BatchCull::among(occ_old, &packed, settings.culling, Some(&in_old)),
            true,
            candidates(&in_old),
        ),
    ];
    let pages: Vec<usize> = {
        let mut p: Vec<usize> = moved.iter().map(|m| m.0).collect();
        p.dedup();
        p
    };
    let texels: Vec<Vec<kernel::GpuTexel>> = (0..atlas.pages.len())
        .map(|p| {
            if pages.contains(&p) {
                page_texels(atlas, p)
            } else {
                Vec::new()
            }
        })
        .collect();
    /// A block's changes (group, change), terms recorded (light, texel, g, f), pairs evaluated
    /// and culled.
    type BlockOut = (
        Vec<(usize, TexelChange)>,
        Vec<(usize, super::contribution::Term)>,
        u64,
        u64,
    );
    let per_block: Vec<BlockOut> = moved
        .par_iter()
        // Shadow hints per epoch: texels go back and forth between the two.
        .map_init(Default::default, |hints: &mut [ShadowHints; 2], &(p, b)| {
            let block = &atlas.pages[p].blocks[b];
            let n = block.texels.len();
            // Per epoch, which lights reach the block there.
            let mut reach = [vec![false; lights.len()], vec![false; lights.len()]];
            let mut present = [false; 2];
            let mut list = Vec::new();
            let (mut evaluated, mut culled) = (0u64, 0u64);
            for (k, (epoch, cull, _, candidates)) in culls.iter().enumerate() {
                let Some(place) = epoch.block_place(block) else {
                    continue;
                };
                present[k] = true;
                let mut skipped = 0;
                cull.reaching_among(&place, candidates.iter().copied(), &mut list, &mut skipped);
                culled += skipped * n as u64;
                evaluated += (list.len() * n) as u64;
                for &l in &list {
                    reach[k][l as usize] = true;
                }
            }
            let mut changes = Vec::new();
            let mut recorded_terms = Vec::new();
            let mut found = Vec::new();
            let mut sums = [Vec::new(), Vec::new()];
            for &i in &block.texels {
                let texel = &texels[p][i as usize];
                for (k, (epoch, _, subtract, _)) in culls.iter().enumerate() {
                    if !present[k] {
                        sums[k].clear();
                        sums[k].resize(ranges.len(), [0; 3]);
                        continue;
                    }
                    let (reach, subtract) = (&reach[k], *subtract);
                    let sets = ranges
                        .iter()
                        .map(|r| r[k].clone().filter(move |&l| reach[l]));
                    let marks = if subtract { &[][..] } else { record };
                    kernel::texel_sums_of(
                        texel,
                        &packed,
                        sets,
                        &epoch.layout,
                        scale,
                        marks,
                        &mut sums[k],
                        &mut found,
                        &mut hints[k],
                    );
                    recorded_terms.extend(
                        found
                            .drain(..)
                            .map(|(l, g, f)| (l, super::contribution::Term { texel: i, g, f })),
                    );
                }
                for (g, (now, before)) in sums[0].iter().zip(&sums[1]).enumerate() {
                    let delta = [0, 1, 2].map(|c| now[c].wrapping_sub(before[c]));
                    if delta != [0; 3] {
                        changes.push((
                            g,
                            TexelChange {
                                page: p as u32,
                                texel: i,
                                delta,
                            },
                        ));
                    }
                }
            }
            (changes, recorded_terms, evaluated, culled)
        })
        .collect();
    let mut stats = AccumulateStats::default();
    for (g, group) in groups.iter().enumerate() {
        if group.record_now.iter().any(|r| *r) {
            out[g].terms = vec![Vec::new(); group.now.len()];
        }
    }
    for (&(p, b), (changes, terms, evaluated, culled)) in moved.iter().zip(per_block) {
        stats.count(atlas.pages[p].blocks[b].object, evaluated);
        stats.culled += culled;
        for (g, c) in changes {
            out[g].changes.push(c);
        }
        for (l, term) in terms {
            let g = group_of[l];
            let pages = &mut out[g].terms[l - ranges[g][0].start];
            match pages.last_mut() {
                Some((page, v)) if *page == p as u32 => v.push(term),
                _ => pages.push((p as u32, vec![term])),
            }
        }
    }
    // Recorded baked lights come off the moved texels from their terms. Which texels of
    // the pages read are on moved objects, looked up once (a record holds every texel the
    // light reached on a page, most of them elsewhere).
    let moved_texels: Vec<(usize, Vec<bool>)> = pages
        .iter()
        .map(|&p| {
            let texels = &atlas.pages[p].texels;
            (
                p,
                texels
                    .iter()
                    .map(|t| t.as_ref().is_some_and(|x| on_moved(x.object)))
                    .collect(),
            )
        })
        .collect();
    let moved_on = |page: u32| {
        moved_texels
            .iter()
            .find(|m| m.0 == page as usize)
            .map(|m| &m.1[..])
    };
    out.par_iter_mut().enumerate().for_each(|(g, out)| {
        let group = &groups[g];
        let first = ranges[g][1].start;
        let mut from_records: BTreeMap<(u32, u32), [i64; 3]> = BTreeMap::new();
        for (i, record) in group.records.iter().enumerate().take(group.baked.len()) {
            let Some(record) = record else {
                continue;
            };
            let c = packed.lights[first + i].c;
            for (page, terms) in record.pages() {
                let Some(on_moved) = moved_on(*page) else {
                    continue;
                };
                for t in terms {
                    if !on_moved[t.texel as usize] {
                        continue;
                    }
                    let q = kernel::quantized_term(c, t.g, t.f, scale);
                    let d = from_records.entry((*page, t.texel)).or_default();
                    for k in 0..3 {
                        d[k] = d[k].wrapping_sub(q[k]);
                    }
                }
            }
        }
        if from_records.is_empty() {
            return;
        }
        for c in &out.changes {
            let d = from_records.entry((c.page, c.texel)).or_default();
            for (d, c) in d.iter_mut().zip(c.delta) {
                *d = d.wrapping_add(c);
            }
        }
        out.changes = from_records
            .into_iter()
            .filter(|(_, d)| *d != [0; 3])
            .map(|((page, texel), delta)| TexelChange { page, texel, delta })
            .collect();
    });
    (out, stats)
}
