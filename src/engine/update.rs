//! Performing updates: what a node's update subtracts and adds (each light under its own
//! epoch), recorded contributions kept and used, differential re-evaluation of nodes whose
//! lights did not change, and the batches that go to the backend.

use super::*;

impl Engine {
    /// The selected direct node a path of an emitter leaves from.
    pub(super) fn direct_node_of(
        &self,
        emitter: crate::paths::EmitterId,
        path: u32,
    ) -> Option<NodeRef> {
        let tree = self.clusters.direct_tree(emitter)?;
        let mut node = NodeRef::Direct(emitter, tree.leaf_of(path));
        loop {
            if self.clusters.selected().contains(&node) {
                return Some(node);
            }
            node = self.clusters.parent(node)?;
        }
    }

    /// Subtracts what `node` baked (with its epoch) into `batch`.
    pub(super) fn take_out(
        &mut self,
        node: NodeRef,
        batch: &mut Vec<BatchEntry>,
        report: &mut UpdateReport,
    ) {
        self.footprints.lock().unwrap().forget(node);
        self.preview.take(&mut self.lightmap, node);
        if let Some(old) = self.baked.remove(&node) {
            report.lights_subtracted += old.lights.len() as u64;
            for (l, terms) in old.lights.iter().zip(old.terms) {
                self.subtract(l, terms, &old.epoch, batch);
            }
        }
    }

    /// Subtracts a baked light: from its recorded terms where it has them, else by
    /// evaluating it under its epoch in `batch`.
    pub(super) fn subtract(
        &mut self,
        light: &VirtualLight,
        terms: Option<Arc<Contribution>>,
        epoch: &Epoch,
        batch: &mut Vec<BatchEntry>,
    ) {
        match terms {
            Some(terms) => self.step_repower.push(contribution::Repower {
                terms,
                old: Some(kernel::packed_power(light)),
                new: None,
            }),
            None => batch.push(BatchEntry {
                light: light.clone(),
                sign: -1,
                epoch: epoch.clone(),
            }),
        }
    }

    /// The virtual lights the clusters give a node now.
    pub(super) fn current_lights(&self, node: NodeRef) -> Vec<VirtualLight> {
        if let Some(l) = self.lights_cache.lock().unwrap().get(&node) {
            return l.clone();
        }
        let lights: Vec<VirtualLight> = self
            .clusters
            .lights(node, self.epoch.state.as_ref())
            .into_iter()
            .map(|l| l.light)
            .collect();
        self.lights_cache
            .lock()
            .unwrap()
            .insert(node, lights.clone());
        lights
    }

    /// The clusters, to change: what [`Self::current_lights`] remembers goes.
    pub(super) fn clusters_mut(&mut self) -> &mut Clusters {
        self.forget_lights();
        &mut self.clusters
    }

    /// Called before the clusters change.
    pub(super) fn forget_lights(&mut self) {
        self.lights_cache.get_mut().unwrap().clear();
    }

    pub(super) fn put_in_lights(
        &mut self,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        batch: &mut Vec<BatchEntry>,
        report: &mut UpdateReport,
    ) {
        let slots: Vec<usize> = (0..lights.len()).collect();
        self.add_lights(node, &lights, &slots, batch, report);
        let terms = vec![None; lights.len()];
        self.record_baked(node, lights, terms);
    }

    /// Adds the lights at `slots` of `lights` (the node's lights as it will have them)
    /// under the current epoch into `batch`.
    pub(super) fn add_lights(
        &mut self,
        node: NodeRef,
        lights: &[VirtualLight],
        slots: &[usize],
        batch: &mut Vec<BatchEntry>,
        report: &mut UpdateReport,
    ) {
        report.lights_added += slots.len() as u64;
        for &slot in slots {
            batch.push(BatchEntry {
                light: lights[slot].clone(),
                sign: 1,
                epoch: self.epoch.clone(),
            });
            self.step_entering.push((node, slot));
        }
    }

    /// Records that `node` has `lights` in the lightmap under the current epoch, with the
    /// terms known for them so far.
    pub(super) fn record_baked(
        &mut self,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        terms: Vec<Option<Arc<Contribution>>>,
    ) {
        self.footprints.lock().unwrap().baked_as_entering(node);
        // Its update lands in this step: its share of the preview goes with it.
        self.preview.take(&mut self.lightmap, node);
        let flux = lights.iter().map(luminous).sum();
        self.baked.insert(
            node,
            Baked {
                lights,
                epoch: self.epoch.clone(),
                flux,
                terms,
            },
        );
    }

    /// Keeps the terms an evaluation recorded for a node's light, if the node still has
    /// that light in that slot under the current epoch and they fit the budget.
    pub(super) fn keep_terms(
        &mut self,
        slot: (NodeRef, usize),
        light: &VirtualLight,
        pages: contribution::PageTerms,
    ) {
        if self.holds_unrecorded(slot, light) {
            let record = self.contributions.admit(pages);
            self.baked.get_mut(&slot.0).unwrap().terms[slot.1] = record;
        }
    }

    /// Keeps an admitted record for a node's light, on the same terms as [`Self::keep_terms`].
    pub(super) fn keep_record(
        &mut self,
        slot: (NodeRef, usize),
        light: &VirtualLight,
        record: Arc<Contribution>,
    ) {
        if self.holds_unrecorded(slot, light) {
            self.baked.get_mut(&slot.0).unwrap().terms[slot.1] = Some(record);
        }
    }

    /// Whether `node` holds `light` in that slot under the current epoch, without a record.
    pub(super) fn holds_unrecorded(
        &self,
        (node, slot): (NodeRef, usize),
        light: &VirtualLight,
    ) -> bool {
        self.baked.get(&node).is_some_and(|b| {
            b.epoch.same(&self.epoch)
                && b.lights.get(slot) == Some(light)
                && b.terms[slot].is_none()
        })
    }

    /// A validation update: `node` re-baked with its current lights (or only taken out, if
    /// it is not selected any more), as one whole update ([`Engine::rebake`]).
    pub(super) fn revalidate(&mut self, node: NodeRef, report: &mut UpdateReport) {
        self.invalid.remove(&node);
        let mut batch = Vec::new();
        if !self.clusters.selected().contains(&node) {
            self.take_out(node, &mut batch, report);
            self.submit(batch, report);
            return;
        }
        let lights = self.current_lights(node);
        if self.rebake(node, lights, &mut batch, report) {
            self.submit(batch, report);
        } else {
            // Nothing of it changes: its share, if any, goes.
            self.preview.take(&mut self.lightmap, node);
            report.unchanged_skips += 1;
        }
    }

    /// Makes what `node` has in the lightmap its current `lights` under the current epoch,
    /// touching only the lights that changed: a light it still has stays as it is (same
    /// epoch) or moves by differential re-evaluation (older epoch); a light that changed only
    /// its power is re-powered from its recorded contribution (and, under an older epoch,
    /// then moved by differential), or without a record under the same epoch in one
    /// evaluation ([`crate::accumulate::accumulate_relit`]); the others are subtracted (with
    /// their epoch) and added. False when nothing changed.
    pub(super) fn rebake(
        &mut self,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        batch: &mut Vec<BatchEntry>,
        report: &mut UpdateReport,
    ) -> bool {
        let Some(old) = self.baked.get(&node) else {
            self.put_in_lights(node, lights, batch, report);
            return true;
        };
        let same_epoch = old.epoch.same(&self.epoch);
        // Which of the baked lights the node still has (each matched once), then which of the
        // others only changed power. A light that stays under the same epoch keeps its
        // terms; one moved by differential has them carried through it.
        let mut kept = vec![false; old.lights.len()];
        let mut terms: Vec<Option<Arc<Contribution>>> = vec![None; lights.len()];
        let mut entering = Vec::new();
        let mut staying = Vec::new();
        for (slot, l) in lights.iter().enumerate() {
            match (0..old.lights.len()).find(|&i| !kept[i] && old.lights[i] == *l) {
                Some(i) => {
                    kept[i] = true;
                    if same_epoch {
                        terms[slot] = old.terms[i].clone();
                    }
                    staying.push(MovedLight {
                        light: l.clone(),
                        slot: (node, slot),
                        prior: old.terms[i].clone(),
                        adopted: None,
                    });
                }
                _ => entering.push(slot),
            }
        }
        if entering.is_empty() && kept.iter().all(|&k| k) && same_epoch {
            return false;
        }
        let mut relit = Vec::new();
        let mut repower = Vec::new();
        // A light that only changed power is re-powered from its record: under the same
        // epoch that is all; under an older one the record gives its new power under the
        // old geometry, and the differential below moves it to the new geometry. Without
        // a record, under the same epoch old and new come from one evaluation; under an
        // older one it is subtracted and added.
        entering.retain(|&slot| {
            let l = &lights[slot];
            let Some(i) = (0..old.lights.len()).find(|&i| !kept[i] && old.lights[i].same_shape(l))
            else {
                return true;
            };
            let (was, now) = (
                kernel::packed_power(&old.lights[i]),
                kernel::packed_power(l),
            );
            match &old.terms[i] {
                Some(t) if contribution::recordable(now) => {
                    repower.push(contribution::Repower {
                        terms: t.clone(),
                        old: Some(was),
                        new: Some(now),
                    });
                    if same_epoch {
                        terms[slot] = Some(t.clone());
                    } else {
                        // The record holds g and f under the old geometry, whatever the
                        // power: the differential carries it too.
                        staying.push(MovedLight {
                            light: l.clone(),
                            slot: (node, slot),
                            prior: Some(t.clone()),
                            adopted: None,
                        });
                    }
                }
                _ if same_epoch => relit.push((old.lights[i].clone(), l.clone(), slot)),
                _ => return true,
            }
            kept[i] = true;
            false
        });
        let old_epoch = old.epoch.clone();
        let leaving: Vec<(VirtualLight, Option<Arc<Contribution>>)> = old
            .lights
            .iter()
            .zip(&old.terms)
            .zip(&kept)
            .filter(|(_, &k)| !k)
            .map(|((l, t), _)| (l.clone(), t.clone()))
            .collect();
        for (l, t) in leaving {
            self.subtract(&l, t, &old_epoch, batch);
            report.lights_subtracted += 1;
        }
        report.relit_lights += (relit.len() + repower.len()) as u64;
        self.step_repower.extend(repower);
        for (was, now, slot) in relit {
            self.step_relit.push((was, now));
            self.step_relit_slots.push((node, slot));
        }
        if !staying.is_empty() && !same_epoch {
            // A node that only moves to the new epoch, with a share for the same lights:
            // the share stays as its change on the moved texels, which its differential
            // then skips.
            let unchanged = staying.len() == lights.len()
                && self.baked.get(&node).is_some_and(|b| b.lights == lights);
            let adopted = if unchanged {
                let changed = self.changed_since(&old_epoch);
                self.preview.adopt(node, &lights, &changed.changed)
            } else {
                None
            };
            let off_moved = adopted.is_some();
            if let Some(terms) = adopted {
                for (m, t) in staying.iter_mut().zip(terms) {
                    m.adopted = Some(t);
                }
                report.preview_adopted += 1;
            }
            match self
                .step_differential
                .iter_mut()
                .find(|(e, off, _)| e.same(&old_epoch) && *off == off_moved)
            {
                Some((_, _, l)) => l.extend(staying),
                None => self.step_differential.push((old_epoch, off_moved, staying)),
            }
            report.differential_updates += 1;
        }
        self.add_lights(node, &lights, &entering, batch, report);
        self.record_baked(node, lights, terms);
        true
    }

    /// One whole update's lights, for the step's batch.
    pub(super) fn submit(&mut self, batch: Vec<BatchEntry>, report: &mut UpdateReport) {
        self.step_batch.extend(batch);
        report.updates += 1;
    }

    /// Accumulates the step's batch, its re-powered lights and its differential
    /// re-evaluations, and applies what leaves or is re-powered from recorded terms; keeps
    /// the terms the evaluations of current lights record.
    pub(super) fn flush(&mut self, report: &mut UpdateReport) -> Result<(), EngineError> {
        // Applied, then dropped: a light taken out frees its terms here.
        let repower = std::mem::take(&mut self.step_repower);
        report.terms_applied += contribution::apply(&mut self.lightmap, &repower);
        drop(repower);
        let recording = self.contributions.enabled();
        let relit = std::mem::take(&mut self.step_relit);
        let relit_slots = std::mem::take(&mut self.step_relit_slots);
        let record: Vec<bool> = relit
            .iter()
            .map(|(_, l)| recording && contribution::recordable(kernel::packed_power(l)))
            .collect();
        let (stats, recorded) = self.backend.accumulate_relit(
            &mut self.lightmap,
            &self.atlas,
            &relit,
            &self.epoch,
            &self.settings.accumulate,
            &record,
        )?;
        report.texel_light_evaluations += stats.evaluations;
        report.texel_light_culled += stats.culled;
        report.texel_light_unoccluded += stats.unoccluded;
        self.count_by_object(&stats.by_object);
        for (((_, light), slot), (pages, r)) in relit
            .iter()
            .zip(relit_slots)
            .zip(recorded.into_iter().zip(&record))
        {
            if *r {
                self.keep_terms(slot, light, pages);
            }
        }
        for (old, off_moved, moving) in std::mem::take(&mut self.step_differential) {
            let lights: Vec<VirtualLight> = moving.iter().map(|m| m.light.clone()).collect();
            let priors: Vec<Option<&Contribution>> = moving
                .iter()
                .map(|m| m.prior.as_deref().filter(|_| recording))
                .collect();
            let (stats, mut revisits) = self.backend.accumulate_differential(
                &mut self.lightmap,
                &self.atlas,
                &lights,
                &priors,
                &old,
                &self.epoch,
                &self.settings.accumulate,
                off_moved,
            )?;
            // What the preview found on the moved texels goes into the records too.
            for (m, revisit) in moving.iter().zip(revisits.iter_mut()) {
                if let Some(terms) = &m.adopted {
                    revisit.absorb(contribution::Revisit {
                        texels: Vec::new(),
                        terms: terms.clone(),
                    });
                }
            }
            let carrying = priors.iter().any(|p| p.is_some());
            drop(priors);
            report.texel_light_evaluations += stats.done.evaluations;
            report.evaluations_avoided += stats.full_evaluations - stats.done.evaluations;
            self.count_by_object(&stats.done.by_object);
            if carrying {
                let carrier = crate::accumulate::RecordCarrier::new(&self.atlas, &old, &self.epoch);
                let mut carried = Vec::new();
                for (m, revisit) in moving.into_iter().zip(&revisits) {
                    let Some(prior) = m.prior else {
                        continue;
                    };
                    carried.push((m.slot, m.light, carrier.carry(&prior, revisit), prior));
                }
                drop(carrier);
                for (slot, light, pages, prior) in carried {
                    match pages {
                        // Still exactly true: kept as it is.
                        None => self.keep_record(slot, &light, prior),
                        Some(pages) => {
                            // The old record goes first, so that the new one fits its budget.
                            drop(prior);
                            self.keep_terms(slot, &light, pages);
                        }
                    }
                    report.records_carried += 1;
                }
            }
        }
        let batch = std::mem::take(&mut self.step_batch);
        let entering = std::mem::take(&mut self.step_entering);
        if batch.is_empty() {
            return Ok(());
        }
        // The batch's added lights are the step's entering slots, in order.
        let mut slots = entering.into_iter();
        let mut slot_of = vec![None; batch.len()];
        let mut record = vec![false; batch.len()];
        for (i, e) in batch.iter().enumerate() {
            if e.sign > 0 {
                slot_of[i] = slots.next();
                record[i] = recording
                    && slot_of[i].is_some()
                    && contribution::recordable(kernel::packed_power(&e.light));
            }
        }
        debug_assert!(slots.next().is_none(), "one entering slot per added light");
        let (s, recorded) = self.backend.accumulate_recording(
            &mut self.lightmap,
            &self.atlas,
            &batch,
            &self.settings.accumulate,
            &record,
        )?;
        report.texel_light_evaluations += s.evaluations;
        report.texel_light_culled += s.culled;
        report.texel_light_unoccluded += s.unoccluded;
        self.count_by_object(&s.by_object);
        for ((e, slot), (pages, r)) in batch
            .iter()
            .zip(slot_of)
            .zip(recorded.into_iter().zip(record))
        {
            if let (Some(slot), true) = (slot, r) {
                self.keep_terms(slot, &e.light, pages);
            }
        }
        Ok(())
    }

    pub(super) fn count_by_object(&mut self, counts: &[u64]) {
        if self.evaluations_by_object.len() < counts.len() {
            self.evaluations_by_object.resize(counts.len(), 0);
        }
        for (total, n) in self.evaluations_by_object.iter_mut().zip(counts) {
            *total += n;
        }
    }

    /// Whether the current scene's bounds give another octree root cube than the clusters'.
    pub(super) fn root_cube_moved(&self) -> bool {
        let b = self.store.state().bounds();
        root_cube(b.min, b.max) != self.clusters.octree().root()
    }

    pub(super) fn rebuild_clusters(&mut self) -> Result<(), EngineError> {
        let b = self.store.state().bounds();
        let (min, size) = root_cube(b.min, b.max);
        let mut clusters = Clusters::new(
            min,
            size,
            self.store.allocation().energy_per_path,
            self.settings.clusters,
        );
        let adds: Vec<VplDelta> = self.store.vpls().map(VplDelta::Added).collect();
        clusters.apply(&adds)?;
        clusters.sync_emitters(&self.store);
        let left: Vec<NodeRef> = self.baked.keys().copied().collect();
        self.changes.clear();
        self.changes.push_back(SelectionChange::structure(
            left,
            clusters.selected().iter().copied().collect(),
        ));
        self.invalid.clear();
        *self.clusters_mut() = clusters;
        self.balanced = false;
        Ok(())
    }
}
