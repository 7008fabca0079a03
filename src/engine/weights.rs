//! What pending changes weigh on the lightmap: per-tile footprints of nodes (baked,
//! entering, changed, re-powered), the streamed error estimate built from them, and the
//! weights that order updates (invariants 5 and 6, docs/invariants.md).

use super::*;

/// A signed change as footprints and their signs (or power factors): Σ k · footprint.
pub(super) type Terms = Vec<(Footprint, f32)>;

/// The per-sample values of terms.
pub(super) fn dense(terms: &[(Footprint, f32)], len: usize) -> Vec<f32> {
    let mut d = vec![0.0f32; len];
    for (f, k) in terms {
        d.iter_mut().zip(&f.0).for_each(|(d, v)| *d += k * v);
    }
    d
}

impl Engine {
    /// The engine's own estimate of the remaining error.
    pub fn estimate(&self) -> ErrorEstimate {
        let samples = self.tile_errors();
        self.estimate_from(&samples, &self.tiles.per_tile(&samples))
    }

    /// The estimate and the per-tile estimates together, the sample and tile errors computed
    /// once (what a publication needs).
    pub fn estimate_with_tiles(&self) -> (ErrorEstimate, Vec<(TileRef, f32)>) {
        let samples = self.tile_errors();
        let tiles = self.tiles.per_tile(&samples);
        (self.estimate_from(&samples, &tiles), self.tiles_with(tiles))
    }

    /// The estimate from per-sample errors and their per-tile RMS.
    pub(super) fn estimate_from(&self, samples: &[f32], tiles: &[f32]) -> ErrorEstimate {
        let (invalid, pending, total) = self.flux_accounting();
        ErrorEstimate {
            invalid_flux: invalid,
            relative: if total > 0.0 { invalid / total } else { 0.0 },
            pending_updates: pending,
            rms_lux: self.tiles.rms(samples),
            max_tile_lux: tiles.iter().fold(0.0f32, |m, &e| m.max(e)) as f64,
            paths_valid: self.store.is_valid(),
            converged: self.converged(),
        }
    }

    /// Known invalid flux over all flux (the input of Equation 2).
    pub(super) fn estimate_relative(&self) -> f64 {
        let (invalid, _, total) = self.flux_accounting();
        if total > 0.0 {
            invalid / total
        } else {
            0.0
        }
    }

    /// (invalid flux, pending updates, all flux): invalid flux of selected nodes, the flux of
    /// lights baked under an older epoch or by nodes that leave, and of nodes queued to enter
    /// without having baked anything.
    pub(super) fn flux_accounting(&self) -> (f64, usize, f64) {
        // (+ 0.0: an empty float sum is −0.0.)
        let mut invalid: f64 = self.invalid.values().sum::<f64>() + 0.0;
        let mut pending = self.invalid.len() + self.changes.len();
        let leaving: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .flat_map(|c| c.left.iter().copied())
            .collect();
        let entering: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .filter(|c| matches!(c.kind, ChangeKind::Structure))
            .flat_map(|c| c.entered.iter().copied())
            .filter(|n| !self.baked.contains_key(n))
            .collect();
        invalid += entering.iter().map(|&n| self.node_flux(n)).sum::<f64>();
        for (n, b) in &self.baked {
            if leaving.contains(n) || !b.epoch.same(&self.epoch) {
                invalid += b.flux;
                if !leaving.contains(n) && !self.invalid.contains_key(n) {
                    pending += 1;
                }
            }
        }
        let emitted: f64 = self
            .store
            .emitter_ids()
            .filter_map(|id| self.store.emitter(id))
            .map(|e| e.flux)
            .sum();
        let total = emitted + self.clusters.octree().luminous_flux(0);
        (invalid, pending, total)
    }

    /// Luminous flux a node of the forest carries (lm).
    pub(super) fn node_flux(&self, node: NodeRef) -> f64 {
        match node {
            NodeRef::Octree(id) if self.clusters.octree().is_live(id) => {
                self.clusters.octree().luminous_flux(id)
            }
            NodeRef::Direct(e, n) => self
                .clusters
                .direct_tree(e)
                .map_or(0.0, |t| t.luminous_flux(n)),
            _ => 0.0,
        }
    }

    /// The estimated error (lx, luminance) of every tile holding lightmapped texels.
    pub fn tile_estimates(&self) -> Vec<(TileRef, f32)> {
        self.tiles_with(self.tiles.per_tile(&self.tile_errors()))
    }

    /// Per-tile errors with their tiles.
    pub(super) fn tiles_with(&self, errors: Vec<f32>) -> Vec<(TileRef, f32)> {
        self.tiles
            .tiles
            .iter()
            .zip(errors)
            .map(|(t, e)| (t.tile, e))
            .collect()
    }

    /// The samples of a sampling.
    pub(super) fn tiles_of(&self, s: Sampling) -> &Tiles {
        match s {
            Sampling::Order => &self.order_tiles,
            Sampling::Estimate => &self.tiles,
        }
    }

    /// A cached footprint with its error mass, computed (outside the lock) on first use.
    pub(super) fn cached_footprint(
        &self,
        node: NodeRef,
        s: Sampling,
        map: fn(&mut SampledFootprints) -> &mut HashMap<NodeRef, Footprint>,
        compute: impl FnOnce(&Tiles) -> Vec<f32>,
    ) -> Footprint {
        if let Some(f) = map(self.footprints.lock().unwrap().of(s)).get(&node) {
            return f.clone();
        }
        let tiles = self.tiles_of(s);
        let fp = compute(tiles);
        let mass = tiles.mass(&fp);
        let f = Arc::new((fp, mass));
        map(self.footprints.lock().unwrap().of(s)).insert(node, f.clone());
        f
    }

    /// Footprint of what `node` baked (cached until it is re-baked).
    pub(super) fn baked_footprint(&self, node: NodeRef, s: Sampling) -> Option<Footprint> {
        let b = self.baked.get(&node)?;
        Some(self.cached_footprint(
            node,
            s,
            |c| &mut c.baked,
            |t| t.footprint(&b.lights, &self.epoch),
        ))
    }

    /// Footprint of a queued node's current lights.
    pub(super) fn entering_footprint(&self, node: NodeRef, s: Sampling) -> Footprint {
        self.cached_footprint(
            node,
            s,
            |c| &mut c.entering,
            |t| t.footprint(&self.current_lights(node), &self.epoch),
        )
    }

    /// Footprint of what a stale node baked, where geometry changed since its epoch; with
    /// `shown`, less the moved objects' texels where the preview shows its light already
    /// (what its update still changes on screen).
    pub(super) fn changed_footprint(
        &self,
        node: NodeRef,
        shown: bool,
        s: Sampling,
    ) -> Option<Footprint> {
        let b = self.baked.get(&node)?;
        let on_moved = !(shown && self.preview.covers(node));
        let map: fn(&mut SampledFootprints) -> &mut HashMap<NodeRef, Footprint> = if on_moved {
            |c| &mut c.changed
        } else {
            |c| &mut c.changed_shown
        };
        Some(self.cached_footprint(node, s, map, |t| {
            let geometry = self.changed_since(&b.epoch);
            t.changed_footprint(&b.lights, &self.epoch, &geometry, on_moved)
        }))
    }

    /// The geometry changed between an older epoch and the current one (cached per epoch
    /// until the next edit).
    pub(super) fn changed_since(&self, epoch: &Epoch) -> Arc<ChangedGeometry> {
        let id = epoch.state.epoch;
        if let Some(g) = self.footprints.lock().unwrap().geometry.get(&id) {
            return g.clone();
        }
        let g = Arc::new(ChangedGeometry::between(epoch, &self.epoch));
        self.footprints
            .lock()
            .unwrap()
            .geometry
            .insert(id, g.clone());
        g
    }

    /// Per tile, how far the footprint of a node's current lights differs from that of what
    /// it baked, and at least its baked footprint times its invalid share (lx), with its
    /// mass: the light its validation update moves. The invalid share alone would rank a
    /// node that brightens by its old, dim light after the nodes that darken the same
    /// texels; the difference alone misses light that moved within a tile.
    pub(super) fn relight_footprint(&self, node: NodeRef) -> Option<Footprint> {
        let s = Sampling::Order;
        self.baked.get(&node)?;
        let baked = self.baked_footprint(node, s)?;
        if let Some(f) = self.footprints.lock().unwrap().of(s).relight.get(&node) {
            return Some(f.clone());
        }
        let now = self.entering_footprint(node, s);
        // At least the baked light's invalid share: within a tile, light that moved from one
        // place to another cancels in the difference of the tile's means.
        let k = match (self.baked.get(&node), self.invalid.get(&node)) {
            (Some(b), Some(&inv)) if b.flux > 0.0 => (inv / b.flux).min(1.0) as f32,
            _ => 0.0,
        };
        let diff: Vec<f32> = now
            .0
            .iter()
            .zip(&baked.0)
            .map(|(a, b)| (a - b).abs().max(k * b))
            .collect();
        let mass = self.tiles_of(s).mass(&diff);
        let f = Arc::new((diff, mass));
        self.footprints
            .lock()
            .unwrap()
            .of(s)
            .relight
            .insert(node, f.clone());
        Some(f)
    }

    /// The visible weight of a node's pending validation update (lx · texels).
    pub(super) fn validation_weight(&self, node: NodeRef) -> f64 {
        let relit = if self.invalid.contains_key(&node) {
            self.relight_footprint(node).map_or(0.0, |f| f.1)
        } else {
            0.0
        };
        relit + self.stale_footprint(node).map_or(0.0, |f| f.1)
    }

    /// [`Self::changed_footprint`] of a node baked under an older epoch, moved texels
    /// included: what orders its update. Where the preview shows them, its update changes
    /// only the shadows it casts elsewhere, which a tile's few samples rarely meet; the
    /// light it gives the moved objects stands for them (a light that lit the moved object
    /// strongly is the one whose shadow of it moved most).
    pub(super) fn stale_footprint(&self, node: NodeRef) -> Option<Footprint> {
        if self.baked.get(&node)?.epoch.same(&self.epoch) {
            return None;
        }
        self.changed_footprint(node, false, Sampling::Order)
    }

    /// Per-sample error estimate of everything pending ([`estimate`]): the changes whose
    /// sign is known (lights that enter, leave, change power or move with their VPLs; another
    /// approximation of the same VPLs) are summed with their signs, so that a texel that one
    /// update brightens and another darkens counts what is left of both; visibility changes
    /// (a moved object's shadows, of unknown sign) are added as magnitudes.
    pub(super) fn tile_errors(&self) -> Vec<f32> {
        use rayon::prelude::*;
        let mut signed = vec![0.0f32; self.tiles.len()];
        let mut unsigned = vec![0.0f32; self.tiles.len()];
        let add = |err: &mut Vec<f32>, fp: &[f32], k: f32| {
            for (e, f) in err.iter_mut().zip(fp) {
                *e += f * k;
            }
        };
        let queued: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .flat_map(|c| c.left.iter().chain(&c.entered).copied())
            .collect();
        let invalid: Vec<NodeRef> = self
            .invalid
            .keys()
            .filter(|n| !queued.contains(n))
            .copied()
            .collect();
        let stale: Vec<NodeRef> = self
            .baked
            .iter()
            .filter(|(n, b)| !b.epoch.same(&self.epoch) && !queued.contains(n))
            .map(|(&n, _)| n)
            .collect();
        // The footprints in parallel (after an edit, most are not cached yet); the sums in
        // one order, so the estimate does not depend on the threads.
        let changes: Vec<Terms> = self
            .changes
            .par_iter()
            .map(|c| self.change_terms(c, Sampling::Estimate))
            .collect();
        let relit: Vec<Terms> = invalid
            .par_iter()
            .map(|&n| self.relight_terms(n).unwrap_or_default())
            .collect();
        let changed: Vec<Option<Footprint>> = stale
            .par_iter()
            .map(|&n| self.changed_footprint(n, true, Sampling::Estimate))
            .collect();
        for (f, k) in changes.iter().chain(&relit).flatten() {
            add(&mut signed, &f.0, *k);
        }
        for f in changed.iter().flatten() {
            add(&mut unsigned, &f.0, 1.0);
        }
        let k = self.visibility.ratio();
        signed
            .iter()
            .zip(&unsigned)
            .map(|(s, u)| s.abs() + k * u)
            .collect()
    }

    /// Per estimate sample, what a node's validation update changes where its lights
    /// changed: the footprint of its current lights less that of what it baked (lx, signed),
    /// as footprints with signs.
    pub(super) fn relight_terms(&self, node: NodeRef) -> Option<Terms> {
        let baked = self.baked_footprint(node, Sampling::Estimate)?;
        let now = self.entering_footprint(node, Sampling::Estimate);
        Some(vec![(now, 1.0), (baked, -1.0)])
    }

    /// Per sample, what applying one queued change moves (lx, signed): the footprint of what
    /// enters less that of what leaves; for a re-powered node, its baked footprint times
    /// the relative change of its power.
    pub(super) fn signed_change(&self, c: &SelectionChange, s: Sampling) -> Vec<f32> {
        dense(&self.change_terms(c, s), self.tiles_of(s).len())
    }

    /// [`Self::signed_change`] as footprints with signs.
    pub(super) fn change_terms(&self, c: &SelectionChange, s: Sampling) -> Terms {
        let mut terms = Vec::new();
        match c.kind {
            ChangeKind::Refine | ChangeKind::Merge | ChangeKind::Rebalance => {
                for &n in &c.left {
                    if !c.entered.contains(&n) {
                        terms.extend(self.baked_footprint(n, s).map(|f| (f, -1.0)));
                    }
                }
                for &n in &c.entered {
                    if !c.left.contains(&n) && !self.baked.contains_key(&n) {
                        terms.push((self.entering_footprint(n, s), 1.0));
                    }
                }
            }
            ChangeKind::Relit => {
                for &n in &c.left {
                    let Some(b) = self.baked.get(&n) else {
                        continue;
                    };
                    let now: f64 = self.current_lights(n).iter().map(luminous).sum();
                    let k = if b.flux > 0.0 {
                        now / b.flux - 1.0
                    } else {
                        0.0
                    };
                    terms.extend(self.baked_footprint(n, s).map(|f| (f, k as f32)));
                }
            }
            ChangeKind::Structure => {
                for &n in &c.left {
                    terms.extend(self.baked_footprint(n, s).map(|f| (f, -1.0)));
                }
                for &n in &c.entered {
                    if !c.left.contains(&n) {
                        terms.push((self.entering_footprint(n, s), 1.0));
                    }
                }
            }
        }
        terms
    }

    /// The visible weight of the light one change itself moves (lx · texels): what leaves and
    /// enters in a structure change, the power difference of a relit one, and for Refine,
    /// Merge and Rebalance (the same VPLs, another approximation of their light) how far
    /// the entering lights' footprint differs from the leaving ones'.
    pub(super) fn change_weight(&self, c: &SelectionChange) -> f64 {
        match c.kind {
            ChangeKind::Refine | ChangeKind::Merge | ChangeKind::Rebalance => {
                self.approximation_change(c).1
            }
            ChangeKind::Relit => c
                .left
                .iter()
                .filter_map(|&n| {
                    let b = self.baked.get(&n)?;
                    let now: f64 = self.current_lights(n).iter().map(luminous).sum();
                    let k = if b.flux > 0.0 {
                        (now / b.flux - 1.0).abs()
                    } else {
                        1.0
                    };
                    Some(self.baked_footprint(n, Sampling::Order)?.1 * k)
                })
                .sum(),
            ChangeKind::Structure => {
                let left: f64 = c
                    .left
                    .iter()
                    .filter_map(|&n| self.baked_footprint(n, Sampling::Order))
                    .map(|f| f.1)
                    .sum();
                let entered: f64 = c
                    .entered
                    .iter()
                    .filter(|n| !c.left.contains(n) && !self.baked.contains_key(n))
                    .map(|&n| self.entering_footprint(n, Sampling::Order).1)
                    .sum();
                left + entered
            }
        }
    }

    /// Per tile, how far the footprint of what a change of approximation enters differs from
    /// that of what it takes out (lx), and that summed over the tiles' texels (lx · texels).
    /// Near the cells it changes, a finer or coarser cut lights texels differently, and a
    /// fresh bake holds the new cut: that difference is error until the change is applied.
    pub(super) fn approximation_change(&self, c: &SelectionChange) -> (Vec<f32>, f64) {
        let mut diff = self.signed_change(c, Sampling::Order);
        diff.iter_mut().for_each(|d| *d = d.abs());
        let mass = self.order_tiles.mass(&diff);
        (diff, mass)
    }
}
