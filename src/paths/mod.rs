//! Particle paths (paper Sections 3.3 and 4.2): all the light energy in the system.
//!
//! Every emitter (light or emissive object) sends a fixed number of quasi-Monte Carlo paths,
//! each carrying the same luminous energy `p` ([`qmc`], [`emitter`]). At every surface hit
//! a path leaves a [`Vertex`]; hits up to the bounce limit are VPLs (flux = path power ×
//! albedo) for the clustering. The [`PathStore`] keeps them compactly with object→path links,
//! and after an edit brings them, in budgeted slices, to exactly what a fresh trace of the
//! new scene gives, reporting what changed as [`VplDelta`]s ([`validate`]).
//!
//! One concept: the path store, its VPLs and the object → path links that validation reads;
//! the walk, the emitters, the profiles and the QMC numbers are in their own modules.

pub mod emitter;
pub mod profile;
pub mod qmc;
mod validate;
pub mod walk;

pub use emitter::{Emitter, EmitterId};
pub use validate::{AbsoluteChange, EmitterChange, ValidationReport};

use crate::scene::{ObjectId, SceneState};
use crate::trace::SceneBvh;
use glam::Vec3;
use qmc::PathSampler;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use walk::{RayCount, SegmentStart, TraceScene};

/// How many bounces of indirect light paths carry.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Bounces {
    /// Exactly this many VPL generations (0 = direct light only), at most [`qmc::MAX_HITS`].
    Fixed(u32),
    /// As many as carry at least `threshold` of the emitted energy in the brightest channel
    /// of the most reflective material: bounce k carries at most ρ_max^(k+1). A scene of
    /// black surfaces gets none.
    Auto { threshold: f32 },
}

/// Settings of the particle tracing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PathSettings {
    /// Paths over all emitters when the store is first traced; later emitters get paths at
    /// the same energy per path.
    pub paths: u32,
    pub bounces: Bounces,
}

impl Default for PathSettings {
    fn default() -> Self {
        PathSettings {
            paths: 100_000,
            bounces: Bounces::Auto { threshold: 1e-3 },
        }
    }
}

impl PathSettings {
    /// VPL generations in `state`.
    pub fn bounces_in(&self, state: &SceneState) -> usize {
        match self.bounces {
            Bounces::Fixed(n) => (n as usize).min(qmc::MAX_HITS),
            Bounces::Auto { threshold } => {
                let rho = state
                    .objects
                    .values()
                    .flat_map(|o| o.materials.iter())
                    .filter_map(|m| state.materials.get(m))
                    .map(|m| m.albedo.clamp(Vec3::ZERO, Vec3::ONE).max_element())
                    .fold(0.0f32, f32::max);
                if rho <= 0.0 {
                    0
                } else if rho >= 1.0 || threshold.is_nan() || threshold <= 0.0 {
                    qmc::MAX_HITS
                } else {
                    // Largest B with ρ^B ≥ threshold.
                    let b = (threshold.ln() / rho.ln()).floor() as usize;
                    b.clamp(1, qmc::MAX_HITS)
                }
            }
        }
    }
}

/// One surface hit of a path. The first `bounces` hits of a path with non-zero flux are VPLs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vertex {
    pub position: Vec3,
    /// Geometric normal facing the side the path arrived from.
    pub normal: Vec3,
    /// Length of the segment that arrived here (directions are unit length).
    pub t: f32,
    pub object: ObjectId,
    pub triangle: u32,
    /// Reflected flux (RGB, lm): the arriving power times the albedo of the side hit.
    pub flux: Vec3,
    /// Russian roulette probability at this hit (luminance of the albedo).
    pub albedo: f32,
}

impl Vertex {
    fn same_bits(&self, o: &Vertex) -> bool {
        let bits = |v: &Vertex| {
            [
                v.position.x,
                v.position.y,
                v.position.z,
                v.normal.x,
                v.normal.y,
                v.normal.z,
                v.t,
                v.flux.x,
                v.flux.y,
                v.flux.z,
                v.albedo,
            ]
            .map(f32::to_bits)
        };
        self.object == o.object && self.triangle == o.triangle && bits(self) == bits(o)
    }

    /// Whether the path arrives at the same place (so a change is one of flux only).
    fn same_place(&self, o: &Vertex) -> bool {
        self.object == o.object
            && self.triangle == o.triangle
            && self.position.to_array().map(f32::to_bits) == o.position.to_array().map(f32::to_bits)
    }
}

/// How a path ended after its last stored hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PathEnd {
    /// The last segment left the scene.
    Escaped,
    /// Russian roulette (or a black surface) absorbed it.
    Absorbed,
    /// It would have continued but reached the hit limit.
    Capped,
}

/// Where a path's vertices live in its emitter's arena.
#[derive(Clone, Copy, Debug)]
struct Span {
    start: u32,
    len: u8,
    cap: u8,
    end: PathEnd,
}

/// A path, named by its emitter and index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PathRef {
    pub emitter: EmitterId,
    pub path: u32,
}

/// What the balancing metric needs from the segment that left a VPL (paper Section 5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Continuation {
    /// The path was not scattered here (absorbed or at the bounce limit).
    NotScattered,
    /// Scattered and left the scene.
    Escaped,
    /// Scattered and hit a surface `distance` away whose albedo (luminance) is `albedo`.
    Hit { distance: f32, albedo: f32 },
}

/// One VPL: a stored hit below the bounce limit with non-zero flux.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vpl {
    pub path: PathRef,
    /// 0 for the first surface a path meets.
    pub bounce: u8,
    pub position: Vec3,
    pub normal: Vec3,
    pub flux: Vec3,
    /// Luminance of the surface's albedo (the path's Russian-roulette probability here):
    /// with Russian roulette keeping a path's luminous energy, the VPL's share of it —
    /// what weighs it among its neighbours in a cluster's shape, whatever the emitter's
    /// power.
    pub reflectance: f32,
    pub object: ObjectId,
    pub triangle: u32,
    pub continuation: Continuation,
}

/// A change of the VPL set, for the clustering to consume. `Removed` and the `old` of
/// `Changed` carry exactly the values that were added before, so aggregates can subtract them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VplDelta {
    Removed(Vpl),
    Added(Vpl),
    /// Same place, other flux or continuation.
    Changed {
        old: Vpl,
        new: Vpl,
    },
}

/// The paths of one emitter, in one arena.
#[derive(Clone, Debug)]
struct EmitterPaths {
    emitter: Emitter,
    /// Luminous energy per path (lm): flux / number of paths.
    energy: f64,
    spans: Vec<Span>,
    vertices: Vec<Vertex>,
    /// Arena slots no span uses any more (compacted when they are half of it).
    dead: usize,
}

impl EmitterPaths {
    fn count(&self) -> u32 {
        self.spans.len() as u32
    }

    fn vertices_of(&self, path: u32) -> &[Vertex] {
        let s = self.spans[path as usize];
        &self.vertices[s.start as usize..s.start as usize + s.len as usize]
    }

    fn end_of(&self, path: u32) -> PathEnd {
        self.spans[path as usize].end
    }

    fn push(&mut self, vertices: &[Vertex], end: PathEnd) {
        let start = self.vertices.len() as u32;
        self.vertices.extend_from_slice(vertices);
        self.spans.push(Span {
            start,
            len: vertices.len() as u8,
            cap: vertices.len() as u8,
            end,
        });
    }

    fn replace(&mut self, path: u32, vertices: &[Vertex], end: PathEnd) {
        let s = &mut self.spans[path as usize];
        s.end = end;
        if vertices.len() <= s.cap as usize {
            let at = s.start as usize;
            self.vertices[at..at + vertices.len()].copy_from_slice(vertices);
            s.len = vertices.len() as u8;
            return;
        }
        self.dead += s.cap as usize;
        s.start = self.vertices.len() as u32;
        s.len = vertices.len() as u8;
        s.cap = vertices.len() as u8;
        self.vertices.extend_from_slice(vertices);
        if self.dead * 2 > self.vertices.len() {
            self.compact();
        }
    }

    fn truncate_paths(&mut self, count: u32) {
        for s in &self.spans[count as usize..] {
            self.dead += s.cap as usize;
        }
        self.spans.truncate(count as usize);
        if self.dead * 2 > self.vertices.len() {
            self.compact();
        }
    }

    fn compact(&mut self) {
        let mut vertices = Vec::with_capacity(self.vertices.len() - self.dead);
        for s in &mut self.spans {
            let at = s.start as usize;
            s.start = vertices.len() as u32;
            vertices.extend_from_slice(&self.vertices[at..at + s.len as usize]);
            s.cap = s.len;
        }
        self.vertices = vertices;
        self.dead = 0;
    }
}

/// How many paths each emitter has and the energy per path they were allocated at. A store
/// traced with the allocation of another gives the same paths, which is how a validated store
/// is compared with a fresh trace.
#[derive(Clone, Debug, PartialEq)]
pub struct Allocation {
    pub energy_per_path: f64,
    pub counts: BTreeMap<EmitterId, u32>,
}

/// Work done by the store, cumulative since it was created.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct PathCounters {
    /// Paths traced from their emitter (new emitters, new allocations, full re-traces).
    pub paths_traced: u64,
    /// Stored paths whose suffix was traced again after an edit.
    pub paths_retraced: u64,
    /// Stored paths walked by validation (checked, re-weighted or re-traced).
    pub paths_walked: u64,
    /// Rays cast from emitters.
    pub emission_rays: u64,
    /// Rays cast from surfaces (indirect light).
    pub bounce_rays: u64,
    /// Stored segments tested against the bounds of changed objects.
    pub segments_tested: u64,
    /// Of those, the ones that met the bounds and were intersected exactly.
    pub exact_tests: u64,
    pub vpls_added: u64,
    pub vpls_removed: u64,
    pub vpls_changed: u64,
}

impl PathCounters {
    /// Rays cast in total.
    pub fn rays(&self) -> u64 {
        self.emission_rays + self.bounce_rays
    }

    fn add_rays(&mut self, r: RayCount) {
        self.emission_rays += r.emission;
        self.bounce_rays += r.bounce;
    }
}

/// Memory the store holds, in bytes.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PathMemory {
    pub paths: u64,
    pub vertices: u64,
    pub vpls: u64,
    /// Bytes per path record (span), per stored vertex, and for the object→path links.
    pub path_bytes: u64,
    pub vertex_bytes: u64,
    pub link_bytes: u64,
}

/// All particle paths of a scene, kept valid across edits.
pub struct PathStore {
    settings: PathSettings,
    energy_per_path: f64,
    state: Arc<SceneState>,
    bvh: Arc<SceneBvh>,
    bounces: usize,
    emitters: BTreeMap<EmitterId, EmitterPaths>,
    /// Per emitter the store started with, the path count it was given then: the count it
    /// keeps while its energy per path stays near the store's ([`PathStore::count_for`]).
    base_counts: BTreeMap<EmitterId, u32>,
    /// Object → paths with a hit on it (may hold stale or repeated entries; they are
    /// filtered whenever the list is read).
    links: HashMap<ObjectId, Vec<PathRef>>,
    /// Per object, the length at which its links are compacted next ([`Self::compact_links`]).
    link_compact_at: HashMap<ObjectId, usize>,
    pending: Option<validate::Pending>,
    counters: PathCounters,
}

impl PathStore {
    /// Traces every path of `state` with the allocation the settings imply.
    pub fn trace(state: Arc<SceneState>, bvh: Arc<SceneBvh>, settings: PathSettings) -> PathStore {
        Self::trace_with(state, bvh, settings, None)
    }

    /// Traces every path of `state`; with an allocation, each emitter it names gets exactly
    /// its count at its energy per path.
    pub fn trace_with(
        state: Arc<SceneState>,
        bvh: Arc<SceneBvh>,
        settings: PathSettings,
        allocation: Option<&Allocation>,
    ) -> PathStore {
        let emitters = emitter_set(&state, &bvh, None);
        let total: f64 = emitters.values().map(|e| e.flux).sum();
        let energy_per_path = match allocation {
            Some(a) => a.energy_per_path,
            None if total > 0.0 => total / settings.paths.max(1) as f64,
            None => 0.0,
        };
        let mut store = PathStore {
            settings,
            energy_per_path,
            bounces: settings.bounces_in(&state),
            state,
            bvh,
            emitters: BTreeMap::new(),
            base_counts: BTreeMap::new(),
            links: HashMap::new(),
            link_compact_at: HashMap::new(),
            pending: None,
            counters: PathCounters::default(),
        };
        for (id, emitter) in emitters {
            let base = match allocation {
                Some(a) => a.counts.get(&id).copied(),
                None => Some(store.allocate(emitter.flux)),
            };
            if let Some(b) = base {
                store.base_counts.insert(id, b);
            }
            let count = store.count_for(base, emitter.flux);
            let paths = store.trace_emitter(&emitter, count);
            store.emitters.insert(id, paths);
        }
        store.counters.paths_traced = store.emitters.values().map(|e| e.count() as u64).sum();
        store
    }

    /// The path count of an emitter of `flux` lm with base count `base` (the count it was
    /// given when the store started; None for an emitter added since): the base while the
    /// energy per path stays within a factor of two of the store's, otherwise
    /// [`PathStore::allocate`]. A function of the current flux alone, not of the powers the
    /// emitter passed through, so a store validated after any edit history holds the counts
    /// a fresh trace of the final scene with the same allocation gives.
    fn count_for(&self, base: Option<u32>, flux: f64) -> u32 {
        let p = self.energy_per_path;
        match base {
            Some(b)
                if b > 0 && p > 0.0 && {
                    let per_path = flux / b as f64;
                    per_path >= p / 2.0 && per_path <= p * 2.0
                } =>
            {
                b
            }
            _ => self.allocate(flux),
        }
    }

    /// Paths for an emitter of `flux` lm at the store's energy per path.
    fn allocate(&self, flux: f64) -> u32 {
        if flux.is_nan() || flux <= 0.0 {
            return 0;
        }
        if self.energy_per_path <= 0.0 {
            return self.settings.paths.max(1);
        }
        (flux / self.energy_per_path)
            .round()
            .clamp(1.0, u32::MAX as f64 / 2.0) as u32
    }

    fn trace_scene(&self) -> TraceScene<'_> {
        TraceScene {
            state: &self.state,
            bvh: &self.bvh,
            hit_limit: self.bounces.max(1),
        }
    }

    /// Traces paths `0..count` of an emitter in parallel.
    fn trace_emitter(&mut self, emitter: &Emitter, count: u32) -> EmitterPaths {
        let energy = if count > 0 {
            emitter.flux / count as f64
        } else {
            0.0
        };
        let mut paths = EmitterPaths {
            emitter: emitter.clone(),
            energy,
            spans: Vec::with_capacity(count as usize),
            vertices: Vec::new(),
            dead: 0,
        };
        let traced = self.trace_paths(emitter, energy, 0..count);
        for (i, (vertices, end, rays)) in traced.into_iter().enumerate() {
            self.counters.add_rays(rays);
            self.link(emitter.id, i as u32, &[], &vertices);
            paths.push(&vertices, end);
        }
        paths
    }

    fn trace_paths(
        &self,
        emitter: &Emitter,
        energy: f64,
        range: std::ops::Range<u32>,
    ) -> Vec<(Vec<Vertex>, PathEnd, RayCount)> {
        let scene = self.trace_scene();
        let seed = emitter.id.seed();
        range
            .into_par_iter()
            .map(|i| {
                let sampler = PathSampler::new(seed, i);
                let e = emitter.emit(&sampler);
                let mut out = Vec::new();
                let mut rays = RayCount::default();
                let end = walk::trace_from(
                    &scene,
                    &sampler,
                    SegmentStart {
                        hit: 0,
                        origin: e.origin,
                        direction: e.direction,
                        power: initial_power(energy, e.chroma),
                        window: e.window,
                    },
                    &mut out,
                    &mut rays,
                );
                (out, end, rays)
            })
            .collect()
    }

    /// Records links for the objects a path meets now that it did not meet before.
    fn link(&mut self, emitter: EmitterId, path: u32, before: &[Vertex], after: &[Vertex]) {
        for (k, v) in after.iter().enumerate() {
            let seen_now = after[..k].iter().any(|w| w.object == v.object);
            let seen_before = before.iter().any(|w| w.object == v.object);
            if !seen_now && !seen_before {
                self.links
                    .entry(v.object)
                    .or_default()
                    .push(PathRef { emitter, path });
            }
        }
    }

    /// Compacts the links of every object whose list has doubled since it was last
    /// compacted (at least 1024 entries): repeated entries and paths that no longer meet the
    /// object go. A path whose hits on an unchanged object come and go (a box moved back and
    /// forth re-routes it) adds an entry each time it comes back; without this a server's
    /// links grew by about 1.4 kB per edit on the Cornell box for ever (found in a 600 s
    /// soak). Amortized O(1) per link; call only while every path is stored.
    pub(crate) fn compact_links(&mut self) {
        let due: Vec<ObjectId> = self
            .links
            .iter()
            .filter(|(o, refs)| refs.len() > self.link_compact_at.get(o).copied().unwrap_or(1024))
            .map(|(&o, _)| o)
            .collect();
        for object in due {
            let Some(refs) = self.take_live_links(object) else {
                continue;
            };
            self.link_compact_at
                .insert(object, (2 * refs.len()).max(1024));
            self.links.insert(object, refs);
        }
    }

    /// Takes an object's links out, without repeats and without paths that no longer meet
    /// it (sorted).
    pub(crate) fn take_live_links(&mut self, object: ObjectId) -> Option<Vec<PathRef>> {
        let mut refs = self.links.remove(&object)?;
        refs.sort_unstable();
        refs.dedup();
        refs.retain(|r| {
            self.path(*r)
                .is_some_and(|(v, _)| v.iter().any(|x| x.object == object))
        });
        Some(refs)
    }

    /// The scene state the store is (being) validated against.
    pub fn state(&self) -> &Arc<SceneState> {
        &self.state
    }

    pub fn bvh(&self) -> &Arc<SceneBvh> {
        &self.bvh
    }

    pub fn settings(&self) -> &PathSettings {
        &self.settings
    }

    /// VPL generations in the current state.
    pub fn bounces(&self) -> usize {
        self.bounces
    }

    pub fn counters(&self) -> PathCounters {
        self.counters
    }

    /// The energy per path and the base counts ([`PathStore::count_for`]): a store traced
    /// with it gives the same paths as this one.
    pub fn allocation(&self) -> Allocation {
        Allocation {
            energy_per_path: self.energy_per_path,
            counts: self.base_counts.clone(),
        }
    }

    pub fn emitter_ids(&self) -> impl Iterator<Item = EmitterId> + '_ {
        self.emitters.keys().copied()
    }

    pub fn emitter(&self, id: EmitterId) -> Option<&Emitter> {
        self.emitters.get(&id).map(|e| &e.emitter)
    }

    /// Paths of an emitter and the luminous energy each carries.
    pub fn paths_of(&self, id: EmitterId) -> Option<(u32, f64)> {
        self.emitters.get(&id).map(|e| (e.count(), e.energy))
    }

    /// Stored hits of one path and how it ended.
    pub fn path(&self, p: PathRef) -> Option<(&[Vertex], PathEnd)> {
        let e = self.emitters.get(&p.emitter)?;
        (p.path < e.count()).then(|| (e.vertices_of(p.path), e.end_of(p.path)))
    }

    pub fn path_count(&self) -> u64 {
        self.emitters.values().map(|e| e.count() as u64).sum()
    }

    /// The VPLs of one path.
    pub fn vpls_of(&self, p: PathRef) -> Vec<Vpl> {
        match self.path(p) {
            Some((vertices, end)) => path_vpls(p, vertices, end, self.bounces),
            None => Vec::new(),
        }
    }

    /// Every VPL, emitter by emitter, path by path.
    pub fn vpls(&self) -> impl Iterator<Item = Vpl> + '_ {
        self.emitters.iter().flat_map(move |(&id, e)| {
            (0..e.count()).flat_map(move |path| {
                path_vpls(
                    PathRef { emitter: id, path },
                    e.vertices_of(path),
                    e.end_of(path),
                    self.bounces,
                )
            })
        })
    }

    /// Σ VPL flux per bounce (RGB, lm), for energy checks.
    pub fn flux_by_bounce(&self) -> Vec<glam::DVec3> {
        let mut out = vec![glam::DVec3::ZERO; self.bounces];
        for v in self.vpls() {
            out[v.bounce as usize] += v.flux.as_dvec3();
        }
        out
    }

    pub fn memory(&self) -> PathMemory {
        let paths = self.path_count();
        let vertices: u64 = self
            .emitters
            .values()
            .map(|e| e.vertices.len() as u64)
            .sum();
        let links: u64 = self.links.values().map(|l| l.len() as u64).sum();
        PathMemory {
            paths,
            vertices,
            vpls: self.vpls().count() as u64,
            path_bytes: paths * std::mem::size_of::<Span>() as u64,
            vertex_bytes: vertices * std::mem::size_of::<Vertex>() as u64,
            link_bytes: links * std::mem::size_of::<PathRef>() as u64,
        }
    }

    /// The first difference from another store, path for path and bit for bit (None when
    /// they hold the same paths).
    pub fn difference(&self, other: &PathStore) -> Option<String> {
        if self.bounces != other.bounces {
            return Some(format!("bounces {} vs {}", self.bounces, other.bounces));
        }
        let ids: Vec<_> = self.emitters.keys().collect();
        let other_ids: Vec<_> = other.emitters.keys().collect();
        if ids != other_ids {
            return Some(format!("emitters {ids:?} vs {other_ids:?}"));
        }
        for (id, a) in &self.emitters {
            let b = &other.emitters[id];
            if a.count() != b.count() || a.energy.to_bits() != b.energy.to_bits() {
                return Some(format!(
                    "{id}: {} paths of {} lm vs {} of {} lm",
                    a.count(),
                    a.energy,
                    b.count(),
                    b.energy
                ));
            }
            for path in 0..a.count() {
                let (va, vb) = (a.vertices_of(path), b.vertices_of(path));
                let same = va.len() == vb.len() && va.iter().zip(vb).all(|(x, y)| x.same_bits(y));
                if !same || a.end_of(path) != b.end_of(path) {
                    return Some(format!(
                        "{id} path {path}: {va:?} ({:?}) vs {vb:?} ({:?})",
                        a.end_of(path),
                        b.end_of(path)
                    ));
                }
            }
        }
        None
    }
}

/// RGB power of a path of luminous energy `energy` and colour `chroma` (luminance 1).
fn initial_power(energy: f64, chroma: Vec3) -> Vec3 {
    chroma * energy as f32
}

/// The VPLs of a path: its first `bounces` hits that reflect any light.
fn path_vpls(path: PathRef, vertices: &[Vertex], end: PathEnd, bounces: usize) -> Vec<Vpl> {
    let mut out = Vec::new();
    for (k, v) in vertices.iter().enumerate().take(bounces) {
        if v.flux.max_element() <= 0.0 {
            continue;
        }
        let continuation = match vertices.get(k + 1) {
            Some(next) => Continuation::Hit {
                distance: next.t,
                albedo: next.albedo,
            },
            None if end == PathEnd::Escaped => Continuation::Escaped,
            None => Continuation::NotScattered,
        };
        out.push(Vpl {
            path,
            bounce: k as u8,
            position: v.position,
            normal: v.normal,
            flux: v.flux,
            reflectance: v.albedo,
            object: v.object,
            triangle: v.triangle,
            continuation,
        });
    }
    out
}

/// Builds the emitters of `state`, reusing those of `previous` whose light, object and
/// materials are unchanged.
fn emitter_set(
    state: &SceneState,
    bvh: &SceneBvh,
    previous: Option<(&SceneState, &BTreeMap<EmitterId, EmitterPaths>)>,
) -> BTreeMap<EmitterId, Emitter> {
    let bounds = scene_box(bvh);
    let mut out = BTreeMap::new();
    for (&id, light) in state.lights.iter() {
        let key = EmitterId::Light(id);
        let reused = previous.and_then(|(old, paths)| {
            let same_light = old.lights.get(&id).is_some_and(|l| Arc::ptr_eq(l, light));
            let directional = matches!(
                light.aperture,
                crate::scene::light::Aperture::Directional { .. }
            );
            (same_light && !directional)
                .then(|| paths.get(&key).map(|p| p.emitter.clone()))
                .flatten()
        });
        if let Some(e) = reused.or_else(|| Emitter::of_light(id, light, bounds)) {
            out.insert(key, e);
        }
    }
    for (&id, object) in state.objects.iter() {
        let emissive = object
            .materials
            .iter()
            .filter_map(|m| state.materials.get(m))
            .any(|m| m.is_emissive());
        if !emissive {
            continue;
        }
        let key = EmitterId::Surface(id);
        let reused = previous.and_then(|(old, paths)| {
            let same_object = old.objects.get(&id).is_some_and(|o| Arc::ptr_eq(o, object));
            let same_materials = object.materials.iter().all(|m| {
                match (old.materials.get(m), state.materials.get(m)) {
                    (Some(a), Some(b)) => Arc::ptr_eq(a, b),
                    _ => false,
                }
            });
            (same_object && same_materials)
                .then(|| paths.get(&key).map(|p| p.emitter.clone()))
                .flatten()
        });
        if let Some(e) = reused.or_else(|| Emitter::of_surface(id, state)) {
            out.insert(key, e);
        }
    }
    out
}

/// World box of all instances (from the top-level BVH: no pass over vertices).
fn scene_box(bvh: &SceneBvh) -> (Vec3, Vec3) {
    if bvh.instances.is_empty() || bvh.tlas.nodes.is_empty() {
        return (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    }
    let b = bvh.tlas.nodes[0].aabb;
    (b.min.into(), b.max.into())
}
