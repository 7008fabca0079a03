//! The moved-object preview (issue 21): every stale node's light shown on moved objects'
//! texels at their new place, ahead of the node's own update.
//!
//! When an object moves, each baked node's light on that object's own texels changes at the
//! node's update: the texel is elsewhere now. Node by node, such a texel would pass through
//! states lit by some lights at its old place and others at its new one (dark holes, doubled
//! light). So in the first step after a geometry edit the engine adds, for every node baked
//! under an older geometry, what moving its baked lights to the current geometry changes on
//! those texels ([`crate::accumulate::moved::moved_texel_changes`]), and keeps each node's
//! share. When a node is updated (re-baked, moved by differential, taken out), its share is
//! subtracted in the same step as its update lands, which adds exactly those bits back on
//! the moved texels if its lights stayed. The lightmap therefore always holds
//! Σ baked lights (each under its epoch) + Σ shares of stale nodes; when no node is stale
//! the preview is empty and the lightmap is a fresh bake's, bit for bit.
//!
//! A new geometry edit replaces every share (they lead to the geometry before it). An edit
//! that changes no geometry keeps them. The preview holds at most [`MAX_CHANGES`] texel
//! changes; nodes beyond that (the dimmest) are left to change at their own update.

use crate::accumulate::moved::TexelChange;
use crate::accumulate::Epoch;
use crate::cluster::NodeRef;
use crate::lightmap::Lightmap;
use std::collections::HashMap;

/// Most texel changes held (32 bytes each: 64 MiB).
pub const MAX_CHANGES: usize = 1 << 21;

#[derive(Default)]
pub(super) struct MovedPreview {
    /// The epoch whose geometry the shares lead to (None: nothing shown).
    target: Option<Epoch>,
    shares: HashMap<NodeRef, Vec<TexelChange>>,
    held: usize,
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

    /// Takes every share off the lightmap and starts leading to `target`.
    pub fn restart(&mut self, lightmap: &mut Lightmap, target: &Epoch) {
        for (_, share) in self.shares.drain() {
            lightmap.add_texel_changes(&share, -1);
        }
        self.held = 0;
        self.target = Some(target.clone());
    }

    /// Shows a node's share.
    pub fn show(&mut self, lightmap: &mut Lightmap, node: NodeRef, share: Vec<TexelChange>) {
        lightmap.add_texel_changes(&share, 1);
        self.held += share.len();
        if let Some(old) = self.shares.insert(node, share) {
            lightmap.add_texel_changes(&old, -1);
            self.held -= old.len();
        }
    }

    /// Takes a node's share off the lightmap (its update is landing); whether it had one.
    pub fn take(&mut self, lightmap: &mut Lightmap, node: NodeRef) -> bool {
        match self.shares.remove(&node) {
            Some(share) => {
                lightmap.add_texel_changes(&share, -1);
                self.held -= share.len();
                true
            }
            None => false,
        }
    }

    /// The shown shares summed per texel (what the lightmap holds beyond its baked lights).
    pub fn shown(&self) -> impl Iterator<Item = &TexelChange> {
        self.shares.values().flatten()
    }
}
