//! The atlas following the scene (issue 16): an added lightmapped object gets charts, a
//! removed one's are freed ([`crate::atlas::dynamic`]), and everything the engine keeps per
//! texel or per sample follows.
//!
//! Adding needs nothing more for exactness. The new texels start at zero, which is what every
//! baked node put there: their epochs do not hold the object, and a texel whose object an
//! epoch lacks gets no light under it. The edit changed geometry, so every node's update is
//! pending, and each one's differential evaluates the changed object's blocks in the new
//! epoch.
//!
//! Freeing clears the texels at once so the layout depends on the edits alone, not on when
//! updates land (a replay lays it out again texel for texel). For that, nothing may still
//! refer to them: the moved-object preview is taken off (the next step restarts it, as after
//! any geometry edit), records lose their terms there (a term is one texel's alone, so the
//! rest still subtracts and re-powers the light exactly on the texels that stay), and the
//! texels are zeroed. Updates only visit the atlas's blocks, so no later subtraction
//! reaches them.

use super::*;
use crate::atlas::dynamic::Placement;
use crate::scene::{ObjectId, Scene, SceneState};

/// What an edit does to the atlas, planned before anything takes the edit.
pub(super) struct AtlasPlan {
    removed: Vec<ObjectId>,
    placed: Vec<Placement>,
}

impl Engine {
    /// Plans the atlas change from `before` to `after`: the lightmapped objects that left,
    /// and charts for those that came (one edit adds at most one object). An object whose
    /// charts would pass the atlas's texel limit gets none and stays unlit (it still casts
    /// shadows and bounces light), with a warning: the edit was accepted on the scene alone,
    /// and the layout stays a function of the edits.
    pub(super) fn plan_atlas(&self, before: &SceneState, after: &SceneState) -> AtlasPlan {
        let removed = before
            .objects
            .keys()
            .filter(|id| !after.objects.contains_key(id) && self.atlas.holds(**id))
            .copied()
            .collect();
        let added: Vec<ObjectId> = after
            .objects
            .keys()
            .filter(|id| !before.objects.contains_key(id))
            .copied()
            .collect();
        debug_assert!(added.len() <= 1, "one edit adds one object");
        let placed = added
            .into_iter()
            .filter_map(|id| match self.atlas.plan_object(id, after) {
                Ok(p) => Some(p),
                Err(e) => {
                    tracing::warn!("object {} gets no lightmap texels: {e}", id.0);
                    None
                }
            })
            .collect();
        AtlasPlan { removed, placed }
    }

    /// Carries out a plan on the atlas (under the current epoch, whose hierarchy the
    /// validity test of new texels traces) and makes the lightmap, the samples and the
    /// footprints follow it.
    pub(super) fn follow_atlas(&mut self, plan: AtlasPlan) {
        let mut pages = BTreeSet::new();
        if !plan.removed.is_empty() {
            self.preview.clear(&mut self.lightmap);
        }
        for id in plan.removed {
            let texels: Vec<(u32, Vec<u32>)> = self
                .atlas
                .pages
                .iter()
                .enumerate()
                .map(|(p, page)| {
                    let on = page
                        .texels
                        .iter()
                        .enumerate()
                        .filter(|(_, t)| t.is_some_and(|t| t.object == id))
                        .map(|(i, _)| i as u32)
                        .collect();
                    (p as u32, on)
                })
                .filter(|(_, on): &(u32, Vec<u32>)| !on.is_empty())
                .collect();
            // Records lose their terms on the freed texels, which no update visits again:
            // what is left is what an evaluation of the light in its epoch records on the
            // atlas that stays. (Dropping every record that touched the object made a
            // deletion's updates evaluate again what they could read: the cornell box's
            // largest object removed, 3.1 M texel-light evaluations to convergence instead
            // of 0.67 M.)
            let mut freed: Vec<Vec<bool>> = vec![Vec::new(); self.lightmap.pages.len()];
            for (p, on) in &texels {
                let mask = &mut freed[*p as usize];
                mask.resize(self.lightmap.pages[*p as usize].sums.len(), false);
                on.iter().for_each(|&t| mask[t as usize] = true);
            }
            let gone = |p: u32, t: u32| freed[p as usize].get(t as usize) == Some(&true);
            for b in self.baked.values_mut() {
                for record in &mut b.terms {
                    let Some(kept) = record.as_ref().and_then(|c| c.without(gone)) else {
                        continue;
                    };
                    // The old record goes first, so that the smaller one fits its budget.
                    *record = None;
                    *record = self.contributions.admit(kept);
                }
            }
            for (page, on) in &texels {
                self.lightmap.zero_texels(*page, on);
            }
            pages.extend(self.atlas.free_object(id).pages);
        }
        let state = self.epoch.state.clone();
        for p in plan.placed {
            pages.extend(self.atlas.commit(p, &state, Some(&self.epoch.bvh)).pages);
        }
        if pages.is_empty() {
            return;
        }
        let pages: Vec<u32> = pages.into_iter().collect();
        // Pages whose blocks were cut again hold every block: a shard keeps its own.
        if let Some(shard) = self.shard {
            shard.restrict(&mut self.atlas);
        }
        self.lightmap.follow_atlas(&self.atlas, &pages);
        self.tiles = Tiles::new(&self.atlas, estimate::SAMPLE_TARGET);
        self.order_tiles = Tiles::new(&self.atlas, 0);
        *self.footprints.get_mut().unwrap() = FootprintCache::default();
        self.atlas_version += 1;
    }

    /// The scene and layout a server that started on this engine's scene holds after
    /// `edits`: what a bake from scratch of the final scene lays out and traces with, to be
    /// compared bit for bit with the served lightmap (`kiln bake --journal`). The atlas
    /// follows the edits alone and path counts the final emitters alone, so nothing
    /// depends on when the server validated; nothing is accumulated.
    pub fn layout_after(
        mut self,
        edits: &[crate::scene::Edit],
    ) -> Result<(Scene, Layout), crate::scene::EditError> {
        for e in edits {
            self.apply(e)?;
        }
        self.store.validate_all();
        Ok((self.scene.clone(), self.layout()))
    }

    /// Bumped whenever the atlas changes: a publisher compares it to know when to take the
    /// new layout.
    pub fn atlas_version(&self) -> u64 {
        self.atlas_version
    }
}
