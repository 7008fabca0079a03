//! One engine step: validate a slice of paths, follow the selection, then choose and apply
//! whole updates in the order of their estimated visible error (and the paper's Equation 2
//! between fixing and balancing), keeping changes that cancel on the same texels together.

use super::between::{self, Between};
use super::*;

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

impl Engine {
    pub(super) fn follow(&mut self, changes: Vec<SelectionChange>) -> u64 {
        let n = changes.len() as u64;
        self.changes.extend(changes);
        n
    }

    pub(super) fn mark(&mut self, node: NodeRef, flux: f64) {
        *self.invalid.entry(node).or_default() += flux.abs();
        let mut cache = self.footprints.lock().unwrap();
        for c in cache.both() {
            c.entering.remove(&node);
            c.relight.remove(&node);
        }
    }

    /// One step: a slice of path validation, the clusters and selection following it, a few
    /// balancing operations, and whole node updates.
    pub fn step(&mut self, budget: StepBudget) -> Result<UpdateReport, EngineError> {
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
        let pending: Vec<Pending> = fixes
            .iter()
            .map(|f| f.0)
            .chain(balancing.iter().copied())
            .collect();
        let mut between = if self.seamless {
            self.between(&pending, &groups)
        } else {
            None
        };
        let mut taken: BTreeSet<Pending> = BTreeSet::new();
        let (mut next_fix, mut next_balancing) = (0usize, 0usize);
        // (fixes, rebalancing updates) done
        let mut done = (0usize, 0usize);
        for _ in 0..budget.updates {
            while next_fix < fixes.len() && taken.contains(&fixes[next_fix].0) {
                next_fix += 1;
            }
            while next_balancing < balancing.len() && taken.contains(&balancing[next_balancing]) {
                next_balancing += 1;
            }
            let total = done.0 + done.1 + 1;
            let urgent = fixes.get(next_fix).is_some_and(|f| f.1);
            let want_fix = urgent || (done.0 as f64) < share * total as f64;
            let fix = fixes.get(next_fix).map(|f| f.0);
            let balance = balancing.get(next_balancing).copied();
            let Some(next) = (if want_fix {
                fix.or(balance)
            } else {
                balance.or(fix)
            }) else {
                break;
            };
            self.take(
                next,
                &mut groups,
                &mut report,
                &mut taken,
                Some(&mut done),
                &mut between,
            );
            // The rest of its emitter's direct nodes land in the same whole state: where an
            // object moved, the shadow one part of an emitter casts moves away from a texel
            // as another's moves onto it, and one without the other is doubled light or a
            // hole there.
            if let Pending::Node(n) = next {
                let mut k = next_fix + 1;
                while let (Some(e), Some((Pending::Node(m), _, w))) =
                    (direct_emitter(n), fixes.get(k))
                {
                    if direct_emitter(*m) != Some(e) || *w <= 0.0 {
                        break;
                    }
                    if !taken.contains(&Pending::Node(*m)) {
                        self.take(
                            Pending::Node(*m),
                            &mut groups,
                            &mut report,
                            &mut taken,
                            None,
                            &mut between,
                        );
                    }
                    k += 1;
                }
            }
            // Updates that bring back the samples this update took outside [current, current
            // + what is pending] land with it ([`between`]). Only those samples: chasing the
            // ones each helper moves in turn pulled most of a transition into its first state.
            let mut pull = between.as_ref().map(|b| b.pull(b.out()));
            // The pull stops where a helper would bring back less than a share of what the
            // first brought ([`between::TAIL`]): past that, updates that each fix a sliver of
            // the excess cost as much as those that fix most of it. The search itself stops
            // there: it returns no helper under that floor.
            let mut first = None;
            while let Some((gain, p)) = between
                .as_ref()
                .zip(pull.as_mut())
                .and_then(|(b, pull)| b.helper(pull, first.map_or(0.0, |f| between::TAIL * f)))
            {
                first.get_or_insert(gain);
                self.take(p, &mut groups, &mut report, &mut taken, None, &mut between);
                report.kept_between += 1;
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
        if let Some(b) = &between {
            self.calibrate(b);
        }
        if self.baked_as_fresh() && !self.preview.is_empty() {
            // Every share goes with its node's update; one whose node left the selection
            // unbaked (entered, then left before it was put in) goes now.
            self.preview.restart(&mut self.lightmap, &self.epoch);
        }
        report.converged = self.converged();
        Ok(report)
    }

    /// Applies one pending update of a step and records it: taken, its predicted change
    /// applied, and with `done` (an update the step chose, not one that lands with it)
    /// counted as a fix or as rebalancing for Equation 2's share.
    fn take(
        &mut self,
        p: Pending,
        groups: &mut [Option<ChangeGroup>],
        report: &mut UpdateReport,
        taken: &mut BTreeSet<Pending>,
        done: Option<&mut (usize, usize)>,
        between: &mut Option<Between>,
    ) {
        taken.insert(p);
        // Its visibility change, taken before the update moves it to the current epoch.
        let stale = |n| {
            self.baked
                .get(&n)
                .is_some_and(|b| !b.epoch.same(&self.epoch))
        };
        let visibility = match (p, between.is_some()) {
            (Pending::Node(n), true) if stale(n) => {
                self.changed_footprint(n, true, Sampling::Estimate)
            }
            _ => None,
        };
        let fix = self.apply_pending(p, groups, report);
        if let Some(done) = done {
            if fix {
                done.0 += 1;
            } else {
                done.1 += 1;
            }
        }
        if let Some(b) = between {
            b.applied(p, visibility.as_ref().map(|f| f.0.as_slice()));
        }
    }

    /// Applies one pending update; true when it counts as a fix (Equation 2's share), false
    /// when it only rebalances.
    fn apply_pending(
        &mut self,
        next: Pending,
        groups: &mut [Option<ChangeGroup>],
        report: &mut UpdateReport,
    ) -> bool {
        match next {
            Pending::Node(n) => {
                self.revalidate(n, report);
                true
            }
            Pending::Group(i) => {
                let g = groups[i].take().expect("each group is applied once");
                if g.urgent {
                    report.emitter_updates += 1;
                }
                // Taken as a fix if it fixes known error (Equation 2's share counts it so);
                // counted as rebalancing if it only changes the approximation.
                let fix = g.urgent || g.weight > 0.0;
                let rebalancing = g.changes.iter().all(|(_, c)| {
                    matches!(
                        c.kind,
                        ChangeKind::Refine | ChangeKind::Merge | ChangeKind::Rebalance
                    )
                });
                let lights = report.lights_added + report.lights_subtracted;
                self.apply_group(g, report);
                if rebalancing {
                    report.rebalance_lights +=
                        report.lights_added + report.lights_subtracted - lights;
                }
                fix
            }
        }
    }

    /// The queued changes in groups that share no node, with their weights.
    pub(super) fn group_changes(&self) -> Vec<ChangeGroup> {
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

    /// A selection update: one group of changes as one batch. The group's nodes that are
    /// selected once its changes have happened in order are baked with their current lights;
    /// everything else it names is taken out. A node entered by one change and left by a
    /// later one costs nothing.
    pub(super) fn apply_group(&mut self, group: ChangeGroup, report: &mut UpdateReport) {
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
}
