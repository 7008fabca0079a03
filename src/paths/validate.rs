//! Path validation after an edit (paper Section 4.2).
//!
//! [`PathStore::update`] compares the new scene state with the one the paths were traced in
//! and queues only the work the change implies:
//! - an emitter whose shape changed (moved, re-aimed, other aperture or profile) has all its
//!   paths traced again; one whose power only changed has its paths' energy recomputed along
//!   the stored hits, without a ray;
//! - the object→path links give the paths that hit a moved, removed or re-materialed object
//!   at once, and they go first, weighted by the energy they carry;
//! - if any object was added or moved, every stored segment of every other path is tested
//!   against the new bounds of those objects, and where it meets them, against their exact
//!   geometry; a segment newly blocked is traced again from there. (Testing the *old* bounds
//!   is not needed: every stored hit records its object, so a segment that ended on a moved
//!   or removed object is known exactly, and one that did not is not changed by its removal.)
//!
//! [`PathStore::validate`] then works through the queue in slices of a given number of paths,
//! most invalid energy first, and reports the VPL deltas and the changed continuations.
//! Re-tracing a path's suffix uses the path's own QMC numbers, so the store converges to
//! exactly what a fresh trace of the new scene gives.
//!
//! One concept, the validation algorithm, with its bookkeeping of which paths an edit can
//! have changed; its steps share the per-round state, so it stays in one file.

use super::emitter::{luminance, EmitterId};
use super::qmc::PathSampler;
use super::walk::{self, RayCount, Scatter, SegmentStart, TraceScene};
use super::{
    emitter_set, initial_power, path_vpls, EmitterPaths, PathCounters, PathEnd, PathRef, PathStore,
    Vertex, Vpl, VplDelta,
};
use crate::scene::{ObjectId, SceneState};
use crate::trace::{Hit, Ray, SceneBvh};
use glam::Vec3;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

/// A segment whose end changed while the point it leaves from did not: the light-receiving
/// environment of the origin's cluster changed (the paper's absolute |Δ|).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AbsoluteChange {
    pub emitter: EmitterId,
    pub path: u32,
    /// The VPL the segment leaves from; None for the emission segment (the emitter's own
    /// direct virtual light).
    pub origin_bounce: Option<u8>,
    /// Where the segment leaves from.
    #[serde(skip)]
    pub position: Vec3,
    /// Luminous energy of the origin (lm): the path energy for the emitter, the VPL's flux.
    pub energy: f64,
}

/// How an emitter changed with an edit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EmitterChangeKind {
    Added,
    Removed,
    /// Moved, re-aimed or reshaped: every path is traced again.
    Reshaped,
    /// Only intensity or colour: paths are re-weighted.
    Rescaled,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EmitterChange {
    pub emitter: EmitterId,
    pub kind: EmitterChangeKind,
    /// Luminous flux before and after (lm).
    pub old_flux: f64,
    pub new_flux: f64,
}

/// What one validation slice did and found.
#[derive(Clone, Debug, Default)]
pub struct ValidationReport {
    pub deltas: Vec<VplDelta>,
    pub absolute: Vec<AbsoluteChange>,
    pub emitters: Vec<EmitterChange>,
    /// Work of this slice only.
    pub counters: PathCounters,
    /// Whether every path is now valid for the current scene.
    pub complete: bool,
    /// The emitters with a stored path this slice changed.
    pub changed_emitters: std::collections::BTreeSet<EmitterId>,
}

/// A changed object present in the new state, with its world box.
#[derive(Clone, Copy, Debug)]
struct ChangedBox {
    instance: usize,
    min: Vec3,
    max: Vec3,
}

/// Queued validation work of one emitter.
#[derive(Debug, Default)]
struct EmitterWork {
    /// Known invalid luminous energy (lm): the priority.
    invalid: f64,
    /// Every path is traced from its emitter again.
    retrace_all: bool,
    /// Every path is walked (power changed or objects moved or appeared).
    walk_all: bool,
    /// Paths at or above this index are new (placeholders): always traced.
    fresh_from: Option<u32>,
    /// Paths known to be affected, walked before the scan.
    first: Vec<u32>,
    scan_cursor: u32,
    /// Paths already handled in this round.
    done: Vec<u64>,
}

impl EmitterWork {
    fn has_work(&self) -> bool {
        self.retrace_all || self.walk_all || !self.first.is_empty() || self.fresh_from.is_some()
    }

    fn forced(&self, path: u32) -> bool {
        self.retrace_all || self.fresh_from.is_some_and(|f| path >= f)
    }

    fn take(&mut self, path: u32) -> bool {
        let (w, b) = ((path / 64) as usize, path % 64);
        if self.done.len() <= w {
            self.done.resize(w + 1, 0);
        }
        let fresh = self.done[w] & (1 << b) == 0;
        self.done[w] |= 1 << b;
        fresh
    }
}

/// Validation work in progress.
#[derive(Debug, Default)]
pub(super) struct Pending {
    /// Objects whose geometry changed since the paths were last fully valid.
    geometry: BTreeSet<ObjectId>,
    boxes: Vec<ChangedBox>,
    work: BTreeMap<EmitterId, EmitterWork>,
    /// Deltas found while queueing (removed emitters, bounce-limit changes), reported with
    /// the next slice.
    deltas: Vec<VplDelta>,
    emitters: Vec<EmitterChange>,
}

/// One path's validation outcome.
struct Walked {
    path: PathRef,
    vertices: Vec<Vertex>,
    end: PathEnd,
    retraced: bool,
    rays: RayCount,
    tests: u64,
    exact: u64,
}

impl PathStore {
    /// Builds the hierarchy of `state` (reusing mesh BVHs) and queues its validation.
    pub fn update_scene(&mut self, state: Arc<SceneState>) {
        let bvh = Arc::new(SceneBvh::build(&state, Some(&self.bvh)));
        self.update(state, bvh);
    }

    /// Queues the validation of every path for a new scene state. Work still queued for an
    /// earlier state is merged (conservatively: the union of the changes is validated).
    pub fn update(&mut self, state: Arc<SceneState>, bvh: Arc<SceneBvh>) {
        let old_state = std::mem::replace(&mut self.state, state);
        self.bvh = bvh;
        let mut pending = self.pending.take().unwrap_or_default();
        // Paths handled in an interrupted round are walked again against the merged change.
        for w in pending.work.values_mut() {
            w.done.clear();
            w.scan_cursor = 0;
        }
        let (geometry, materials) = object_changes(&old_state, &self.state);
        pending.geometry.extend(geometry);
        let index: HashMap<ObjectId, usize> = self
            .bvh
            .instances
            .iter()
            .enumerate()
            .map(|(i, inst)| (inst.object, i))
            .collect();
        pending.boxes = pending
            .geometry
            .iter()
            .filter_map(|o| index.get(o))
            .map(|&i| {
                let b = self.bvh.instance_bounds(i);
                ChangedBox {
                    instance: i,
                    min: b.min.into(),
                    max: b.max.into(),
                }
            })
            .collect();

        if self.energy_per_path <= 0.0 {
            let new = emitter_set(&self.state, &self.bvh, None);
            let total: f64 = new.values().map(|e| e.flux).sum();
            if total > 0.0 {
                self.energy_per_path = total / self.settings.paths.max(1) as f64;
            }
        }
        self.update_emitters(&old_state, &mut pending);
        self.update_bounces(&mut pending);

        // Paths with hits on changed objects, most energy first.
        let touched: BTreeSet<ObjectId> = pending
            .geometry
            .iter()
            .chain(materials.iter())
            .copied()
            .collect();
        for object in touched {
            let Some(refs) = self.take_live_links(object) else {
                continue;
            };
            for r in &refs {
                let energy = self.emitters[&r.emitter].energy;
                let w = pending.work.entry(r.emitter).or_default();
                w.invalid += energy;
                w.first.push(r.path);
            }
            if self.state.objects.contains_key(&object) {
                self.links.insert(object, refs);
            }
        }
        if !pending.boxes.is_empty() {
            for &id in self.emitters.keys() {
                pending.work.entry(id).or_default().walk_all = true;
            }
        }
        pending.work.retain(|id, w| {
            let count = self.emitters.get(id).map_or(0, |e| e.count());
            w.first.retain(|&p| p < count);
            w.first.retain(|&p| p < count);
            w.has_work()
        });
        let nothing_to_do =
            pending.work.is_empty() && pending.deltas.is_empty() && pending.emitters.is_empty();
        self.pending = (!nothing_to_do).then_some(pending);
    }

    /// Replaces the emitter set with that of the current state, queueing what each change
    /// implies.
    fn update_emitters(&mut self, old_state: &SceneState, pending: &mut Pending) {
        let new = emitter_set(&self.state, &self.bvh, Some((old_state, &self.emitters)));
        let removed: Vec<EmitterId> = self
            .emitters
            .keys()
            .filter(|id| !new.contains_key(id))
            .copied()
            .collect();
        for id in removed {
            let paths = self.emitters.remove(&id).unwrap();
            for path in 0..paths.count() {
                let r = PathRef { emitter: id, path };
                for v in path_vpls(r, paths.vertices_of(path), paths.end_of(path), self.bounces) {
                    pending.deltas.push(VplDelta::Removed(v));
                }
            }
            pending.work.remove(&id);
            pending.emitters.push(EmitterChange {
                emitter: id,
                kind: EmitterChangeKind::Removed,
                old_flux: paths.emitter.flux,
                new_flux: 0.0,
            });
        }
        for (id, emitter) in new {
            let flux = emitter.flux;
            // The base count while the energy per path stays within a factor of two of the
            // store's, else a new allocation (paths 0..n keep their QMC numbers).
            let count = self.count_for(self.base_counts.get(&id).copied(), flux);
            let Some(paths) = self.emitters.get_mut(&id) else {
                let mut paths = EmitterPaths {
                    energy: flux / count.max(1) as f64,
                    emitter,
                    spans: Vec::new(),
                    vertices: Vec::new(),
                    dead: 0,
                };
                for _ in 0..count {
                    paths.push(&[], PathEnd::Escaped);
                }
                self.emitters.insert(id, paths);
                let w = pending.work.entry(id).or_default();
                w.invalid += flux;
                w.retrace_all = true;
                pending.emitters.push(EmitterChange {
                    emitter: id,
                    kind: EmitterChangeKind::Added,
                    old_flux: 0.0,
                    new_flux: flux,
                });
                continue;
            };
            if paths.emitter == emitter {
                continue;
            }
            let old_flux = paths.emitter.flux;
            let reshaped = paths.emitter.shape != emitter.shape;
            let old_count = paths.count();
            let bounces = self.bounces;
            if count < old_count {
                for path in count..old_count {
                    let r = PathRef { emitter: id, path };
                    for v in path_vpls(r, paths.vertices_of(path), paths.end_of(path), bounces) {
                        pending.deltas.push(VplDelta::Removed(v));
                    }
                }
                paths.truncate_paths(count);
            }
            for _ in old_count..count {
                paths.push(&[], PathEnd::Escaped);
            }
            paths.energy = flux / count.max(1) as f64;
            paths.emitter = emitter;
            let w = pending.work.entry(id).or_default();
            if count > old_count {
                w.fresh_from = Some(w.fresh_from.map_or(old_count, |f| f.min(old_count)));
            }
            if reshaped {
                w.retrace_all = true;
                w.invalid += old_flux.max(flux);
            } else {
                w.walk_all = true;
                w.invalid += (flux - old_flux).abs();
            }
            pending.emitters.push(EmitterChange {
                emitter: id,
                kind: if reshaped {
                    EmitterChangeKind::Reshaped
                } else {
                    EmitterChangeKind::Rescaled
                },
                old_flux,
                new_flux: flux,
            });
        }
    }

    /// Applies a change of the bounce limit to the stored hits at once (no rays): VPLs above
    /// the new limit go, hits below it become VPLs, paths longer than the new hit limit are
    /// cut, and paths that stopped at the old limit are queued to be extended.
    fn update_bounces(&mut self, pending: &mut Pending) {
        let new = self.settings.bounces_in(&self.state);
        let old = self.bounces;
        if new == old {
            return;
        }
        let limit = new.max(1);
        for (&id, paths) in self.emitters.iter_mut() {
            let seed = id.seed();
            let mut extend = Vec::new();
            for path in 0..paths.count() {
                let r = PathRef { emitter: id, path };
                let vertices = paths.vertices_of(path).to_vec();
                let end = paths.end_of(path);
                let before = path_vpls(r, &vertices, end, old);
                let (kept, new_end) = if vertices.len() > limit {
                    let sampler = PathSampler::new(seed, path);
                    let end = match walk::scatter(&sampler, limit - 1, &vertices[limit - 1], limit)
                    {
                        Scatter::Stop(e) => e,
                        Scatter::Continue { .. } => PathEnd::Capped,
                    };
                    (&vertices[..limit], end)
                } else {
                    (&vertices[..], end)
                };
                if new_end == PathEnd::Capped && kept.len() < limit {
                    extend.push(path);
                }
                let after = path_vpls(r, kept, new_end, new);
                diff_vpls(&before, &after, &mut pending.deltas);
                if kept.len() != vertices.len() || new_end != end {
                    paths.replace(path, kept, new_end);
                }
            }
            if !extend.is_empty() {
                let w = pending.work.entry(id).or_default();
                w.invalid += extend.len() as f64 * paths.energy;
                w.first.extend(extend);
            }
        }
        self.bounces = new;
    }

    /// Whether every path is valid for the current scene state.
    pub fn is_valid(&self) -> bool {
        self.pending.is_none()
    }

    /// Known invalid luminous energy still queued, per emitter (lm).
    pub fn known_invalid(&self) -> BTreeMap<EmitterId, f64> {
        self.pending
            .as_ref()
            .map(|p| p.work.iter().map(|(&id, w)| (id, w.invalid)).collect())
            .unwrap_or_default()
    }

    /// Validates up to `budget` paths (at least one), most invalid energy first.
    pub fn validate(&mut self, budget: usize) -> ValidationReport {
        let mut report = ValidationReport::default();
        let Some(mut pending) = self.pending.take() else {
            report.complete = true;
            return report;
        };
        report.deltas = std::mem::take(&mut pending.deltas);
        report.emitters = std::mem::take(&mut pending.emitters);

        let batch = self.next_batch(&mut pending, budget.max(1));
        let walked: Vec<Walked> = {
            let store = &*self;
            let pending = &pending;
            batch
                .par_iter()
                .map(|&(r, force)| store.walk(pending, r, force))
                .collect()
        };
        let before = self.counters;
        for w in walked {
            self.apply(w, &mut report);
        }
        self.compact_links();
        let after = self.counters;
        report.counters = counter_difference(after, before);
        pending.work.retain(|_, w| w.has_work());
        if pending.work.is_empty() {
            report.complete = true;
        } else {
            self.pending = Some(pending);
        }
        report
    }

    /// Validates everything still queued.
    pub fn validate_all(&mut self) -> ValidationReport {
        let mut total = ValidationReport::default();
        loop {
            let r = self.validate(1 << 16);
            total.deltas.extend(r.deltas);
            total.absolute.extend(r.absolute);
            total.emitters.extend(r.emitters);
            total.changed_emitters.extend(r.changed_emitters);
            total.counters = counter_sum(total.counters, r.counters);
            if r.complete {
                total.complete = true;
                return total;
            }
        }
    }

    /// The next paths to walk, and whether each must be traced from its emitter.
    fn next_batch(&self, pending: &mut Pending, budget: usize) -> Vec<(PathRef, bool)> {
        let mut order: Vec<(EmitterId, f64)> = pending
            .work
            .iter()
            .map(|(&id, w)| (id, w.invalid))
            .collect();
        order.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut batch = Vec::with_capacity(budget);
        for (id, _) in order {
            let (count, energy) = self
                .emitters
                .get(&id)
                .map_or((0, 0.0), |e| (e.count(), e.energy));
            let w = pending.work.get_mut(&id).unwrap();
            while batch.len() < budget {
                let Some(path) = w.first.pop() else { break };
                if path < count && w.take(path) {
                    w.invalid = (w.invalid - energy).max(0.0);
                    batch.push((PathRef { emitter: id, path }, w.forced(path)));
                }
            }
            let start = if w.retrace_all || w.walk_all {
                Some(w.scan_cursor)
            } else {
                w.fresh_from.map(|f| w.scan_cursor.max(f))
            };
            if let Some(mut path) = start {
                while batch.len() < budget && path < count {
                    if w.take(path) {
                        if w.forced(path) {
                            w.invalid = (w.invalid - energy).max(0.0);
                        }
                        batch.push((PathRef { emitter: id, path }, w.forced(path)));
                    }
                    path += 1;
                }
                w.scan_cursor = path;
                if path >= count {
                    w.retrace_all = false;
                    w.walk_all = false;
                    w.fresh_from = None;
                }
            }
            if batch.len() >= budget {
                break;
            }
        }
        batch
    }

    /// Validates one stored path against the queued changes (read-only; see `apply`).
    fn walk(&self, pending: &Pending, r: PathRef, force: bool) -> Walked {
        let paths = &self.emitters[&r.emitter];
        let scene = TraceScene {
            state: &self.state,
            bvh: &self.bvh,
            hit_limit: self.bounces.max(1),
        };
        let sampler = PathSampler::new(r.emitter.seed(), r.path);
        let emission = paths.emitter.emit(&sampler);
        let mut rays = RayCount::default();
        let mut out = Vec::new();
        let mut start = SegmentStart {
            hit: 0,
            origin: emission.origin,
            direction: emission.direction,
            power: initial_power(paths.energy, emission.chroma),
            window: emission.window,
        };
        let (old, old_end) = (paths.vertices_of(r.path), paths.end_of(r.path));
        let (mut tests, mut exact) = (0, 0);
        let walked = |out: Vec<Vertex>, end, retraced, rays, tests, exact| Walked {
            path: r,
            vertices: out,
            end,
            retraced,
            rays,
            tests,
            exact,
        };
        if force {
            let end = walk::trace_from(&scene, &sampler, start, &mut out, &mut rays);
            return walked(out, end, true, rays, 0, 0);
        }
        let mut k = 0;
        loop {
            let stored = old.get(k);
            if stored.is_none() && old_end != PathEnd::Escaped {
                // The old path stopped here; now it continues.
                break;
            }
            if stored.is_some_and(|v| pending.geometry.contains(&v.object)) {
                break;
            }
            let t_end = stored.map_or(f32::INFINITY, |v| v.t);
            let ray = Ray::new(start.origin, start.direction, t_end);
            let mut blocked = false;
            for b in &pending.boxes {
                tests += 1;
                if segment_meets_box(&ray, b.min, b.max) {
                    exact += 1;
                    let found = self.bvh.closest_hit_on_instance(b.instance, &ray, t_end);
                    // Blocked where the changed object now wins over the stored hit under
                    // the closest-hit rule (nearer, or as near on a lower id).
                    let wins = found.is_some_and(|h| {
                        stored.is_none_or(|v| {
                            let kept = Hit {
                                t: v.t,
                                object: v.object,
                                triangle: v.triangle,
                                u: 0.0,
                                v: 0.0,
                            };
                            crate::trace::precedes(&h, &kept)
                        })
                    });
                    if wins {
                        blocked = true;
                        break;
                    }
                }
            }
            if blocked {
                break;
            }
            let Some(v) = stored else {
                return walked(out, PathEnd::Escaped, false, rays, tests, exact);
            };
            let hit = Hit {
                t: v.t,
                object: v.object,
                triangle: v.triangle,
                u: 0.0,
                v: 0.0,
            };
            let at = ray.origin + ray.direction * hit.t;
            let power = walk::arriving(start.power, start.window, at);
            let vertex = walk::vertex_at(&self.state, &ray, &hit, power);
            out.push(vertex);
            match walk::scatter(&sampler, k, &vertex, scene.hit_limit) {
                Scatter::Stop(end) => return walked(out, end, false, rays, tests, exact),
                Scatter::Continue { power, direction } => {
                    start = SegmentStart {
                        hit: k + 1,
                        origin: walk::leave(&vertex),
                        direction,
                        power,
                        window: None,
                    };
                }
            }
            k += 1;
        }
        let end = walk::trace_from(&scene, &sampler, start, &mut out, &mut rays);
        walked(out, end, true, rays, tests, exact)
    }

    /// Stores a walked path and reports what changed.
    fn apply(&mut self, w: Walked, report: &mut ValidationReport) {
        let r = w.path;
        let bounces = self.bounces;
        let paths = self.emitters.get_mut(&r.emitter).unwrap();
        let old: Vec<Vertex> = paths.vertices_of(r.path).to_vec();
        let old_end = paths.end_of(r.path);
        let before = path_vpls(r, &old, old_end, bounces);
        let after = path_vpls(r, &w.vertices, w.end, bounces);
        let energy = paths.energy;
        let deltas_before = report.deltas.len();
        diff_vpls(&before, &after, &mut report.deltas);
        for d in &report.deltas[deltas_before..] {
            match d {
                VplDelta::Added(_) => self.counters.vpls_added += 1,
                VplDelta::Removed(_) => self.counters.vpls_removed += 1,
                VplDelta::Changed { .. } => self.counters.vpls_changed += 1,
            }
        }
        if let Some(change) = first_changed_segment(&old, old_end, &w.vertices, w.end) {
            let (origin_bounce, position, origin_energy) = if change == 0 {
                let sampler = PathSampler::new(r.emitter.seed(), r.path);
                (None, paths.emitter.emit(&sampler).origin, energy)
            } else {
                let o = &w.vertices[change - 1];
                let bounce = (change - 1) as u8;
                (Some(bounce), o.position, luminance(o.flux) as f64)
            };
            report.absolute.push(AbsoluteChange {
                emitter: r.emitter,
                path: r.path,
                origin_bounce,
                position,
                energy: origin_energy,
            });
        }
        let changed = old.len() != w.vertices.len()
            || old_end != w.end
            || old.iter().zip(&w.vertices).any(|(a, b)| !a.same_bits(b));
        if changed {
            paths.replace(r.path, &w.vertices, w.end);
            report.changed_emitters.insert(r.emitter);
        }
        self.counters.paths_walked += 1;
        if w.retraced {
            self.counters.paths_retraced += 1;
        }
        self.counters.add_rays(w.rays);
        self.counters.segments_tested += w.tests;
        self.counters.exact_tests += w.exact;
        self.link(r.emitter, r.path, &old, &w.vertices);
    }
}

/// Objects whose geometry changed (moved, removed, added, other mesh) and objects whose
/// materials changed (other slot materials, or a material they use was changed).
fn object_changes(old: &SceneState, new: &SceneState) -> (BTreeSet<ObjectId>, BTreeSet<ObjectId>) {
    let mut geometry = BTreeSet::new();
    let mut materials = BTreeSet::new();
    if !Arc::ptr_eq(&old.objects, &new.objects) {
        for (id, o) in old.objects.iter() {
            match new.objects.get(id) {
                None => {
                    geometry.insert(*id);
                }
                Some(n) if !Arc::ptr_eq(o, n) => {
                    if o.mesh != n.mesh || o.transform != n.transform {
                        geometry.insert(*id);
                    }
                    if o.materials != n.materials {
                        materials.insert(*id);
                    }
                }
                _ => {}
            }
        }
        for id in new.objects.keys() {
            if !old.objects.contains_key(id) {
                geometry.insert(*id);
            }
        }
    }
    if !Arc::ptr_eq(&old.materials, &new.materials) {
        let changed: BTreeSet<_> = new
            .materials
            .iter()
            .filter(|(id, m)| old.materials.get(id).is_none_or(|o| !Arc::ptr_eq(o, m)))
            .map(|(id, _)| *id)
            .collect();
        for (id, o) in new.objects.iter() {
            if o.materials.iter().any(|m| changed.contains(m)) {
                materials.insert(*id);
            }
        }
    }
    (geometry, materials)
}

/// Slab test of a ray segment `(0, t_max]` against a box.
fn segment_meets_box(ray: &Ray, min: Vec3, max: Vec3) -> bool {
    let inv = ray.direction.recip();
    let t0 = (min - ray.origin) * inv;
    let t1 = (max - ray.origin) * inv;
    let near = t0.min(t1);
    let far = t0.max(t1);
    // NaN from 0·∞ (origin on a slab plane of a zero direction component) must not reject.
    let enter = near.x.max(near.y).max(near.z).max(0.0);
    let exit = far.x.min(far.y).min(far.z).min(ray.t_max);
    enter <= exit || enter.is_nan() || exit.is_nan()
}

/// The VPL deltas between the VPLs of a path before and after.
fn diff_vpls(before: &[Vpl], after: &[Vpl], out: &mut Vec<VplDelta>) {
    let (mut i, mut j) = (0, 0);
    while i < before.len() || j < after.len() {
        match (before.get(i), after.get(j)) {
            (Some(a), Some(b)) if a.bounce == b.bounce => {
                let same_place = a.object == b.object
                    && a.triangle == b.triangle
                    && a.position.to_array().map(f32::to_bits)
                        == b.position.to_array().map(f32::to_bits);
                if !same_place {
                    out.push(VplDelta::Removed(*a));
                    out.push(VplDelta::Added(*b));
                } else if !same_vpl(a, b) {
                    out.push(VplDelta::Changed { old: *a, new: *b });
                }
                i += 1;
                j += 1;
            }
            (Some(a), Some(b)) if a.bounce < b.bounce => {
                out.push(VplDelta::Removed(*a));
                i += 1;
            }
            (Some(_), Some(b)) => {
                out.push(VplDelta::Added(*b));
                j += 1;
            }
            (Some(a), None) => {
                out.push(VplDelta::Removed(*a));
                i += 1;
            }
            (None, Some(b)) => {
                out.push(VplDelta::Added(*b));
                j += 1;
            }
            (None, None) => break,
        }
    }
}

fn same_vpl(a: &Vpl, b: &Vpl) -> bool {
    let bits = |v: &Vpl| {
        let (c0, c1, c2) = match v.continuation {
            super::Continuation::NotScattered => (0, 0, 0),
            super::Continuation::Escaped => (1, 0, 0),
            super::Continuation::Hit { distance, albedo } => {
                (2, distance.to_bits(), albedo.to_bits())
            }
        };
        (
            [v.normal, v.flux].map(|x| x.to_array().map(f32::to_bits)),
            c0,
            c1,
            c2,
        )
    };
    bits(a) == bits(b)
}

/// The first segment whose end differs (hit elsewhere, or hit versus escape) between two
/// versions of a path whose segments both exist there.
fn first_changed_segment(
    old: &[Vertex],
    old_end: PathEnd,
    new: &[Vertex],
    new_end: PathEnd,
) -> Option<usize> {
    let end_at = |v: &[Vertex], end: PathEnd, k: usize| match v.get(k) {
        Some(x) => Some(Some(*x)),
        None if k == v.len() && end == PathEnd::Escaped => Some(None),
        None => None,
    };
    for k in 0..=old.len().max(new.len()) {
        match (end_at(old, old_end, k), end_at(new, new_end, k)) {
            (Some(Some(a)), Some(Some(b))) if a.same_place(&b) => continue,
            (Some(None), Some(None)) => return None,
            (Some(_), Some(_)) => return Some(k),
            _ => return None,
        }
    }
    None
}

fn counter_difference(a: PathCounters, b: PathCounters) -> PathCounters {
    PathCounters {
        paths_traced: a.paths_traced - b.paths_traced,
        paths_retraced: a.paths_retraced - b.paths_retraced,
        paths_walked: a.paths_walked - b.paths_walked,
        emission_rays: a.emission_rays - b.emission_rays,
        bounce_rays: a.bounce_rays - b.bounce_rays,
        segments_tested: a.segments_tested - b.segments_tested,
        exact_tests: a.exact_tests - b.exact_tests,
        vpls_added: a.vpls_added - b.vpls_added,
        vpls_removed: a.vpls_removed - b.vpls_removed,
        vpls_changed: a.vpls_changed - b.vpls_changed,
    }
}

fn counter_sum(a: PathCounters, b: PathCounters) -> PathCounters {
    PathCounters {
        paths_traced: a.paths_traced + b.paths_traced,
        paths_retraced: a.paths_retraced + b.paths_retraced,
        paths_walked: a.paths_walked + b.paths_walked,
        emission_rays: a.emission_rays + b.emission_rays,
        bounce_rays: a.bounce_rays + b.bounce_rays,
        segments_tested: a.segments_tested + b.segments_tested,
        exact_tests: a.exact_tests + b.exact_tests,
        vpls_added: a.vpls_added + b.vpls_added,
        vpls_removed: a.vpls_removed + b.vpls_removed,
        vpls_changed: a.vpls_changed + b.vpls_changed,
    }
}
