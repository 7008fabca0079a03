//! The incremental update engine (paper Section 4): one owner of scene, paths, clusters,
//! baked virtual lights and lightmap, driven by `apply(edit)` and `step(budget)`.
//!
//! State kept: every baked node's virtual lights together with the epoch they were added
//! under. A step validates a slice of paths, feeds the VPL deltas to the clusters, follows
//! the selection (structure changes; once a validation round is complete, the cut a fresh
//! bake would reach, see `Clusters::rebalance_from_roots`), and then performs whole updates,
//! each one batch, so the lightmap only ever holds whole updates:
//! - a *selection update* applies one group of queued selection changes that share nodes:
//!   it subtracts what the nodes that leave had baked (each with its own epoch) and adds the
//!   lights of the nodes that are selected afterwards (a Refine's parent and children in the
//!   same batch: never missing or doubled light);
//! - a *validation update* re-bakes one node: subtract its baked lights, add its current
//!   ones with the current epoch (nodes with known invalid flux, or baked under an older
//!   epoch). A node whose lights did not change is moved to the new epoch by differential
//!   re-evaluation ([`crate::accumulate::accumulate_differential`], CPU backend).
//!
//! Updates that fix known error (validation updates, and groups holding invalid, stale or
//! structure changes) are ordered by what they are estimated to change on screen
//! ([`estimate`]): the error mass (lx · texels) of their footprints, edited emitters' direct
//! lights first of all. Groups that only rebalance are interleaved with them by the paper's
//! Equation 2: the share of fixing updates is max(0.5, (Φ_inv/Φ)^(log 0.5 / log t)) with
//! t = 0.1. Edits that change no geometry (materials, lights) leave every baked node's epoch
//! valid. `converged()` holds when the paths are valid, the selection is balanced, and every
//! selected node is baked with its current lights under the current epoch — the lightmap is
//! then bit for bit a fresh bake of the current scene with the same layout.

pub mod estimate;
mod preview;
mod probe;
pub use probe::{LightProbe, LightmapProbe};

use crate::accumulate::contribution::{self, Contribution, ContributionBudget};
use crate::accumulate::{kernel, AccumulateSettings, Backend, BatchEntry, ChangedGeometry, Epoch};
use crate::atlas::Atlas;
use crate::cluster::balance::ChangeKind;
use crate::cluster::{octree::root_cube, Clusters, NodeRef, SelectionChange};
use crate::lightmap::{scale_for_flux, Lightmap, TileRef};
use crate::paths::{PathStore, VplDelta};
use crate::scene::{Edit, EditError, EpochId, Scene};
use crate::settings::BakeSettings;
use crate::trace::SceneBvh;
use crate::virtual_light::VirtualLight;
use estimate::Tiles;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::{Arc, Mutex};

/// The emitter of a direct node.
fn direct_emitter(n: NodeRef) -> Option<crate::paths::EmitterId> {
    match n {
        NodeRef::Direct(e, _) => Some(e),
        _ => None,
    }
}

/// Ordered updates with every single-node update of one emitter's direct nodes that has
/// visible weight moved up to just after the first of them (each run is applied as one
/// whole state by `step`).
fn emitters_together(fixes: Vec<(Pending, bool, f64)>) -> Vec<(Pending, bool, f64)> {
    // Those that change nothing visible need not wait in the same state.
    let emitter = |f: &(Pending, bool, f64)| match f.0 {
        Pending::Node(n) if f.2 > 0.0 => direct_emitter(n),
        _ => None,
    };
    let mut out = Vec::with_capacity(fixes.len());
    let mut placed = vec![false; fixes.len()];
    for i in 0..fixes.len() {
        if placed[i] {
            continue;
        }
        placed[i] = true;
        out.push(fixes[i]);
        if let Some(e) = emitter(&fixes[i]) {
            for j in i + 1..fixes.len() {
                if !placed[j] && emitter(&fixes[j]) == Some(e) {
                    placed[j] = true;
                    out.push(fixes[j]);
                }
            }
        }
    }
    out
}

/// The share of validation updates (Equation 2, t = 0.1) at relative invalid flux `r`.
pub fn validation_share(r: f64) -> f64 {
    let t: f64 = 0.1;
    r.clamp(0.0, 1.0).powf(0.5f64.ln() / t.ln()).max(0.5)
}

/// An update waiting in a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Pending {
    /// Re-bake one node.
    Node(NodeRef),
    /// Apply one group of selection changes (an index into the step's groups).
    Group(usize),
}

/// Queued selection changes that share nodes, in queue order, with the nodes they touch.
#[derive(Default)]
struct ChangeGroup {
    changes: Vec<(usize, SelectionChange)>,
    nodes: BTreeSet<NodeRef>,
    /// It carries an emitter's direct lights entering, leaving or relit.
    urgent: bool,
    /// Visible weight of the error it removes (lx · texels).
    weight: f64,
}

/// Luminous flux of a virtual light (lm).
fn luminous(l: &VirtualLight) -> f64 {
    crate::paths::emitter::luminance(l.flux()) as f64
}

/// A light a step moves by differential re-evaluation: the node and slot it is baked in,
/// and its record under the old epoch, if any, to carry into the new one.
struct MovedLight {
    light: VirtualLight,
    slot: (NodeRef, usize),
    prior: Option<Arc<Contribution>>,
    /// Where the preview holds its change on the moved texels (the differential then skips
    /// them): its terms there in the new epoch, for its record.
    adopted: Option<contribution::PageTerms>,
}

/// What a node has in the lightmap.
struct Baked {
    lights: Vec<VirtualLight>,
    epoch: Epoch,
    /// Σ luminous flux of the lights (lm).
    flux: f64,
    /// Per light, what it put on the lightmap under `epoch`, where recorded
    /// ([`crate::accumulate::contribution`]): taking it out or re-powering it is then
    /// arithmetic on these terms.
    terms: Vec<Option<Arc<Contribution>>>,
}

/// A per-tile footprint ([`Tiles::footprint`]) and its error mass (lx · texels).
type Footprint = Arc<(Vec<f32>, f64)>;

/// Footprints kept between steps.
#[derive(Default)]
struct FootprintCache {
    /// Of what a node baked.
    baked: HashMap<NodeRef, Footprint>,
    /// Of a queued node's current lights (not baked yet).
    entering: HashMap<NodeRef, Footprint>,
    /// Of what a node baked, where its epoch's geometry differs from the current one; and
    /// that less the moved objects' texels where the preview shows them already.
    changed: HashMap<NodeRef, Footprint>,
    changed_shown: HashMap<NodeRef, Footprint>,
    /// Per tile, how far the footprint of a node's current lights differs from that of
    /// what it baked.
    relight: HashMap<NodeRef, Footprint>,
    /// Changed geometry between an older epoch and the current one.
    geometry: HashMap<EpochId, Arc<ChangedGeometry>>,
}

impl FootprintCache {
    fn forget(&mut self, node: NodeRef) {
        self.baked.remove(&node);
        self.entering.remove(&node);
        self.changed.remove(&node);
        self.changed_shown.remove(&node);
        self.relight.remove(&node);
    }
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
    /// Texel-light pairs culled (facing away or proven in shadow), not evaluated.
    pub texel_light_culled: u64,
    /// Validation updates done by differential re-evaluation, and the texel-light
    /// evaluations a full subtract-and-add would have done instead.
    pub differential_updates: u64,
    pub evaluations_avoided: u64,
    /// Invalid-marked nodes whose lights turned out unchanged under the current epoch:
    /// nothing to do.
    pub unchanged_skips: u64,
    /// Of the updates, those that changed emitters' direct lights (done first).
    pub emitter_updates: u64,
    /// Lights re-powered (same shape, other power; not in the lights added and subtracted):
    /// from their recorded terms, or in one evaluation.
    pub relit_lights: u64,
    /// Terms (texel-light pairs) applied from recorded contributions: lights taken out or
    /// re-powered without evaluating them.
    pub terms_applied: u64,
    /// Emitters whose direct trees' path statistics were recomputed (those whose paths
    /// changed).
    pub direct_stats_refreshed: u64,
    /// Records carried through a differential re-evaluation into the new epoch
    /// ([`contribution::carried`]), so the moved light stays re-powerable without rays.
    pub records_carried: u64,
    /// Of the lights added and subtracted, those of updates that only rebalance the cut
    /// (Refine, Merge, a new cut from the roots): the budget is global, so an edit can move
    /// the cut where it changed no light.
    pub rebalance_lights: u64,
    /// Stale nodes whose light on moved objects' texels this step showed ahead of their
    /// updates ([`preview`]), and the texel-light pairs that took (also in
    /// `texel_light_evaluations`).
    pub preview_nodes: u64,
    pub preview_evaluations: u64,
    /// Updates that kept their node's share as their change on the moved texels (their
    /// differential skipped those).
    pub preview_adopted: u64,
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
    /// Estimated RMS error over lightmapped texels (lx, luminance) of the updates known to
    /// be pending ([`estimate`]); paths not validated yet are not in it.
    pub rms_lux: f64,
    /// The largest per-tile estimate (lx).
    pub max_tile_lux: f64,
    pub paths_valid: bool,
    pub converged: bool,
}

/// How much one step may do.
#[derive(Clone, Copy, Debug)]
pub struct StepBudget {
    /// Paths validated.
    pub paths: usize,
    /// Node updates.
    pub updates: usize,
}

impl Default for StepBudget {
    fn default() -> Self {
        StepBudget {
            paths: 1 << 16,
            updates: 64,
        }
    }
}

/// The choices a bake makes once, from the scene it starts on: the atlas, the lightmap's
/// fixed-point scale and how many paths each emitter gets at what energy.
#[derive(Clone)]
pub struct Layout {
    pub atlas: Atlas,
    pub scale: f32,
    pub allocation: crate::paths::Allocation,
}

/// Seconds spent building the engine's state.
#[derive(Clone, Copy, Debug, Default)]
pub struct SetupTimes {
    pub atlas_s: f64,
    pub paths_s: f64,
    pub clusters_s: f64,
}

/// The engine.
pub struct Engine {
    setup: SetupTimes,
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
    tiles: Tiles,
    footprints: Mutex<FootprintCache>,
    /// The lights of the updates a step has applied so far: the step accumulates them as one
    /// batch at its end (one pass over the texels, not one per update; every update in it is
    /// whole, and readers see the lightmap between steps only).
    step_batch: Vec<BatchEntry>,
    /// The lights a step moves by differential re-evaluation, by the older epoch they move
    /// from: evaluated at the step's end, one pass per older epoch.
    /// (older epoch, whether the moved texels are left out (adopted preview shares), lights)
    step_differential: Vec<(Epoch, bool, Vec<MovedLight>)>,
    /// Emitters whose paths changed since validation last completed, whose direct trees'
    /// statistics are recomputed when it does.
    stats_stale: BTreeSet<crate::paths::EmitterId>,
    /// The lights a step re-powers under the current epoch (as baked, as now) that have no
    /// terms recorded: evaluated once each at its end; with the node and slot (index in its
    /// baked lights) whose terms the evaluation records.
    step_relit: Vec<(VirtualLight, VirtualLight)>,
    step_relit_slots: Vec<(NodeRef, usize)>,
    /// Node and slot of each light the step batch adds, in batch order: where the terms its
    /// evaluation records go.
    step_entering: Vec<(NodeRef, usize)>,
    /// Lights taken out (new power None) or re-powered from their recorded terms.
    step_repower: Vec<contribution::Repower>,
    /// What recorded terms may hold.
    contributions: ContributionBudget,
    /// Texel-light pairs evaluated per object id since the engine was made.
    evaluations_by_object: Vec<u64>,
    /// Stale nodes' light on moved objects' texels, shown ahead of their updates.
    preview: preview::MovedPreview,
    /// The lights the clusters give each node, as fitted since the clusters or the scene
    /// last changed: the preview, the footprints and the update itself ask for the same.
    lights_cache: Mutex<HashMap<NodeRef, Vec<VirtualLight>>>,
}

impl Engine {
    /// An engine on `scene` with nothing baked yet; `step` until `converged` bakes it.
    pub fn new(scene: Scene, settings: BakeSettings, backend: Backend) -> Result<Engine, String> {
        let t = std::time::Instant::now();
        let state = scene.current().clone();
        let bvh = Arc::new(SceneBvh::build(&state, None));
        let atlas = Atlas::build(&state, &settings.atlas, Some(&bvh))?;
        let atlas_s = t.elapsed().as_secs_f64();
        let mut engine = Engine::assemble(scene, atlas, bvh, settings, backend, None)?;
        engine.setup.atlas_s = atlas_s;
        Ok(engine)
    }

    /// An engine on `scene` that bakes with another engine's layout (atlas, fixed-point
    /// scale, path allocation): a fresh bake comparable bit for bit with a lightmap whose
    /// layout was chosen for an earlier state of the scene.
    pub fn with_layout(
        scene: Scene,
        layout: Layout,
        settings: BakeSettings,
        backend: Backend,
    ) -> Result<Engine, String> {
        let bvh = Arc::new(SceneBvh::build(scene.current(), None));
        let mut engine = Engine::assemble(
            scene,
            layout.atlas,
            bvh,
            settings,
            backend,
            Some(&layout.allocation),
        )?;
        engine.lightmap = Lightmap::new(&engine.atlas, layout.scale);
        Ok(engine)
    }

    /// What [`Engine::with_layout`] needs to bake like this engine.
    pub fn layout(&self) -> Layout {
        Layout {
            atlas: self.atlas.clone(),
            scale: self.lightmap.scale,
            allocation: self.store.allocation(),
        }
    }

    fn assemble(
        scene: Scene,
        atlas: Atlas,
        bvh: Arc<SceneBvh>,
        settings: BakeSettings,
        backend: Backend,
        allocation: Option<&crate::paths::Allocation>,
    ) -> Result<Engine, String> {
        let state = scene.current().clone();
        let tiles = Tiles::new(&atlas);
        let atlas_s = 0.0;
        let t = std::time::Instant::now();
        let store = PathStore::trace_with(state.clone(), bvh.clone(), settings.paths, allocation);
        let paths_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let mut clusters =
            Clusters::from_store(&store, settings.clusters).map_err(|e| e.to_string())?;
        // Balanced before anything is baked, so the first bake can enter the cut node by node
        // (balancing from the roots in the first step would make each root's region one
        // update: the whole bake in one).
        let balanced = clusters.rebalance_from_roots().balanced;
        let setup = SetupTimes {
            atlas_s,
            paths_s,
            clusters_s: t.elapsed().as_secs_f64(),
        };
        let total: f64 = store
            .emitter_ids()
            .filter_map(|id| store.emitter(id))
            .map(|e| e.flux)
            .sum();
        let lightmap = Lightmap::new(&atlas, scale_for_flux(total));
        let epoch = Epoch::new(state, bvh);
        // The first bake enters the cut node by node: with nothing baked, each node's entry
        // is a whole update of its own, so the lightmap fills in steps, the brightest nodes
        // first (ordered by visible weight like any update), and a publication or an edit
        // never waits for the whole bake.
        let initial = clusters
            .selected()
            .iter()
            .map(|&n| SelectionChange::structure(vec![], vec![n]))
            .collect();
        let contributions =
            ContributionBudget::new((settings.accumulate.contribution_cache_mib as usize) << 20);
        Ok(Engine {
            setup,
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
            changes: initial,
            balanced,
            tiles,
            footprints: Mutex::default(),
            step_batch: Vec::new(),
            step_differential: Vec::new(),
            stats_stale: BTreeSet::new(),
            step_relit: Vec::new(),
            step_relit_slots: Vec::new(),
            step_entering: Vec::new(),
            step_repower: Vec::new(),
            contributions,
            evaluations_by_object: Vec::new(),
            preview: Default::default(),
            lights_cache: Default::default(),
        })
    }

    pub fn setup_times(&self) -> SetupTimes {
        self.setup
    }

    /// Lightmapped texels the error estimates cover.
    pub fn tile_texels(&self) -> u64 {
        self.tiles.total_texels
    }

    /// The epoch lights are baked under now (scene state, hierarchy, placements).
    pub fn current_epoch(&self) -> &Epoch {
        &self.epoch
    }

    /// Tiles the lightmap changed since the last call (for publishing deltas).
    pub fn take_dirty_tiles(&mut self) -> Vec<crate::lightmap::TileRef> {
        self.lightmap.take_dirty()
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
        self.epoch = Epoch::after(state, self.store.bvh().clone(), Some(&self.epoch));
        // The clusters fit their lights to the scene's surfaces.
        self.lights_cache.get_mut().unwrap().clear();
        // The accumulation reads only geometry: where it did not change, what a node baked
        // is what it would bake now.
        for b in self.baked.values_mut() {
            if !b.epoch.same(&self.epoch) && b.epoch.same_geometry(&self.epoch) {
                b.epoch = self.epoch.clone();
            }
        }
        {
            let mut cache = self.footprints.lock().unwrap();
            cache.changed.clear();
            cache.changed_shown.clear();
            cache.geometry.clear();
        }
        // An edited emitter's direct lights change at once (Section 4.2), ahead of the rest.
        self.forget_lights();
        let changes = self.clusters.sync_emitters(&self.store);
        self.follow(changes);
        self.balanced = false;
        Ok(self.epoch())
    }

    /// Whether the lightmap is exactly the current selection's lights in the current scene.
    pub fn converged(&self) -> bool {
        self.baked_as_fresh() && self.preview.is_empty()
    }

    /// Whether every selected node is baked with its current lights under the current epoch
    /// (the preview aside).
    fn baked_as_fresh(&self) -> bool {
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
        self.estimate_from(&self.tile_errors())
    }

    /// The estimate and the per-tile estimates together, the tile errors computed once (what
    /// a publication needs).
    pub fn estimate_with_tiles(&self) -> (ErrorEstimate, Vec<(TileRef, f32)>) {
        let errors = self.tile_errors();
        let estimate = self.estimate_from(&errors);
        (estimate, self.tiles_with(errors))
    }

    fn estimate_from(&self, tiles: &[f32]) -> ErrorEstimate {
        let (invalid, pending, total) = self.flux_accounting();
        ErrorEstimate {
            invalid_flux: invalid,
            relative: if total > 0.0 { invalid / total } else { 0.0 },
            pending_updates: pending,
            rms_lux: self.tiles.rms(tiles),
            max_tile_lux: tiles.iter().fold(0.0f32, |m, &e| m.max(e)) as f64,
            paths_valid: self.store.is_valid(),
            converged: self.converged(),
        }
    }

    /// Known invalid flux over all flux (the input of Equation 2).
    fn estimate_relative(&self) -> f64 {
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
    fn flux_accounting(&self) -> (f64, usize, f64) {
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
    fn node_flux(&self, node: NodeRef) -> f64 {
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
        self.tiles_with(self.tile_errors())
    }

    fn tiles_with(&self, errors: Vec<f32>) -> Vec<(TileRef, f32)> {
        self.tiles
            .tiles
            .iter()
            .zip(errors)
            .map(|(t, e)| (t.tile, e))
            .collect()
    }

    /// A cached footprint with its error mass, computed (outside the lock) on first use.
    fn cached_footprint(
        &self,
        node: NodeRef,
        map: fn(&mut FootprintCache) -> &mut HashMap<NodeRef, Footprint>,
        compute: impl FnOnce() -> Vec<f32>,
    ) -> Footprint {
        if let Some(f) = map(&mut self.footprints.lock().unwrap()).get(&node) {
            return f.clone();
        }
        let fp = compute();
        let mass = self.tiles.mass(&fp);
        let f = Arc::new((fp, mass));
        map(&mut self.footprints.lock().unwrap()).insert(node, f.clone());
        f
    }

    /// Footprint of what `node` baked (cached until it is re-baked).
    fn baked_footprint(&self, node: NodeRef) -> Option<Footprint> {
        let b = self.baked.get(&node)?;
        Some(self.cached_footprint(
            node,
            |c| &mut c.baked,
            || self.tiles.footprint(&b.lights, &self.epoch),
        ))
    }

    /// Footprint of a queued node's current lights.
    fn entering_footprint(&self, node: NodeRef) -> Footprint {
        self.cached_footprint(
            node,
            |c| &mut c.entering,
            || {
                self.tiles
                    .footprint(&self.current_lights(node), &self.epoch)
            },
        )
    }

    /// Footprint of what a stale node baked, where geometry changed since its epoch; with
    /// `shown`, less the moved objects' texels where the preview shows its light already
    /// (what its update still changes on screen).
    fn changed_footprint(&self, node: NodeRef, shown: bool) -> Option<Footprint> {
        let b = self.baked.get(&node)?;
        let on_moved = !(shown && self.preview.covers(node));
        let map: fn(&mut FootprintCache) -> &mut HashMap<NodeRef, Footprint> = if on_moved {
            |c| &mut c.changed
        } else {
            |c| &mut c.changed_shown
        };
        Some(self.cached_footprint(node, map, || {
            let geometry = self.changed_since(&b.epoch);
            self.tiles
                .changed_footprint(&b.lights, &self.epoch, &geometry, on_moved)
        }))
    }

    /// The geometry changed between an older epoch and the current one (cached per epoch
    /// until the next edit).
    fn changed_since(&self, epoch: &Epoch) -> Arc<ChangedGeometry> {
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
    fn relight_footprint(&self, node: NodeRef) -> Option<Footprint> {
        self.baked.get(&node)?;
        let baked = self.baked_footprint(node)?;
        if let Some(f) = self.footprints.lock().unwrap().relight.get(&node) {
            return Some(f.clone());
        }
        let now = self.entering_footprint(node);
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
        let mass = self.tiles.mass(&diff);
        let f = Arc::new((diff, mass));
        self.footprints
            .lock()
            .unwrap()
            .relight
            .insert(node, f.clone());
        Some(f)
    }

    /// The visible weight of a node's pending validation update (lx · texels).
    fn validation_weight(&self, node: NodeRef) -> f64 {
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
    fn stale_footprint(&self, node: NodeRef) -> Option<Footprint> {
        if self.baked.get(&node)?.epoch.same(&self.epoch) {
            return None;
        }
        self.changed_footprint(node, false)
    }

    /// Per-tile error estimate of everything pending ([`estimate`]).
    fn tile_errors(&self) -> Vec<f32> {
        let mut err = vec![0.0f32; self.tiles.tiles.len()];
        let add = |err: &mut Vec<f32>, fp: &[f32], k: f32| {
            for (e, f) in err.iter_mut().zip(fp) {
                *e += f * k;
            }
        };
        let mut queued = BTreeSet::new();
        for c in &self.changes {
            queued.extend(c.left.iter().chain(&c.entered).copied());
            match c.kind {
                ChangeKind::Refine | ChangeKind::Merge | ChangeKind::Rebalance => {
                    add(&mut err, &self.approximation_change(c).0, 1.0);
                }
                ChangeKind::Relit => {
                    for &n in &c.left {
                        let Some(b) = self.baked.get(&n) else {
                            continue;
                        };
                        let now: f64 = self.current_lights(n).iter().map(luminous).sum();
                        let k = if b.flux > 0.0 {
                            (now / b.flux - 1.0).abs()
                        } else {
                            1.0
                        };
                        if let Some(f) = self.baked_footprint(n) {
                            add(&mut err, &f.0, k as f32);
                        }
                    }
                }
                ChangeKind::Structure => {
                    for &n in &c.left {
                        if let Some(f) = self.baked_footprint(n) {
                            add(&mut err, &f.0, 1.0);
                        }
                    }
                    for &n in &c.entered {
                        if !c.left.contains(&n) {
                            add(&mut err, &self.entering_footprint(n).0, 1.0);
                        }
                    }
                }
            }
        }
        for &n in self.invalid.keys() {
            if queued.contains(&n) {
                continue;
            }
            if let Some(f) = self.relight_footprint(n) {
                add(&mut err, &f.0, 1.0);
            }
        }
        for (n, b) in &self.baked {
            if !b.epoch.same(&self.epoch) && !queued.contains(n) {
                if let Some(f) = self.changed_footprint(*n, true) {
                    add(&mut err, &f.0, 1.0);
                }
            }
        }
        err
    }

    fn follow(&mut self, changes: Vec<SelectionChange>) -> u64 {
        let n = changes.len() as u64;
        self.changes.extend(changes);
        n
    }

    fn mark(&mut self, node: NodeRef, flux: f64) {
        *self.invalid.entry(node).or_default() += flux.abs();
        let mut cache = self.footprints.lock().unwrap();
        cache.entering.remove(&node);
        cache.relight.remove(&node);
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
            let changes = match self.clusters_mut().apply(&r.deltas) {
                Ok(c) => c,
                Err(_) => {
                    // A VPL left the root cube: rebuild the clusters over the new scene.
                    self.rebuild_clusters()?;
                    Vec::new()
                }
            };
            report.selection_changes += self.follow(changes);
            // Invalid flux by the selected node it falls in (looked up in parallel).
            let marks: Vec<(Option<NodeRef>, f64)> = {
                use rayon::prelude::*;
                let from_deltas = r.deltas.par_iter().map(|d| {
                    let (v, flux) = match d {
                        VplDelta::Added(v) | VplDelta::Removed(v) => (v, v.flux),
                        VplDelta::Changed { new, old } => (new, new.flux - old.flux),
                    };
                    (
                        self.clusters.selected_octree_node_at(v.position),
                        crate::paths::emitter::luminance(flux) as f64,
                    )
                });
                let from_absolute = r.absolute.par_iter().map(|a| {
                    let node = match a.origin_bounce {
                        Some(_) => self.clusters.selected_octree_node_at(a.position),
                        None => self.direct_node_of(a.emitter, a.path),
                    };
                    (node, a.energy)
                });
                from_deltas.chain(from_absolute).collect()
            };
            let mut by_node: BTreeMap<NodeRef, f64> = BTreeMap::new();
            for (node, flux) in marks {
                if let Some(n) = node {
                    *by_node.entry(n).or_default() += flux.abs();
                }
            }
            for (n, flux) in by_node {
                self.mark(n, flux);
            }
            if r.complete && self.root_cube_moved() {
                // A fresh bake would cluster in another root cube.
                self.rebuild_clusters()?;
            }
            // Emitters whose paths changed since the last complete validation: only their
            // direct trees' path statistics can have changed.
            self.stats_stale.extend(r.changed_emitters.iter().copied());
            self.stats_stale
                .extend(r.emitters.iter().map(|e| e.emitter));
            if r.complete {
                self.forget_lights();
                let changes = self.clusters.sync_emitters(&self.store);
                report.selection_changes += self.follow(changes);
                let ids: Vec<_> = std::mem::take(&mut self.stats_stale).into_iter().collect();
                report.direct_stats_refreshed += ids.len() as u64;
                self.forget_lights();
                self.clusters.refresh_direct_stats(&self.store, &ids);
            }
        }
        if self.store.is_valid() && !self.balanced {
            // The cut a fresh bake of this scene would reach (see
            // `Clusters::rebalance_from_roots`): converged means equal to a fresh bake.
            let b = self.clusters_mut().rebalance_from_roots();
            report.selection_changes += self.follow(b.changes);
            self.balanced = b.balanced;
        }
        // With the selection this step leads to (the cut a fresh bake reaches, once the paths
        // are valid).
        self.refresh_preview(&mut report);
        // Queued selection changes fall into groups that share no node: each group is one
        // atomic update, and groups may go in any order. Groups and single-node validation
        // updates that fix known error are ordered together by their visible weight (edited
        // emitters' direct lights first of all); groups that only rebalance are interleaved
        // with them by Equation 2.
        let groups = self.group_changes();
        let queued: BTreeSet<NodeRef> = groups
            .iter()
            .flat_map(|g| g.nodes.iter().copied())
            .collect();
        let candidates: Vec<NodeRef> = self
            .invalid
            .keys()
            .copied()
            .chain(
                self.baked
                    .iter()
                    .filter(|(n, b)| !b.epoch.same(&self.epoch) && !self.invalid.contains_key(n))
                    .map(|(&n, _)| n),
            )
            .filter(|n| !queued.contains(n))
            .collect();
        let mut fixes: Vec<(Pending, bool, f64)> = {
            use rayon::prelude::*;
            candidates
                .par_iter()
                .map(|&n| (Pending::Node(n), false, self.validation_weight(n)))
                .collect()
        };
        let mut balancing = Vec::new();
        for (i, g) in groups.iter().enumerate() {
            if g.urgent || g.weight > 0.0 {
                fixes.push((Pending::Group(i), g.urgent, g.weight));
            } else {
                balancing.push(Pending::Group(i));
            }
        }
        fixes.sort_by(|a, b| b.1.cmp(&a.1).then(b.2.total_cmp(&a.2)).then(a.0.cmp(&b.0)));
        let fixes = emitters_together(fixes);
        let share = validation_share(self.estimate_relative());
        let mut groups: Vec<Option<ChangeGroup>> = groups.into_iter().map(Some).collect();
        let (mut fixes, mut balancing) = (fixes.into_iter().peekable(), balancing.into_iter());
        let (mut done_fixes, mut done_balancing) = (0usize, 0usize);
        for _ in 0..budget.updates {
            let total = done_fixes + done_balancing + 1;
            let urgent = fixes.peek().is_some_and(|f| f.1);
            let want_fix = urgent || (done_fixes as f64) < share * total as f64;
            let next = if want_fix {
                fixes.next().map(|f| f.0).or_else(|| balancing.next())
            } else {
                balancing.next().or_else(|| fixes.next().map(|f| f.0))
            };
            let Some(next) = next else {
                break;
            };
            match next {
                Pending::Node(n) => {
                    self.revalidate(n, &mut report);
                    done_fixes += 1;
                    // The rest of its emitter's direct nodes land in the same whole state:
                    // where an object moved, the shadow one part of an emitter casts moves
                    // away from a texel as another's moves onto it, and one without the
                    // other is doubled light or a hole there.
                    while let (Some(e), Some((Pending::Node(m), _, w))) =
                        (direct_emitter(n), fixes.peek())
                    {
                        if direct_emitter(*m) != Some(e) || *w <= 0.0 {
                            break;
                        }
                        let m = *m;
                        fixes.next();
                        self.revalidate(m, &mut report);
                    }
                }
                Pending::Group(i) => {
                    let g = groups[i].take().expect("each group is applied once");
                    if g.urgent {
                        report.emitter_updates += 1;
                    }
                    // Taken as a fix if it fixes known error (Equation 2's share counts it
                    // so); counted as rebalancing if it only changes the approximation.
                    if g.urgent || g.weight > 0.0 {
                        done_fixes += 1;
                    } else {
                        done_balancing += 1;
                    }
                    let rebalancing = g.changes.iter().all(|(_, c)| {
                        matches!(
                            c.kind,
                            ChangeKind::Refine | ChangeKind::Merge | ChangeKind::Rebalance
                        )
                    });
                    let lights = report.lights_added + report.lights_subtracted;
                    self.apply_group(g, &mut report);
                    if rebalancing {
                        report.rebalance_lights +=
                            report.lights_added + report.lights_subtracted - lights;
                    }
                }
            }
        }
        // What was not applied stays queued, in order.
        let mut left: Vec<(usize, SelectionChange)> = groups
            .into_iter()
            .flatten()
            .flat_map(|g| g.changes)
            .collect();
        left.sort_by_key(|c| c.0);
        self.changes = left.into_iter().map(|c| c.1).collect();
        self.flush(&mut report)?;
        if self.baked_as_fresh() && !self.preview.is_empty() {
            // Every share goes with its node's update; one whose node left the selection
            // unbaked (entered, then left before it was put in) goes now.
            self.preview.restart(&mut self.lightmap, &self.epoch);
        }
        report.converged = self.converged();
        Ok(report)
    }

    /// After a geometry edit, shows in one step what every pending node update will put on
    /// the moved objects' texels ([`preview`]): there, each selected node's current lights
    /// (the paths validated so far) under the current epoch instead of what it baked, and
    /// nothing of the nodes that are not selected any more. The brightest nodes first, while
    /// the preview's budget lasts.
    fn refresh_preview(&mut self, report: &mut UpdateReport) {
        if self.preview.leads_to(&self.epoch) {
            return;
        }
        self.preview.restart(&mut self.lightmap, &self.epoch);
        self.footprints.lock().unwrap().changed_shown.clear();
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
        pending.truncate(preview::MAX_CHANGES / texels);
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
    fn subtract(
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
    fn current_lights(&self, node: NodeRef) -> Vec<VirtualLight> {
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
    fn clusters_mut(&mut self) -> &mut Clusters {
        self.forget_lights();
        &mut self.clusters
    }

    /// Called before the clusters change.
    fn forget_lights(&mut self) {
        self.lights_cache.get_mut().unwrap().clear();
    }

    fn put_in_lights(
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
    fn add_lights(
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
    fn record_baked(
        &mut self,
        node: NodeRef,
        lights: Vec<VirtualLight>,
        terms: Vec<Option<Arc<Contribution>>>,
    ) {
        self.footprints.lock().unwrap().forget(node);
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
    fn keep_terms(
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
    fn keep_record(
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
    fn holds_unrecorded(&self, (node, slot): (NodeRef, usize), light: &VirtualLight) -> bool {
        self.baked.get(&node).is_some_and(|b| {
            b.epoch.same(&self.epoch)
                && b.lights.get(slot) == Some(light)
                && b.terms[slot].is_none()
        })
    }

    /// A validation update: `node` re-baked with its current lights (or only taken out, if
    /// it is not selected any more), as one whole update ([`Engine::rebake`]).
    fn revalidate(&mut self, node: NodeRef, report: &mut UpdateReport) {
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
    fn rebake(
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

    /// The queued changes in groups that share no node, with their weights.
    fn group_changes(&self) -> Vec<ChangeGroup> {
        // Union-find over the changes, joined through the nodes they touch.
        let n = self.changes.len();
        let mut parent: Vec<usize> = (0..n).collect();
        fn root(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        let mut owner: HashMap<NodeRef, usize> = HashMap::new();
        for (i, c) in self.changes.iter().enumerate() {
            for &node in c.left.iter().chain(&c.entered) {
                if let Some(&j) = owner.get(&node) {
                    let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                    parent[a] = b;
                }
                owner.insert(node, i);
            }
        }
        let mut by_root: BTreeMap<usize, ChangeGroup> = BTreeMap::new();
        for (i, c) in self.changes.iter().enumerate() {
            let r = root(&mut parent, i);
            let g = by_root.entry(r).or_default();
            g.nodes.extend(c.left.iter().chain(&c.entered).copied());
            g.urgent |= matches!(c.kind, ChangeKind::Structure | ChangeKind::Relit)
                && c.left
                    .iter()
                    .chain(&c.entered)
                    .any(|n| matches!(n, NodeRef::Direct(..)));
            g.weight += self.change_weight(c);
            g.changes.push((i, c.clone()));
        }
        let mut groups: Vec<ChangeGroup> = by_root.into_values().collect();
        for g in &mut groups {
            // Known error of the baked nodes the group re-bakes or takes out.
            g.weight += g
                .nodes
                .iter()
                .filter(|n| self.baked.contains_key(n))
                .map(|&n| self.validation_weight(n))
                .sum::<f64>();
        }
        groups
    }

    /// The visible weight of the light one change itself moves (lx · texels): what leaves and
    /// enters in a structure change, the power difference of a relit one, and for Refine,
    /// Merge and Rebalance (the same VPLs, another approximation of their light) how far
    /// the entering lights' footprint differs from the leaving ones'.
    fn change_weight(&self, c: &SelectionChange) -> f64 {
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
                    Some(self.baked_footprint(n)?.1 * k)
                })
                .sum(),
            ChangeKind::Structure => {
                let left: f64 = c
                    .left
                    .iter()
                    .filter_map(|&n| self.baked_footprint(n))
                    .map(|f| f.1)
                    .sum();
                let entered: f64 = c
                    .entered
                    .iter()
                    .filter(|n| !c.left.contains(n) && !self.baked.contains_key(n))
                    .map(|&n| self.entering_footprint(n).1)
                    .sum();
                left + entered
            }
        }
    }

    /// Per tile, how far the footprint of what a change of approximation enters differs from
    /// that of what it takes out (lx), and that summed over the tiles' texels (lx · texels).
    /// Near the cells it changes, a finer or coarser cut lights texels differently, and a
    /// fresh bake holds the new cut: that difference is error until the change is applied.
    fn approximation_change(&self, c: &SelectionChange) -> (Vec<f32>, f64) {
        let mut diff = vec![0.0f32; self.tiles.tiles.len()];
        for &n in &c.left {
            if c.entered.contains(&n) {
                continue;
            }
            if let Some(f) = self.baked_footprint(n) {
                diff.iter_mut().zip(&f.0).for_each(|(d, v)| *d -= v);
            }
        }
        for &n in &c.entered {
            if c.left.contains(&n) || self.baked.contains_key(&n) {
                continue;
            }
            let f = self.entering_footprint(n);
            diff.iter_mut().zip(&f.0).for_each(|(d, v)| *d += v);
        }
        diff.iter_mut().for_each(|d| *d = d.abs());
        let mass = self.tiles.mass(&diff);
        (diff, mass)
    }

    /// A selection update: one group of changes as one batch. The group's nodes that are
    /// selected once its changes have happened in order are baked with their current lights;
    /// everything else it names is taken out. A node entered by one change and left by a
    /// later one costs nothing.
    fn apply_group(&mut self, group: ChangeGroup, report: &mut UpdateReport) {
        let mut selected: BTreeSet<NodeRef> = group
            .nodes
            .iter()
            .filter(|n| self.baked.contains_key(n))
            .copied()
            .collect();
        for (_, c) in &group.changes {
            for n in &c.left {
                selected.remove(n);
            }
            selected.extend(c.entered.iter().copied());
        }
        let mut batch = Vec::new();
        for &n in &group.nodes {
            self.invalid.remove(&n);
            if selected.contains(&n) {
                let lights = self.current_lights(n);
                self.rebake(n, lights, &mut batch, report);
            } else {
                self.take_out(n, &mut batch, report);
            }
        }
        self.submit(batch, report);
    }

    /// One whole update's lights, for the step's batch.
    fn submit(&mut self, batch: Vec<BatchEntry>, report: &mut UpdateReport) {
        self.step_batch.extend(batch);
        report.updates += 1;
    }

    /// Accumulates the step's batch, its re-powered lights and its differential
    /// re-evaluations, and applies what leaves or is re-powered from recorded terms; keeps
    /// the terms the evaluations of current lights record.
    fn flush(&mut self, report: &mut UpdateReport) -> Result<(), String> {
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

    fn count_by_object(&mut self, counts: &[u64]) {
        if self.evaluations_by_object.len() < counts.len() {
            self.evaluations_by_object.resize(counts.len(), 0);
        }
        for (total, n) in self.evaluations_by_object.iter_mut().zip(counts) {
            *total += n;
        }
    }

    /// Bytes held by recorded contributions ([`contribution`]), and the budget.
    pub fn contribution_bytes(&self) -> (usize, usize) {
        (self.contributions.used(), self.contributions.limit())
    }

    /// Texel-light pairs evaluated so far on each object's texels (indexed by object id;
    /// CPU backend): the counter that shows an edit's work stays where the edit is.
    pub fn evaluations_by_object(&self) -> &[u64] {
        &self.evaluations_by_object
    }

    /// Whether the current scene's bounds give another octree root cube than the clusters'.
    fn root_cube_moved(&self) -> bool {
        let b = self.store.state().bounds();
        root_cube(b.min, b.max) != self.clusters.octree().root()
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
        *self.clusters_mut() = clusters;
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
