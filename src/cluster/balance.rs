//! The balancing metric (paper Section 5) and Refine/Merge (Section 4.3, Algorithm 1).
//!
//! B = Φ_Ω · D · E_v for a node, with
//! - Φ_Ω = Φ · Σ albedo at hits / N_s (the flux the receiving environment reflects; Φ alone
//!   where no continuation is known, 0 where every scattered path left the scene),
//! - D = I_max / Φ (1/π for Lambertian clusters and surfaces, 1/∫profile for lights),
//! - E_v = r² / (d_avg + r)² (π dropped), r the node's radius (√2 × the RMS spread of its
//!   VPLs, or √(area/π) of an aperture region), d_avg the mean distance its paths travel to
//!   their next hit (the cell size where unknown).
//!
//! Balancing uses the *effective* metric B'(n) = min(B(n), B'(parent)), which never grows
//! down the tree. With it Algorithm 1 terminates: every Refine takes the selected node m
//! with the largest B' among refinable ones, so that maximum never increases (children have
//! B' ≤ B'(m); a Merge only selects a parent below it); a node refined during a run can
//! therefore never be merged back (that needs B'(m) < the maximum ≤ B'(m)), so each node is
//! refined and merged at most once and a run takes at most twice the number of nodes in
//! operations. At its fixed point every refined node has B' ≥ τ and every selected one
//! B' ≤ τ for τ = the largest selected B': the state depends only on the VPL set and N (up
//! to nodes whose B' equals τ exactly), not on the order the VPLs arrived in.

use super::Clusters;
use crate::cluster::octree::{NodeId, Octree};
use crate::paths::EmitterId;
use serde::Serialize;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// A node of the forest: the VPL octree or one emitter's kd-tree.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum NodeRef {
    Octree(NodeId),
    Direct(EmitterId, u32),
}

/// Why nodes left or entered the selection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ChangeKind {
    Refine,
    Merge,
    /// The tree changed under the selection (VPLs arrived in an empty region, a region
    /// emptied or collapsed, an emitter came or went).
    Structure,
    /// The nodes stay selected but their lights changed (an emitter's power).
    Relit,
    /// The cut moved to the one Algorithm 1 reaches from the roots (one region of the
    /// forest: what the old cut held there leaves, what the new one holds enters).
    Rebalance,
}

/// One change of the selection: the virtual lights of `left` leave, those of `entered`
/// come in (for `Relit`, `left` lists nodes whose lights are to be replaced).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct SelectionChange {
    pub kind: ChangeKind,
    pub left: Vec<NodeRef>,
    pub entered: Vec<NodeRef>,
}

impl SelectionChange {
    pub fn structure(left: Vec<NodeRef>, entered: Vec<NodeRef>) -> Self {
        SelectionChange {
            kind: ChangeKind::Structure,
            left,
            entered,
        }
    }

    pub fn relit(nodes: Vec<NodeRef>) -> Self {
        SelectionChange {
            kind: ChangeKind::Relit,
            left: nodes.clone(),
            entered: nodes,
        }
    }
}

/// What one balancing call did.
#[derive(Clone, Debug, Default)]
pub struct BalanceReport {
    pub changes: Vec<SelectionChange>,
    pub refines: usize,
    pub merges: usize,
    /// Whether the fixed point was reached (false: the operation budget ran out first).
    pub balanced: bool,
}

#[derive(PartialEq)]
struct Keyed(f64, NodeRef);
impl Eq for Keyed {}
impl PartialOrd for Keyed {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Keyed {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(o.1.cmp(&self.1))
    }
}

impl Clusters {
    /// The balancing metric B of a node.
    pub fn metric(&self, node: NodeRef) -> f64 {
        let (flux, reflected, directionality, radius, distance) = match node {
            NodeRef::Octree(id) => {
                let t = &self.octree;
                let n = t.node(id);
                let radius = t
                    .centroid_and_radius(id)
                    .map_or(0.0, |(_, r)| r as f64 * std::f64::consts::SQRT_2);
                (
                    t.luminous_flux(id),
                    t.reflected_fraction(id).unwrap_or(1.0),
                    1.0 / std::f64::consts::PI,
                    radius,
                    t.mean_hit_distance(id).unwrap_or(n.size as f64),
                )
            }
            NodeRef::Direct(e, n) => {
                let Some(tree) = self.direct.get(&e) else {
                    return 0.0;
                };
                let node = &tree.nodes[n as usize];
                let s = node.stats;
                let reflected = if s.paths > 0 {
                    s.hit_albedo / s.paths as f64
                } else {
                    1.0
                };
                let distance = if s.hits > 0 {
                    s.hit_distance / s.hits as f64
                } else {
                    node.radius as f64
                };
                (
                    tree.luminous_flux(n),
                    reflected,
                    tree.directionality(),
                    node.radius as f64,
                    distance,
                )
            }
        };
        let denominator = (distance + radius).powi(2);
        if denominator <= 0.0 {
            return 0.0;
        }
        flux * reflected * directionality * radius * radius / denominator
    }

    /// B'(n) = min(B(n), B'(parent)), memoized for one balancing run.
    fn effective(&self, node: NodeRef, memo: &mut HashMap<NodeRef, f64>) -> f64 {
        if let Some(&v) = memo.get(&node) {
            return v;
        }
        let mut chain = vec![node];
        while let Some(p) = self.parent(*chain.last().unwrap()) {
            if memo.contains_key(&p) {
                break;
            }
            chain.push(p);
        }
        let mut above = self
            .parent(*chain.last().unwrap())
            .and_then(|p| memo.get(&p).copied())
            .unwrap_or(f64::INFINITY);
        for &n in chain.iter().rev() {
            above = self.metric(n).min(above);
            memo.insert(n, above);
        }
        memo[&node]
    }

    /// The effective metric of a node (see the module docs).
    pub fn effective_metric(&self, node: NodeRef) -> f64 {
        self.effective(node, &mut HashMap::new())
    }

    fn is_merge_candidate(&self, node: NodeRef) -> bool {
        self.refined.contains(&node)
            && self
                .children(node)
                .iter()
                .all(|c| self.selected.contains(c))
    }

    /// Runs Algorithm 1 for at most `max_operations` Refine/Merge steps.
    pub fn balance(&mut self, max_operations: usize) -> BalanceReport {
        let mut report = BalanceReport::default();
        let mut memo = HashMap::new();
        let budget = self.settings.budget.max(1);
        let mut refinable: BinaryHeap<Keyed> = BinaryHeap::new();
        let mut mergeable: BinaryHeap<std::cmp::Reverse<Keyed>> = BinaryHeap::new();
        let selected: Vec<NodeRef> = self.selected.iter().copied().collect();
        for &n in &selected {
            if !self.children(n).is_empty() {
                refinable.push(Keyed(self.effective(n, &mut memo), n));
            }
        }
        for &n in self.refined.iter() {
            if self.is_merge_candidate(n) {
                mergeable.push(std::cmp::Reverse(Keyed(self.effective(n, &mut memo), n)));
            }
        }
        let mut ops = 0;
        while ops < max_operations {
            // Largest refinable selected node (lazy deletion of stale entries).
            while refinable
                .peek()
                .is_some_and(|k| !self.selected.contains(&k.1))
            {
                refinable.pop();
            }
            if self.selected.len() < budget {
                let Some(Keyed(_, m)) = refinable.pop() else {
                    report.balanced = true;
                    break;
                };
                self.refine(m, &mut memo, &mut refinable, &mut mergeable, &mut report);
                ops += 1;
                continue;
            }
            while mergeable
                .peek()
                .is_some_and(|k| !self.is_merge_candidate(k.0 .1))
            {
                mergeable.pop();
            }
            let (Some(top), Some(candidate)) = (refinable.peek(), mergeable.peek()) else {
                report.balanced = true;
                break;
            };
            let (largest, smallest, p) = (top.0, candidate.0 .0, candidate.0 .1);
            if smallest < largest {
                mergeable.pop();
                self.merge(p, &mut memo, &mut refinable, &mut mergeable, &mut report);
                ops += 1;
            } else {
                report.balanced = true;
                break;
            }
        }
        report
    }

    /// Balances the selection as a fresh start would: from the roots, to the fixed point of
    /// Algorithm 1. Its hysteresis (a node is refined or merged only past the other side's
    /// threshold) makes the cut that incremental balancing reaches depend on where it started;
    /// this one depends only on the trees and the budget, so an edited scene converges to
    /// the same cut — and the same bits — as a fresh bake of it. The difference to the
    /// previous cut comes as one change per region of the forest where the two differ, so
    /// each region is its own atomic update.
    pub fn rebalance_from_roots(&mut self) -> BalanceReport {
        let old = std::mem::take(&mut self.selected);
        self.refined.clear();
        self.selected.insert(NodeRef::Octree(Octree::ROOT));
        let roots: Vec<NodeRef> = self.direct.keys().map(|&e| NodeRef::Direct(e, 0)).collect();
        self.selected.extend(roots);
        let fresh = self.balance(usize::MAX);
        let new = &self.selected;
        // The top of the region a differing node belongs to: itself, or its ancestor in the
        // other cut.
        let top = |n: NodeRef, other: &std::collections::BTreeSet<NodeRef>| -> NodeRef {
            let mut a = n;
            while let Some(p) = self.parent(a) {
                if other.contains(&p) {
                    return p;
                }
                a = p;
            }
            n
        };
        let mut regions: std::collections::BTreeMap<NodeRef, SelectionChange> =
            std::collections::BTreeMap::new();
        let empty = || SelectionChange {
            kind: ChangeKind::Rebalance,
            left: Vec::new(),
            entered: Vec::new(),
        };
        for &n in old.difference(new) {
            regions
                .entry(top(n, new))
                .or_insert_with(empty)
                .left
                .push(n);
        }
        for &n in new.difference(&old) {
            regions
                .entry(top(n, &old))
                .or_insert_with(empty)
                .entered
                .push(n);
        }
        BalanceReport {
            changes: regions.into_values().collect(),
            balanced: fresh.balanced,
            refines: fresh.refines,
            merges: fresh.merges,
        }
    }

    fn refine(
        &mut self,
        m: NodeRef,
        memo: &mut HashMap<NodeRef, f64>,
        refinable: &mut BinaryHeap<Keyed>,
        mergeable: &mut BinaryHeap<std::cmp::Reverse<Keyed>>,
        report: &mut BalanceReport,
    ) {
        let children = self.children(m);
        self.selected.remove(&m);
        self.refined.insert(m);
        for &c in &children {
            self.selected.insert(c);
            if !self.children(c).is_empty() {
                refinable.push(Keyed(self.effective(c, memo), c));
            }
        }
        mergeable.push(std::cmp::Reverse(Keyed(self.effective(m, memo), m)));
        report.refines += 1;
        report.changes.push(SelectionChange {
            kind: ChangeKind::Refine,
            left: vec![m],
            entered: children,
        });
    }

    fn merge(
        &mut self,
        p: NodeRef,
        memo: &mut HashMap<NodeRef, f64>,
        refinable: &mut BinaryHeap<Keyed>,
        mergeable: &mut BinaryHeap<std::cmp::Reverse<Keyed>>,
        report: &mut BalanceReport,
    ) {
        let children = self.children(p);
        for c in &children {
            self.selected.remove(c);
        }
        self.refined.remove(&p);
        self.selected.insert(p);
        refinable.push(Keyed(self.effective(p, memo), p));
        if let Some(g) = self.parent(p) {
            if self.is_merge_candidate(g) {
                mergeable.push(std::cmp::Reverse(Keyed(self.effective(g, memo), g)));
            }
        }
        report.merges += 1;
        report.changes.push(SelectionChange {
            kind: ChangeKind::Merge,
            left: children,
            entered: vec![p],
        });
    }

    /// Checks that the selection is a cut covering the forest: every VPL and every
    /// aperture lies under exactly one selected node (used by tests; O(nodes)).
    pub fn check_cover(&self) -> Result<(), String> {
        let mut roots = vec![NodeRef::Octree(Octree::ROOT)];
        roots.extend(self.direct.keys().map(|&e| NodeRef::Direct(e, 0)));
        for root in roots {
            let mut stack = vec![(root, false)];
            while let Some((n, covered)) = stack.pop() {
                let sel = self.selected.contains(&n);
                if sel && covered {
                    return Err(format!("{n:?} is selected below another selected node"));
                }
                if self.refined.contains(&n) && (sel || covered) {
                    return Err(format!("{n:?} is refined but not above the cut"));
                }
                let children = self.children(n);
                if !sel && !covered && children.is_empty() {
                    let empty = matches!(n, NodeRef::Octree(id) if self.octree_node(id).aggregate.count == 0);
                    if !empty {
                        return Err(format!("{n:?} is not covered by the selection"));
                    }
                }
                if !sel && !covered && !children.is_empty() && !self.refined.contains(&n) {
                    return Err(format!("{n:?} is above the cut but not marked refined"));
                }
                for c in children {
                    stack.push((c, covered || sel));
                }
            }
        }
        Ok(())
    }
}
