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
//!
//! The engine's methods are spread by concern: this file holds its state, construction,
//! edits and convergence; [`schedule`](self::schedule) the step and the order of updates;
//! `update` what an update subtracts and adds; `weights` the footprints, the estimate and
//! the weights that order updates; `preview` the moved-object preview; [`estimate`] the
//! per-tile error arithmetic; `probe` lux at points.

mod between;
pub mod estimate;
mod preview;
mod probe;
mod relayout;
mod schedule;
mod update;
mod weights;
pub use probe::{LightProbe, LightmapProbe, Placement, ProbeRefusal, ProbeSettings};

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

/// The share of validation updates (Equation 2, t = 0.1) at relative invalid flux `r`.
pub fn validation_share(r: f64) -> f64 {
    let t: f64 = 0.1;
    r.clamp(0.0, 1.0).powf(0.5f64.ln() / t.ln()).max(0.5)
}

/// An update waiting in a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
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

/// The two samplings of the atlas that footprints are taken on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sampling {
    /// 4 samples a tile: the visible weight that orders updates. Denser samples weigh
    /// broad, costly nodes higher and made every edit's 90% point come later (an added light
    /// in the cornell bench at 0.6× the speed), so the order keeps the sampling it was tuned
    /// with.
    Order,
    /// Up to 1,024 a tile ([`estimate`]): the streamed error estimate and the states kept
    /// between old and new ([`between`]).
    Estimate,
}

/// Footprints kept between steps, per sampling, and the changed geometry both use.
#[derive(Default)]
struct FootprintCache {
    order: SampledFootprints,
    estimate: SampledFootprints,
    /// Changed geometry between an older epoch and the current one.
    geometry: HashMap<EpochId, Arc<ChangedGeometry>>,
}

impl FootprintCache {
    fn of(&mut self, s: Sampling) -> &mut SampledFootprints {
        match s {
            Sampling::Order => &mut self.order,
            Sampling::Estimate => &mut self.estimate,
        }
    }

    fn both(&mut self) -> [&mut SampledFootprints; 2] {
        [&mut self.order, &mut self.estimate]
    }

    fn forget(&mut self, node: NodeRef) {
        self.both().into_iter().for_each(|c| c.forget(node));
    }

    /// `node` now has its current lights baked: what was the footprint of them entering
    /// is the footprint of what it baked (computed once, not again after the update).
    fn baked_as_entering(&mut self, node: NodeRef) {
        for c in self.both() {
            let entering = c.entering.remove(&node);
            c.forget(node);
            if let Some(f) = entering {
                c.baked.insert(node, f);
            }
        }
    }
}

/// The footprints of one sampling.
#[derive(Default)]
struct SampledFootprints {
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
}

impl SampledFootprints {
    fn forget(&mut self, node: NodeRef) {
        self.baked.remove(&node);
        self.entering.remove(&node);
        self.changed.remove(&node);
        self.changed_shown.remove(&node);
        self.relight.remove(&node);
    }
}

/// What building or stepping an engine can fail with.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The scene's lightmap atlas could not be built (settings, sizes).
    #[error("lightmap atlas: {0}")]
    Atlas(#[from] crate::atlas::AtlasError),
    /// The virtual-light octree refused the scene's VPLs.
    #[error("clusters: {0}")]
    Clusters(#[from] crate::cluster::octree::OctreeError),
    /// The accumulation backend failed (a device lost, a buffer it could not map).
    #[error("accumulation backend: {0}")]
    Backend(#[from] crate::accumulate::DeviceError),
    /// [`Engine::run_to_convergence`] ran out of steps.
    #[error("not converged after {steps} steps")]
    NotConverged { steps: usize },
    /// [`Engine::restrict_to`] on an engine that has baked.
    #[error("shard: {0}")]
    Shard(String),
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
    /// Texel-light pairs evaluated without a shadow ray: nothing can stand between them.
    pub texel_light_unoccluded: u64,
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
    /// Updates a step applied beyond its budget, in the same whole state as one it chose,
    /// because they bring back samples that one took outside [old, new] ([`between`]).
    pub kept_between: u64,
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
    /// The estimate's samples, and the coarser ones of the order ([`Sampling`]).
    tiles: Tiles,
    order_tiles: Tiles,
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
    /// What share of a visibility footprint stale nodes' updates turn out to change.
    visibility: between::Calibration,
    /// Whether steps keep their whole states between the old and the new lightmap
    /// ([`between`]; [`Engine::set_seamless`]).
    seamless: bool,
    /// Bumped at every atlas change ([`relayout`]).
    atlas_version: u64,
    /// The tiles this engine accumulates, where it is one shard of a bake
    /// ([`Engine::restrict_to`]); None: all of them.
    shard: Option<crate::atlas::shard::Shard>,
}

impl Engine {
    /// An engine on `scene` with nothing baked yet; `step` until `converged` bakes it.
    pub fn new(
        scene: Scene,
        settings: BakeSettings,
        backend: Backend,
    ) -> Result<Engine, EngineError> {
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
    ) -> Result<Engine, EngineError> {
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
    ) -> Result<Engine, EngineError> {
        let state = scene.current().clone();
        let tiles = Tiles::new(&atlas, estimate::SAMPLE_TARGET);
        let order_tiles = Tiles::new(&atlas, 0);
        let atlas_s = 0.0;
        let t = std::time::Instant::now();
        let store = PathStore::trace_with(state.clone(), bvh.clone(), settings.paths, allocation);
        let paths_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let mut clusters = Clusters::from_store(&store, settings.clusters)?;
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
            order_tiles,
            atlas_version: 0,
            shard: None,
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
            visibility: between::Calibration::new((0.01, 1.0)),
            seamless: true,
        })
    }

    /// Whether steps keep every whole state between the old and the new lightmap (on by
    /// default): a step then lands with each update it chooses the pending updates that
    /// bring back the estimate's samples that update took outside [old, new]
    /// ([`between`]). Off, a step applies its updates in order of visible error alone:
    /// states on the way can show holes or doubled light, and the first whole states come
    /// sooner. The converged lightmap is the same bit for bit either way; what a viewer sees
    /// on the way, and when, is not. Off, the estimate's visibility part is not calibrated
    /// either (the calibration measures what the between-keeping's steps did).
    pub fn set_seamless(&mut self, on: bool) {
        self.seamless = on;
    }

    /// The settings and backend the engine was built with: an engine on an uploaded scene
    /// is built with the same.
    pub fn settings_and_backend(&self) -> (&BakeSettings, &Backend) {
        (&self.settings, &self.backend)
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

    /// Makes this engine one shard of a bake: from now on it accumulates only `shard`'s
    /// tiles ([`crate::atlas::shard`]), which end bit for bit as one engine's, and leaves
    /// every other texel zero; the atlas it gains later is shared by the same rule. Only
    /// before anything is baked: an error after.
    pub fn restrict_to(&mut self, shard: crate::atlas::shard::Shard) -> Result<(), EngineError> {
        if !self.baked.is_empty() || !self.lightmap.is_zero() {
            return Err(EngineError::Shard(
                "an engine becomes a shard before it bakes anything".into(),
            ));
        }
        shard.restrict(&mut self.atlas);
        self.shard = Some(shard);
        Ok(())
    }

    /// Takes over shard `shard` from a snapshot of its sums ([`crate::sharding::snapshot`])
    /// instead of baking it again. This engine must have tracked the bake as
    /// [`Shard::NOTHING`](crate::atlas::shard::Shard::NOTHING) up to the very journal record
    /// the snapshot was taken at, and converged there: a converged engine holds every
    /// selected node's current lights under the current epoch whatever edits led there, so
    /// what it believes baked is what the snapshot's worker had baked, and the snapshot's
    /// sums are those lights' exact sum. `tiles` must be every tile the shard owns on this
    /// atlas, once each; anything else is refused and leaves the engine as it was.
    ///
    /// No record of terms survives: the tracking engine recorded none on these texels, so
    /// every light is evaluated again when it leaves, as one that did not fit the budget.
    pub fn resume_shard(
        &mut self,
        shard: crate::atlas::shard::Shard,
        tiles: &[crate::sharding::bus::TileSums],
    ) -> Result<(), EngineError> {
        use crate::atlas::shard::Shard;
        let refuse = |why: String| Err(EngineError::Shard(why));
        if self.shard != Some(Shard::NOTHING) || !self.converged() {
            return refuse("a shard resumes on an engine that tracked the bake, converged".into());
        }
        if shard == Shard::NOTHING {
            return refuse("resuming the shard that owns nothing".into());
        }
        let owned: std::collections::BTreeSet<_> = shard
            .tiles(&self.atlas)
            .into_iter()
            .map(|t| (t.page, t.x, t.y))
            .collect();
        let mut given = std::collections::BTreeSet::new();
        for t in tiles {
            let key = (t.tile.page, t.tile.x, t.tile.y);
            if !owned.contains(&key) || !given.insert(key) {
                return refuse(format!(
                    "tile ({}, {}) of page {} is not the shard's or comes twice",
                    t.tile.x, t.tile.y, t.tile.page
                ));
            }
            let page = &self.atlas.pages[t.tile.page as usize];
            let (x0, y0) = (
                t.tile.x * crate::lightmap::TILE_SIZE,
                t.tile.y * crate::lightmap::TILE_SIZE,
            );
            let size = crate::lightmap::TILE_SIZE;
            if t.width != size.min(page.width - x0)
                || t.height != size.min(page.height - y0)
                || t.sums.len() != (t.width * t.height) as usize
            {
                return refuse(format!(
                    "tile ({}, {}) of page {} is {}×{} on another layout",
                    t.tile.x, t.tile.y, t.tile.page, t.width, t.height
                ));
            }
        }
        if given.len() != owned.len() {
            return refuse(format!(
                "{} of the shard's {} tiles given",
                given.len(),
                owned.len()
            ));
        }
        for page in &mut self.atlas.pages {
            page.blocks = page.cut_blocks();
        }
        shard.restrict(&mut self.atlas);
        self.shard = Some(shard);
        for t in tiles {
            let written = self.lightmap.set_tile(t.tile, t.width, t.height, &t.sums);
            debug_assert!(written, "a checked tile fits");
        }
        for b in self.baked.values_mut() {
            b.terms.iter_mut().for_each(|t| *t = None);
        }
        // Footprints were sampled while no texel was this engine's.
        *self.footprints.lock().unwrap() = FootprintCache::default();
        Ok(())
    }

    /// Puts a tile another engine accumulated into this one's lightmap (the front of a
    /// sharded bake, whose own shard is [`crate::atlas::shard::Shard::NOTHING`]); false
    /// where this engine's atlas has no such tile yet (the edit that makes it not applied).
    pub fn write_tile(&mut self, t: &crate::sharding::bus::TileSums) -> bool {
        self.lightmap.set_tile(t.tile, t.width, t.height, &t.sums)
    }

    /// The tiles this engine accumulates, if it is one shard of a bake.
    pub fn shard(&self) -> Option<crate::atlas::shard::Shard> {
        self.shard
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
        let before = self.scene.current().clone();
        let state = self.scene.apply(edit)?;
        let plan = self.plan_atlas(&before, &state);
        self.store.update_scene(state.clone());
        self.epoch = Epoch::after(state, self.store.bvh().clone(), Some(&self.epoch));
        self.follow_atlas(plan);
        self.visibility.age();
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
            for c in cache.both() {
                c.changed.clear();
                c.changed_shown.clear();
            }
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

    /// Bytes held by recorded contributions ([`contribution`]), and the budget.
    pub fn contribution_bytes(&self) -> (usize, usize) {
        (self.contributions.used(), self.contributions.limit())
    }

    /// Texel-light pairs evaluated so far on each object's texels (indexed by object id;
    /// CPU backend): the counter that shows an edit's work stays where the edit is.
    pub fn evaluations_by_object(&self) -> &[u64] {
        &self.evaluations_by_object
    }

    /// Steps until converged (or `max_steps`); returns the steps taken.
    pub fn run_to_convergence(
        &mut self,
        budget: StepBudget,
        max_steps: usize,
    ) -> Result<usize, EngineError> {
        for k in 0..max_steps {
            if self.step(budget)?.converged {
                return Ok(k + 1);
            }
        }
        Err(EngineError::NotConverged { steps: max_steps })
    }
}
