//! The incremental update engine (paper Section 4): one owner of scene, paths, clusters,
//! baked virtual lights and lightmap, driven by `apply(edit)` and `step(budget)`.
//!
//! State kept: every baked node's virtual lights together with the epoch they were added
//! under. A step validates a slice of paths, feeds the VPL deltas to the clusters, follows
//! the selection (structure changes and Refine/Merge), and then performs whole updates, each
//! one batch, so the lightmap only ever holds whole updates:
//! - a *selection update* applies one selection change: it subtracts what the nodes that
//!   left had baked (each with its own epoch) and adds the lights of the nodes that entered
//!   (a Refine's parent and children in the same batch: never missing or doubled light);
//! - a *validation update* re-bakes one node: subtract its baked lights, add its current
//!   ones with the current epoch — nodes with known invalid flux first, then nodes baked
//!   under an older epoch.
//!
//! The two kinds are interleaved by the paper's Equation 2: the share of validation updates
//! is max(0.5, (Φ_inv/Φ)^(log 0.5 / log t)) with t = 0.1, from all validation at large
//! invalid flux down to 50:50 below 10% of the flux. `converged()` holds
//! when the paths are valid, the selection is balanced, and every selected node is baked
//! with its current lights under the current epoch — the lightmap is then exactly the sum of
//! the current selection's lights in the current scene.
//!
//! A node whose lights did not change is moved to a new epoch by differential
//! re-evaluation ([`crate::accumulate::accumulate_differential`], CPU backend).
//!
//! Not built yet (issue 6 continues): differential re-evaluation on the device, per-tile and
//! RMS error estimates, the convergence benchmark.

use crate::accumulate::{AccumulateSettings, Backend, BatchEntry, Epoch};
use crate::atlas::Atlas;
use crate::bake::BakeSettings;
use crate::cluster::{octree::root_cube, Clusters, NodeRef, SelectionChange};
use crate::lightmap::{scale_for_flux, Lightmap};
use crate::paths::{PathStore, VplDelta};
use crate::scene::{Edit, EditError, EpochId, Scene};
use crate::trace::SceneBvh;
use crate::virtual_light::VirtualLight;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// The share of validation updates (Equation 2, t = 0.1) at relative invalid flux `r`.
pub fn validation_share(r: f64) -> f64 {
    let t: f64 = 0.1;
    r.clamp(0.0, 1.0).powf(0.5f64.ln() / t.ln()).max(0.5)
}

/// What a node has in the lightmap.
struct Baked {
    lights: Vec<VirtualLight>,
    epoch: Epoch,
}

/// Work done by one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateReport {
    pub paths_walked: u64,
    pub rays: u64,
    pub vpl_deltas: u64,
    pub selection_changes: u64,
    /// Whole updates (one node each) performed.
    pub updates: u64,
    pub lights_subtracted: u64,
    pub lights_added: u64,
    pub texel_light_evaluations: u64,
    /// Validation updates done by differential re-evaluation, and the texel-light
    /// evaluations a full subtract-and-add would have done instead.
    pub differential_updates: u64,
    pub evaluations_avoided: u64,
    /// Invalid-marked nodes whose lights turned out unchanged under the current epoch:
    /// nothing to do.
    pub unchanged_skips: u64,
    pub converged: bool,
}

/// How far the lightmap is from converged, as the engine knows it.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ErrorEstimate {
    /// Luminous flux known to be wrong in the lightmap (lm): invalid flux of selected nodes,
    /// plus the flux of lights baked under an older epoch or by nodes that left.
    pub invalid_flux: f64,
    /// That flux over all flux in the system (emitters and VPLs).
    pub relative: f64,
    /// Node updates still queued.
    pub pending_updates: usize,
    pub paths_valid: bool,
    pub converged: bool,
}

/// How much one step may do.
#[derive(Clone, Copy, Debug)]
pub struct StepBudget {
    /// Paths validated.
    pub paths: usize,
    /// Refine/Merge operations.
    pub balance_operations: usize,
    /// Node updates.
    pub updates: usize,
}

impl Default for StepBudget {
    fn default() -> Self {
        StepBudget {
            paths: 1 << 16,
            balance_operations: 256,
            updates: 64,
        }
    }
}

/// The engine.
pub struct Engine {
    settings: BakeSettings,
    backend: Backend,
    scene: Scene,
    atlas: Atlas,
    store: PathStore,
    clusters: Clusters,
    lightmap: Lightmap,
    epoch: Epoch,
    baked: BTreeMap<NodeRef, Baked>,
    /// Selected nodes whose lights changed, with the invalid luminous flux known for them.
    invalid: BTreeMap<NodeRef, f64>,
    /// Selection changes not yet applied to the lightmap, in order.
    changes: std::collections::VecDeque<SelectionChange>,
    balanced: bool,
}

impl Engine {
    /// An engine on `scene` with nothing baked yet; `step` until `converged` bakes it.
    pub fn new(scene: Scene, settings: BakeSettings, backend: Backend) -> Result<Engine, String> {
        let state = scene.current().clone();
        let bvh = Arc::new(SceneBvh::build(&state, None));
        let atlas = Atlas::build(&state, &settings.atlas, Some(&bvh))?;
        let store = PathStore::trace(state.clone(), bvh.clone(), settings.paths);
        let clusters =
            Clusters::from_store(&store, settings.clusters).map_err(|e| e.to_string())?;
        let total: f64 = store
            .emitter_ids()
            .filter_map(|id| store.emitter(id))
            .map(|e| e.flux)
            .sum();
        let lightmap = Lightmap::new(&atlas, scale_for_flux(total));
        let epoch = Epoch::new(state, bvh);
        let initial =
            SelectionChange::structure(vec![], clusters.selected().iter().copied().collect());
        Ok(Engine {
            settings,
            backend,
            scene,
            atlas,
            store,
            clusters,
            lightmap,
            epoch,
            baked: BTreeMap::new(),
            invalid: BTreeMap::new(),
            changes: [initial].into(),
            balanced: false,
        })
    }

    pub fn lightmap(&self) -> &Lightmap {
        &self.lightmap
    }

    pub fn atlas(&self) -> &Atlas {
        &self.atlas
    }

    pub fn clusters(&self) -> &Clusters {
        &self.clusters
    }

    pub fn store(&self) -> &PathStore {
        &self.store
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn epoch(&self) -> EpochId {
        self.epoch.state.epoch
    }

    pub fn accumulate_settings(&self) -> &AccumulateSettings {
        &self.settings.accumulate
    }

    /// Every light in the lightmap with the epoch it was added under (for checks: the
    /// lightmap is exactly these accumulated).
    pub fn baked_lights(&self) -> Vec<BatchEntry> {
        self.baked
            .values()
            .flat_map(|b| {
                b.lights.iter().map(|l| BatchEntry {
                    light: l.clone(),
                    sign: 1,
                    epoch: b.epoch.clone(),
                })
            })
            .collect()
    }

    /// Applies an edit (validated; a rejected edit changes nothing) and queues what it
    /// implies. Returns the new epoch.
    pub fn apply(&mut self, edit: &Edit) -> Result<EpochId, EditError> {
        let state = self.scene.apply(edit)?;
        self.store.update_scene(state.clone());
        self.epoch = Epoch::new(state, self.store.bvh().clone());
        self.balanced = false;
        Ok(self.epoch())
    }

    /// Whether the lightmap is exactly the current selection's lights in the current scene.
    pub fn converged(&self) -> bool {
        self.store.is_valid()
            && self.balanced
            && self.invalid.is_empty()
            && self.changes.is_empty()
            && self.baked.values().all(|b| b.epoch.same(&self.epoch))
            && self
                .clusters
                .selected()
                .iter()
                .all(|n| self.baked.contains_key(n))
    }

    /// The engine's own estimate of the remaining error.
    pub fn estimate(&self) -> ErrorEstimate {
        let lum = |ls: &[VirtualLight]| -> f64 {
            ls.iter()
                .map(|l| crate::paths::emitter::luminance(l.flux()) as f64)
                .sum()
        };
        // (+ 0.0: an empty float sum is −0.0.)
        let mut invalid: f64 = self.invalid.values().sum::<f64>() + 0.0;
        let mut pending = self.invalid.len() + self.changes.len();
        let leaving: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .flat_map(|c| c.left.iter().copied())
            .collect();
        for (n, b) in &self.baked {
            if leaving.contains(n) || !b.epoch.same(&self.epoch) {
                invalid += lum(&b.lights);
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
        ErrorEstimate {
            invalid_flux: invalid,
            relative: if total > 0.0 { invalid / total } else { 0.0 },
            pending_updates: pending,
            paths_valid: self.store.is_valid(),
            converged: self.converged(),
        }
    }

    fn follow(&mut self, changes: Vec<SelectionChange>) -> u64 {
        let n = changes.len() as u64;
        self.changes.extend(changes);
        n
    }

    fn mark(&mut self, node: Option<NodeRef>, flux: f64) {
        if let Some(n) = node {
            *self.invalid.entry(n).or_default() += flux.abs();
        }
    }

    /// One step: a slice of path validation, the clusters and selection following it, a few
    /// balancing operations, and whole node updates.
    pub fn step(&mut self, budget: StepBudget) -> Result<UpdateReport, String> {
        let mut report = UpdateReport::default();
        if !self.store.is_valid() {
            let r = self.store.validate(budget.paths);
            report.paths_walked = r.counters.paths_walked;
            report.rays = r.counters.rays();
            report.vpl_deltas = r.deltas.len() as u64;
            let changes = match self.clusters.apply(&r.deltas) {
                Ok(c) => c,
                Err(_) => {
                    // A VPL left the root cube: rebuild the clusters over the new scene.
                    self.rebuild_clusters()?;
                    Vec::new()
                }
            };
            report.selection_changes += self.follow(changes);
            for d in &r.deltas {
                let (v, flux) = match d {
                    VplDelta::Added(v) | VplDelta::Removed(v) => (v, v.flux),
                    VplDelta::Changed { new, old } => (new, new.flux - old.flux),
                };
                let node = self.clusters.selected_octree_node_at(v.position);
                self.mark(node, crate::paths::emitter::luminance(flux) as f64);
            }
            for a in &r.absolute {
                let node = match a.origin_bounce {
                    Some(_) => self.clusters.selected_octree_node_at(a.position),
                    None => self.direct_node_of(a.emitter, a.path),
                };
                self.mark(node, a.energy);
            }
            if r.complete {
                let changes = self.clusters.sync_emitters(&self.store);
                report.selection_changes += self.follow(changes);
                let ids: Vec<_> = self.store.emitter_ids().collect();
                self.clusters.refresh_direct_stats(&self.store, &ids);
            }
        }
        if self.store.is_valid() && !self.balanced {
            let b = self.clusters.balance(budget.balance_operations);
            report.selection_changes += self.follow(b.changes);
            self.balanced = b.balanced;
        }
        // Validation updates: the most invalid flux, then stale epochs.
        let mut by_flux: Vec<(NodeRef, f64)> = self.invalid.iter().map(|(&n, &f)| (n, f)).collect();
        by_flux.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        // Nodes a queued selection change will take out or put in are left to it: re-baking
        // one alone would leave its replacement missing until the change lands.
        let queued: BTreeSet<NodeRef> = self
            .changes
            .iter()
            .flat_map(|c| c.left.iter().chain(&c.entered).copied())
            .collect();
        let mut validation: Vec<NodeRef> = by_flux
            .into_iter()
            .map(|(n, _)| n)
            .filter(|n| !queued.contains(n))
            .collect();
        validation.extend(
            self.baked
                .iter()
                .filter(|(n, b)| {
                    !b.epoch.same(&self.epoch)
                        && !self.invalid.contains_key(n)
                        && !queued.contains(n)
                })
                .map(|(&n, _)| n),
        );
        let share = validation_share(self.estimate().relative);
        let mut validation = validation.into_iter();
        let (mut done_validation, mut done_selection) = (0usize, 0usize);
        for _ in 0..budget.updates {
            let total = done_validation + done_selection + 1;
            let want_validation = (done_validation as f64) < share * total as f64;
            let mut took = false;
            if want_validation || self.changes.is_empty() {
                if let Some(node) = validation.next() {
                    self.revalidate(node, &mut report)?;
                    done_validation += 1;
                    took = true;
                }
            }
            if !took {
                let Some(change) = self.changes.pop_front() else {
                    break;
                };
                self.apply_change(change, &mut report)?;
                done_selection += 1;
            }
        }
        report.converged = self.converged();
        Ok(report)
    }

    /// The selected direct node a path of an emitter leaves from.
    fn direct_node_of(&self, emitter: crate::paths::EmitterId, path: u32) -> Option<NodeRef> {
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
    fn take_out(&mut self, node: NodeRef, batch: &mut Vec<BatchEntry>, report: &mut UpdateReport) {
        if let Some(old) = self.baked.remove(&node) {
            report.lights_subtracted += old.lights.len() as u64;
            batch.extend(old.lights.iter().map(|l| BatchEntry {
                light: l.clone(),
                sign: -1,
                epoch: old.epoch.clone(),
            }));
        }
    }

    /// Adds `node`'s current lights under the current epoch into `batch` and records them.
    fn put_in(&mut self, node: NodeRef, batch: &mut Vec<BatchEntry>, report: &mut UpdateReport) {
        let lights = self.current_lights(node);
        self.put_in_lights(node, lights, batch, report);
    }

    /// The virtual lights the clusters give a node now.
    fn current_lights(&self, node: NodeRef) -> Vec<VirtualLight> {
        self.clusters
            .lights(node)
            .into_iter()
            .map(|l| l.light)
            .collect()
    }

    fn put_in_lights(
        &mut self,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        batch: &mut Vec<BatchEntry>,
        report: &mut UpdateReport,
    ) {
        report.lights_added += lights.len() as u64;
        batch.extend(lights.iter().map(|l| BatchEntry {
            light: l.clone(),
            sign: 1,
            epoch: self.epoch.clone(),
        }));
        self.baked.insert(
            node,
            Baked {
                lights,
                epoch: self.epoch.clone(),
            },
        );
    }

    /// A validation update: `node` re-baked with its current lights (or only taken out, if
    /// it is not selected any more), as one batch.
    fn revalidate(&mut self, node: NodeRef, report: &mut UpdateReport) -> Result<(), String> {
        self.invalid.remove(&node);
        let mut batch = Vec::new();
        if !self.clusters.selected().contains(&node) {
            self.take_out(node, &mut batch, report);
            return self.submit(batch, report);
        }
        let lights = self.current_lights(node);
        if self.differential(node, &lights, report) {
            return Ok(());
        }
        self.take_out(node, &mut batch, report);
        self.put_in_lights(node, lights, &mut batch, report);
        self.submit(batch, report)
    }

    /// Handles a selected node whose current `lights` are what it baked: nothing to do under
    /// the same epoch; under an older one, differential re-evaluation (only texels the changed
    /// objects can affect; CPU backend). False where it does not apply (not baked, other
    /// lights, or the device backend with an older epoch).
    fn differential(
        &mut self,
        node: NodeRef,
        lights: &[VirtualLight],
        report: &mut UpdateReport,
    ) -> bool {
        let Some(b) = self.baked.get(&node) else {
            return false;
        };
        if lights != b.lights.as_slice() {
            return false;
        }
        if b.epoch.same(&self.epoch) {
            report.unchanged_skips += 1;
            return true;
        }
        if !matches!(self.backend, Backend::Cpu) {
            return false;
        }
        let old = b.epoch.clone();
        let stats = crate::accumulate::accumulate_differential(
            &mut self.lightmap,
            &self.atlas,
            lights,
            &old,
            &self.epoch,
            &self.settings.accumulate,
        );
        self.baked.get_mut(&node).unwrap().epoch = self.epoch.clone();
        report.updates += 1;
        report.differential_updates += 1;
        report.texel_light_evaluations += stats.evaluations;
        report.evaluations_avoided += stats.full_evaluations - stats.evaluations;
        true
    }

    /// A selection update: one selection change, its leaving and entering lights in one
    /// batch. Changes are applied in the order they happened; a node entered by one change
    /// and left by a later one is baked and taken out in turn.
    fn apply_change(
        &mut self,
        change: SelectionChange,
        report: &mut UpdateReport,
    ) -> Result<(), String> {
        let mut batch = Vec::new();
        for &n in &change.left {
            self.take_out(n, &mut batch, report);
            self.invalid.remove(&n);
        }
        for &n in &change.entered {
            self.take_out(n, &mut batch, report);
            self.invalid.remove(&n);
            self.put_in(n, &mut batch, report);
        }
        self.submit(batch, report)
    }

    fn submit(&mut self, batch: Vec<BatchEntry>, report: &mut UpdateReport) -> Result<(), String> {
        if !batch.is_empty() {
            let s = self.backend.accumulate(
                &mut self.lightmap,
                &self.atlas,
                &batch,
                &self.settings.accumulate,
            )?;
            report.texel_light_evaluations += s.evaluations;
        }
        report.updates += 1;
        Ok(())
    }

    fn rebuild_clusters(&mut self) -> Result<(), String> {
        let b = self.store.state().bounds();
        let (min, size) = root_cube(b.min, b.max);
        let mut clusters = Clusters::new(
            min,
            size,
            self.store.allocation().energy_per_path,
            self.settings.clusters,
        );
        let adds: Vec<VplDelta> = self.store.vpls().map(VplDelta::Added).collect();
        clusters.apply(&adds).map_err(|e| e.to_string())?;
        clusters.sync_emitters(&self.store);
        let left: Vec<NodeRef> = self.baked.keys().copied().collect();
        self.changes.clear();
        self.changes.push_back(SelectionChange::structure(
            left,
            clusters.selected().iter().copied().collect(),
        ));
        self.invalid.clear();
        self.clusters = clusters;
        self.balanced = false;
        Ok(())
    }

    /// Steps until converged (or `max_steps`); returns the steps taken.
    pub fn run_to_convergence(
        &mut self,
        budget: StepBudget,
        max_steps: usize,
    ) -> Result<usize, String> {
        for k in 0..max_steps {
            if self.step(budget)?.converged {
                return Ok(k + 1);
            }
        }
        Err(format!("not converged after {max_steps} steps"))
    }
}
