//! The moved-object preview (issue 21): what every pending node update will put on moved
//! objects' own texels, shown at once, ahead of the updates.
//!
//! When an object moves, each node's light on that object's own texels changes at the
//! node's update: the texel is elsewhere now. Node by node, such a texel would pass through
//! states lit by some lights at its old place and others at its new one (dark holes, doubled
//! light). So in the first step after a geometry edit the engine adds, for every node with
//! an update pending, its *share*: what replacing what it baked (under its epoch) by its
//! current lights (under the current epoch) changes on those texels
//! ([`crate::accumulate::moved::moved_texel_changes`]). When a node's update lands
//! (re-baked, moved by differential, taken out), its share is subtracted in the same step,
//! and the update adds exactly those bits there if its lights are the ones the share was
//! computed for. Or the update *adopts* the share ([`MovedPreview::adopt`]): a node that only
//! moves its lights to the new epoch keeps its share as its change on the moved texels, and
//! its differential skips them. The lightmap therefore always holds Σ baked lights (each
//! under its epoch) + Σ shares; when no update is pending the preview is empty and the
//! lightmap is a fresh bake's, bit for bit.
//!
//! A new geometry edit replaces every share (they lead to the geometry before it). An edit
//! that changes no geometry keeps them. The preview holds at most [`MAX_CHANGES`] texel
//! changes; nodes beyond that (the dimmest) are left to change at their own update.

use super::UpdateReport;
use crate::accumulate::contribution::PageTerms;
use crate::accumulate::moved::{MovedShare, TexelChange};
use crate::accumulate::Epoch;
use crate::cluster::NodeRef;
use crate::lightmap::Lightmap;
use crate::virtual_light::VirtualLight;
use std::collections::BTreeSet;
use std::collections::HashMap;

/// One node's share.
struct Share {
    changes: Vec<TexelChange>,
    /// The lights it was computed for (the node's lights now), and their terms on the moved
    /// texels in the current epoch where recorded.
    lights: Vec<VirtualLight>,
    terms: Vec<PageTerms>,
}

/// Most texel changes held (32 bytes each: 64 MiB).
pub const MAX_CHANGES: usize = 1 << 21;

#[derive(Default)]
pub(super) struct MovedPreview {
    /// The epoch whose geometry the shares lead to (None: nothing shown).
    target: Option<Epoch>,
    /// The objects whose texels the shares cover (by id, no trailing `false`).
    moved: Vec<bool>,
    shares: HashMap<NodeRef, Share>,
}

/// `changed` without its trailing `false` entries.
fn trimmed(changed: &[bool]) -> &[bool] {
    let n = changed.iter().rposition(|c| *c).map_or(0, |i| i + 1);
    &changed[..n]
}

impl MovedPreview {
    /// Whether the shares lead to `epoch`'s geometry.
    pub fn leads_to(&self, epoch: &Epoch) -> bool {
        self.target.as_ref().is_some_and(|t| t.same_geometry(epoch))
    }

    /// Whether `node`'s light on the moved texels is shown through a share.
    pub fn covers(&self, node: NodeRef) -> bool {
        self.shares.contains_key(&node)
    }

    pub fn is_empty(&self) -> bool {
        self.shares.is_empty()
    }

    /// Takes every share off the lightmap and shows nothing until the next restart.
    pub fn clear(&mut self, lightmap: &mut Lightmap) {
        for (_, share) in self.shares.drain() {
            lightmap.add_texel_changes(&share.changes, -1);
        }
        self.target = None;
        self.moved.clear();
    }

    /// Takes every share off the lightmap and starts leading to `target`.
    pub fn restart(&mut self, lightmap: &mut Lightmap, target: &Epoch) {
        for (_, share) in self.shares.drain() {
            lightmap.add_texel_changes(&share.changes, -1);
        }
        self.target = Some(target.clone());
        self.moved.clear();
    }

    /// The objects whose texels the shares to come cover.
    pub fn cover(&mut self, moved: &[bool]) {
        self.moved = trimmed(moved).to_vec();
    }

    /// Shows a node's share, computed for its lights `lights`.
    pub fn show(
        &mut self,
        lightmap: &mut Lightmap,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        share: MovedShare,
    ) {
        lightmap.add_texel_changes(&share.changes, 1);
        let share = Share {
            changes: share.changes,
            lights,
            terms: share.terms,
        };
        if let Some(old) = self.shares.insert(node, share) {
            lightmap.add_texel_changes(&old.changes, -1);
        }
    }

    /// Takes a node's share off the lightmap (its update is landing); whether it had one.
    pub fn take(&mut self, lightmap: &mut Lightmap, node: NodeRef) -> bool {
        match self.shares.remove(&node) {
            Some(share) => {
                lightmap.add_texel_changes(&share.changes, -1);
                true
            }
            None => false,
        }
    }

    /// Where `node`'s update moves `lights` (its lights as baked and now) over exactly the
    /// objects `changed` marks and its share was computed for those lights, the share stays
    /// in the lightmap as that update's part on the moved texels: it is forgotten here, and
    /// its terms there are returned (per light, empty where not recorded) for the update to
    /// carry into the records. None where it does not fit (the share stays, to be taken).
    pub fn adopt(
        &mut self,
        node: NodeRef,
        lights: &[VirtualLight],
        changed: &[bool],
    ) -> Option<Vec<PageTerms>> {
        let share = self.shares.get(&node)?;
        if share.lights != lights || trimmed(changed) != &self.moved[..] {
            return None;
        }
        let share = self.shares.remove(&node)?;
        let mut terms = share.terms;
        terms.resize(lights.len(), Vec::new());
        Some(terms)
    }

    /// The shown shares summed per texel (what the lightmap holds beyond its baked lights).
    pub fn shown(&self) -> impl Iterator<Item = &TexelChange> {
        self.shares.values().flat_map(|s| &s.changes)
    }
}

impl super::Engine {
    /// After a geometry edit, shows in one step what every pending node update will put on
    /// the moved objects' texels ([`preview`]): there, each selected node's current lights
    /// (the paths validated so far) under the current epoch instead of what it baked, and
    /// nothing of the nodes that are not selected any more. The brightest nodes first, while
    /// the preview's budget lasts.
    pub(super) fn refresh_preview(&mut self, report: &mut UpdateReport) {
        if self.preview.leads_to(&self.epoch) {
            return;
        }
        self.preview.restart(&mut self.lightmap, &self.epoch);
        for c in self.footprints.lock().unwrap().both() {
            c.changed_shown.clear();
        }
        // The objects that moved since the oldest stale node's epoch.
        let mut moved: Vec<bool> = Vec::new();
        let mut seen: Vec<&Epoch> = Vec::new();
        for b in self.baked.values() {
            if b.epoch.same(&self.epoch) || seen.iter().any(|e| e.same(&b.epoch)) {
                continue;
            }
            seen.push(&b.epoch);
            let g = self.changed_since(&b.epoch);
            if moved.len() < g.changed.len() {
                moved.resize(g.changed.len(), false);
            }
            moved.iter_mut().zip(&g.changed).for_each(|(m, c)| *m |= c);
        }
        drop(seen);
        self.preview.cover(&moved);
        let texels: usize = self
            .atlas
            .pages
            .iter()
            .flat_map(|p| &p.blocks)
            .filter(|k| moved.get(k.object.0 as usize).copied().unwrap_or(false))
            .map(|k| k.texels.len())
            .sum();
        if texels == 0 {
            return;
        }
        // Every node with an update pending: baked under an older epoch, known invalid, not
        // selected any more, or selected and not baked yet; brightest first.
        let selected = self.clusters.selected().clone();
        let mut pending: Vec<(NodeRef, f64)> = self
            .baked
            .iter()
            .filter(|(n, b)| {
                !b.epoch.same(&self.epoch) || self.invalid.contains_key(n) || !selected.contains(n)
            })
            .map(|(&n, b)| (n, b.flux))
            .collect();
        pending.extend(
            selected
                .iter()
                .filter(|n| !self.baked.contains_key(n))
                .map(|&n| (n, self.node_flux(n))),
        );
        pending.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        // At most one change per moved texel and node.
        pending.truncate(MAX_CHANGES / texels);
        let queued: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .flat_map(|c| c.left.iter().chain(&c.entered).copied())
            .collect();
        // By the epoch their baked lights are under (the current one for those not baked).
        let mut by_epoch: Vec<(Epoch, Vec<NodeRef>)> = Vec::new();
        for (n, _) in pending {
            let epoch = self.baked.get(&n).map_or(&self.epoch, |b| &b.epoch);
            match by_epoch.iter_mut().find(|g| g.0.same(epoch)) {
                Some(g) => g.1.push(n),
                None => by_epoch.push((epoch.clone(), vec![n])),
            }
        }
        for (old, nodes) in by_epoch {
            // A node whose lights nothing changed (not invalid, in no queued change) keeps
            // its baked ones: no need to fit them again. Were they to differ, its share would
            // still go exactly with its update.
            let now: Vec<Vec<VirtualLight>> = nodes
                .iter()
                .map(|n| match self.baked.get(n) {
                    _ if !selected.contains(n) => Vec::new(),
                    Some(b) if !self.invalid.contains_key(n) && !queued.contains(n) => {
                        b.lights.clone()
                    }
                    _ => self.current_lights(*n),
                })
                .collect();
            // Where a node keeps its lights, its update may keep its share (`adopt`): the
            // terms of its recorded lights there are recorded for their records.
            let recording = self.contributions.enabled();
            let record_now: Vec<Vec<bool>> = nodes
                .iter()
                .zip(&now)
                .map(|(n, now)| match self.baked.get(n) {
                    Some(b) if recording && b.lights == *now => {
                        b.terms.iter().map(|t| t.is_some()).collect()
                    }
                    _ => Vec::new(),
                })
                .collect();
            let groups: Vec<crate::accumulate::moved::MovedGroup> = nodes
                .iter()
                .zip(&now)
                .zip(&record_now)
                .map(|((n, now), record_now)| {
                    let b = self.baked.get(n);
                    crate::accumulate::moved::MovedGroup {
                        baked: b.map_or(&[][..], |b| &b.lights[..]),
                        records: b.map_or(&[][..], |b| &b.terms[..]),
                        now: &now[..],
                        record_now: &record_now[..],
                    }
                })
                .collect();
            let (shares, stats) = crate::accumulate::moved::moved_texel_changes(
                &self.atlas,
                &moved,
                &groups,
                &old,
                &self.epoch,
                &self.settings.accumulate,
                self.lightmap.scale,
            );
            drop(groups);
            report.preview_nodes += nodes.len() as u64;
            report.preview_evaluations += stats.evaluations;
            report.texel_light_evaluations += stats.evaluations;
            report.texel_light_culled += stats.culled;
            self.count_by_object(&stats.by_object);
            for ((n, share), lights) in nodes.into_iter().zip(shares).zip(now) {
                self.preview.show(&mut self.lightmap, n, lights, share);
            }
        }
    }

    /// What the lightmap holds beyond the accumulation of [`Engine::baked_lights`], each
    /// under its epoch: stale nodes' light on moved objects' texels shown ahead of their
    /// updates ([`preview`]). Empty when converged.
    pub fn previewed(&self) -> impl Iterator<Item = &crate::accumulate::moved::TexelChange> {
        self.preview.shown()
    }
}
