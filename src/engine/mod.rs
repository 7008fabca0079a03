//! The incremental update engine (paper Section 4): one owner of scene, paths, clusters,
//! baked virtual lights and lightmap, driven by `apply(edit)` and `step(budget)`.
//!
//! State kept: every baked node's virtual lights together with the epoch they were added
//! under. A step validates a slice of paths, feeds the VPL deltas to the clusters, follows
//! the selection (structure changes and Refine/Merge), and then performs whole updates: for
//! a node, subtract what it baked (with its own epoch) and add its current lights with the
//! current epoch, in one batch, so the lightmap only ever holds whole updates. Nodes with
//! known invalid flux go first, then nodes baked under an older epoch. `converged()` holds
//! when the paths are valid, the selection is balanced, and every selected node is baked
//! with its current lights under the current epoch — the lightmap is then exactly the sum of
//! the current selection's lights in the current scene.
//!
//! Not built yet (issue 6 continues): the Equation 2 interleave of validation and balancing
//! updates, differential re-evaluation of moved objects, error estimates, `kiln replay`.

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
    /// Baked nodes that left the selection and must be subtracted.
    leaving: BTreeSet<NodeRef>,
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
        let invalid = clusters.selected().iter().map(|&n| (n, 0.0)).collect();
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
            invalid,
            leaving: BTreeSet::new(),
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
            && self.leaving.is_empty()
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
        let mut pending = self.invalid.len() + self.leaving.len();
        for (n, b) in &self.baked {
            if self.leaving.contains(n) || !b.epoch.same(&self.epoch) {
                invalid += lum(&b.lights);
                if !self.leaving.contains(n) && !self.invalid.contains_key(n) {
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
        for c in changes {
            for node in c.left {
                self.invalid.remove(&node);
                if self.baked.contains_key(&node) {
                    self.leaving.insert(node);
                }
            }
            for node in c.entered {
                self.leaving.remove(&node);
                *self.invalid.entry(node).or_default() += 0.0;
            }
        }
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
                // Every selected direct node re-evaluates against the new scene.
                let direct: Vec<NodeRef> = self
                    .clusters
                    .selected()
                    .iter()
                    .filter(|n| matches!(n, NodeRef::Direct(..)))
                    .copied()
                    .collect();
                for n in direct {
                    self.mark(Some(n), 0.0);
                }
            }
        }
        if self.store.is_valid() && !self.balanced {
            let b = self.clusters.balance(budget.balance_operations);
            report.selection_changes += self.follow(b.changes);
            self.balanced = b.balanced;
        }
        // Whole updates: leaving nodes, then the most invalid flux, then stale epochs.
        let mut order: Vec<NodeRef> = self.leaving.iter().copied().collect();
        let mut by_flux: Vec<(NodeRef, f64)> = self.invalid.iter().map(|(&n, &f)| (n, f)).collect();
        by_flux.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        order.extend(by_flux.into_iter().map(|(n, _)| n));
        let stale: Vec<NodeRef> = self
            .baked
            .iter()
            .filter(|(n, b)| {
                !b.epoch.same(&self.epoch)
                    && !self.invalid.contains_key(n)
                    && !self.leaving.contains(n)
            })
            .map(|(&n, _)| n)
            .collect();
        order.extend(stale);
        for node in order.into_iter().take(budget.updates) {
            self.update(node, &mut report)?;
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

    /// Replaces what `node` has in the lightmap by its current lights under the current
    /// epoch (or by nothing, where it left the selection), as one batch.
    fn update(&mut self, node: NodeRef, report: &mut UpdateReport) -> Result<(), String> {
        let mut batch = Vec::new();
        if let Some(old) = self.baked.remove(&node) {
            report.lights_subtracted += old.lights.len() as u64;
            batch.extend(old.lights.iter().map(|l| BatchEntry {
                light: l.clone(),
                sign: -1,
                epoch: old.epoch.clone(),
            }));
        }
        self.leaving.remove(&node);
        self.invalid.remove(&node);
        if self.clusters.selected().contains(&node) {
            let lights: Vec<VirtualLight> = self
                .clusters
                .lights(node)
                .into_iter()
                .map(|l| l.light)
                .collect();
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
        self.leaving.extend(self.baked.keys().copied());
        self.invalid = clusters.selected().iter().map(|&n| (n, 0.0)).collect();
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
