//! Virtual lights (paper Sections 3.4, 4.1, 4.3, 5): the VPL octree with per-cell similarity
//! clustering, the direct virtual lights of every emitter, and the balanced selection of
//! nodes whose virtual lights are baked.
//!
//! [`Clusters`] consumes the VPL deltas of the path store ([`Clusters::apply`]), keeps the
//! selection a cut through the forest (octree + one kd-tree per emitter) that covers every
//! VPL and every aperture exactly once, and rebalances it with Refine/Merge
//! ([`Clusters::balance`], in [`balance`]). Every change says which nodes' virtual lights
//! leave and which enter, so the update engine can subtract and add them.

pub mod balance;
mod clip;
pub mod direct;
pub mod octree;
pub mod similarity;

pub use balance::{BalanceReport, NodeRef, SelectionChange};
pub use octree::{Octree, OctreeError, OctreeSettings};
pub use similarity::{ClusteredLight, NoSurfaces, SimilaritySettings, Surfaces};

use crate::paths::{EmitterId, PathStore, VplDelta};
use direct::DirectTree;
use glam::{DVec3, Vec3};
use octree::{NodeId, StructureEvent};
use std::collections::{BTreeMap, BTreeSet};

/// Settings of the clustering and balancing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClusterSettings {
    pub octree: OctreeSettings,
    pub similarity: SimilaritySettings,
    /// Selected nodes to aim for (N).
    pub budget: usize,
}

impl Default for ClusterSettings {
    fn default() -> Self {
        ClusterSettings {
            octree: OctreeSettings::default(),
            similarity: SimilaritySettings::default(),
            budget: 1024,
        }
    }
}

/// The virtual-light state: octree, direct trees and the selected nodes.
#[derive(Clone, Debug)]
pub struct Clusters {
    settings: ClusterSettings,
    octree: Octree,
    direct: BTreeMap<EmitterId, DirectTree>,
    selected: BTreeSet<NodeRef>,
    /// Inner nodes of the cut (ancestors of selected nodes).
    refined: BTreeSet<NodeRef>,
}

impl Clusters {
    /// Clusters over a root cube, with no VPL and no emitter yet; the octree root is
    /// selected.
    pub fn new(
        root_min: Vec3,
        root_size: f32,
        energy_per_path: f64,
        settings: ClusterSettings,
    ) -> Clusters {
        let mut selected = BTreeSet::new();
        selected.insert(NodeRef::Octree(Octree::ROOT));
        Clusters {
            settings,
            octree: Octree::new(root_min, root_size, energy_per_path, settings.octree),
            direct: BTreeMap::new(),
            selected,
            refined: BTreeSet::new(),
        }
    }

    /// Clusters of every VPL and emitter of a path store, with only the roots selected.
    pub fn from_store(
        store: &PathStore,
        settings: ClusterSettings,
    ) -> Result<Clusters, OctreeError> {
        let b = store.state().bounds();
        let (min, size) = octree::root_cube(b.min, b.max);
        let energy = store.allocation().energy_per_path;
        let mut c = Clusters::new(min, size, energy, settings);
        let deltas: Vec<VplDelta> = store.vpls().map(VplDelta::Added).collect();
        c.apply(&deltas)?;
        c.sync_emitters(store);
        Ok(c)
    }

    pub fn settings(&self) -> &ClusterSettings {
        &self.settings
    }

    pub fn set_budget(&mut self, budget: usize) {
        self.settings.budget = budget.max(1);
    }

    pub fn octree(&self) -> &Octree {
        &self.octree
    }

    pub fn direct_tree(&self, id: EmitterId) -> Option<&DirectTree> {
        self.direct.get(&id)
    }

    pub fn selected(&self) -> &BTreeSet<NodeRef> {
        &self.selected
    }

    pub fn refined(&self) -> &BTreeSet<NodeRef> {
        &self.refined
    }

    /// Applies VPL deltas to the octree and keeps the selection a cover of it. Refused as a
    /// whole (nothing changes) if an added VPL lies outside the root cube.
    pub fn apply(&mut self, deltas: &[VplDelta]) -> Result<Vec<SelectionChange>, OctreeError> {
        let root = self.octree.node(Octree::ROOT);
        for d in deltas {
            if let VplDelta::Added(v) | VplDelta::Changed { new: v, .. } = d {
                if !root.contains(v.position) {
                    return Err(OctreeError::Outside(v.position.to_array()));
                }
            }
        }
        let mut events = Vec::new();
        for d in deltas {
            match d {
                VplDelta::Added(v) => self.octree.insert(*v, &mut events)?,
                VplDelta::Removed(v) => self.octree.remove(v, &mut events)?,
                VplDelta::Changed { old, new } => {
                    self.octree.remove(old, &mut events)?;
                    self.octree.insert(*new, &mut events)?;
                }
            }
        }
        Ok(self.follow_structure(events))
    }

    fn follow_structure(&mut self, events: Vec<StructureEvent>) -> Vec<SelectionChange> {
        let mut changes = Vec::new();
        for e in events {
            match e {
                StructureEvent::Created { node, parent } => {
                    if self.refined.contains(&NodeRef::Octree(parent)) {
                        self.selected.insert(NodeRef::Octree(node));
                        changes.push(SelectionChange::structure(
                            vec![],
                            vec![NodeRef::Octree(node)],
                        ));
                    }
                }
                StructureEvent::Emptied { node } => {
                    let r = NodeRef::Octree(node);
                    self.refined.remove(&r);
                    if self.selected.remove(&r) {
                        changes.push(SelectionChange::structure(vec![r], vec![]));
                    }
                }
                StructureEvent::Collapsed { into, removed } => {
                    let mut left = Vec::new();
                    for n in removed {
                        let r = NodeRef::Octree(n);
                        self.refined.remove(&r);
                        if self.selected.remove(&r) {
                            left.push(r);
                        }
                    }
                    let into = NodeRef::Octree(into);
                    let mut entered = Vec::new();
                    if self.refined.remove(&into) {
                        self.selected.insert(into);
                        entered.push(into);
                    }
                    if !left.is_empty() || !entered.is_empty() {
                        changes.push(SelectionChange::structure(left, entered));
                    }
                }
            }
        }
        changes
    }

    /// Brings the direct trees in line with the store's emitters: new emitters get their
    /// root selected, removed ones leave, reshaped ones start again from their root; every
    /// tree's path statistics are recomputed.
    pub fn sync_emitters(&mut self, store: &PathStore) -> Vec<SelectionChange> {
        let mut changes = Vec::new();
        let ids: BTreeSet<EmitterId> = store.emitter_ids().collect();
        let gone: Vec<EmitterId> = self
            .direct
            .keys()
            .filter(|id| !ids.contains(id))
            .copied()
            .collect();
        for id in gone {
            self.direct.remove(&id);
            changes.push(self.drop_direct(id));
        }
        for id in ids {
            let emitter = store.emitter(id).unwrap();
            match self.direct.get(&id) {
                Some(t) if t.emitter == *emitter => {}
                Some(t) if t.emitter.shape == emitter.shape => {
                    // Same tree, other power: the selected nodes keep their place but their
                    // lights change.
                    let mut tree = DirectTree::new(emitter, self.settings.similarity.max_lights);
                    tree.collect_stats(store);
                    self.direct.insert(id, tree);
                    let relit: Vec<NodeRef> = self
                        .selected
                        .iter()
                        .filter(|r| matches!(r, NodeRef::Direct(e, _) if *e == id))
                        .copied()
                        .collect();
                    changes.push(SelectionChange::relit(relit));
                }
                existing => {
                    let was_there = existing.is_some();
                    if was_there {
                        changes.push(self.drop_direct(id));
                    }
                    let mut tree = DirectTree::new(emitter, self.settings.similarity.max_lights);
                    tree.collect_stats(store);
                    self.direct.insert(id, tree);
                    let root = NodeRef::Direct(id, 0);
                    self.selected.insert(root);
                    changes.push(SelectionChange::structure(vec![], vec![root]));
                }
            }
        }
        changes
    }

    fn drop_direct(&mut self, id: EmitterId) -> SelectionChange {
        let of = |r: &NodeRef| matches!(r, NodeRef::Direct(e, _) if *e == id);
        let left: Vec<NodeRef> = self.selected.iter().filter(|r| of(r)).copied().collect();
        self.selected.retain(|r| !of(r));
        self.refined.retain(|r| !of(r));
        SelectionChange::structure(left, vec![])
    }

    /// Recomputes the path statistics of some emitters' direct trees (after their paths
    /// changed).
    pub fn refresh_direct_stats(&mut self, store: &PathStore, ids: &[EmitterId]) {
        for id in ids {
            if let Some(t) = self.direct.get_mut(id) {
                t.collect_stats(store);
            }
        }
    }

    /// The virtual lights of a node; plane clusters are cut from `surfaces` ([`similarity`],
    /// step 3).
    pub fn lights(&self, node: NodeRef, surfaces: &dyn Surfaces) -> Vec<ClusteredLight> {
        match node {
            NodeRef::Octree(id) => {
                if !self.octree.is_live(id) {
                    return Vec::new();
                }
                let n = self.octree.node(id);
                similarity::cluster_cell(
                    &self.octree.vpls_below(id),
                    n.min,
                    n.size,
                    &self.settings.similarity,
                    surfaces,
                )
            }
            NodeRef::Direct(e, n) => {
                let Some(t) = self.direct.get(&e) else {
                    return Vec::new();
                };
                let lights = t.lights(n);
                let total: DVec3 = lights.iter().map(|l| l.flux().as_dvec3()).sum();
                let node_flux = t.nodes[n as usize].flux;
                lights
                    .into_iter()
                    .map(|l| {
                        // Split the node's exact flux in proportion to each light's own.
                        let own = l.flux().as_dvec3();
                        let share = if total.max_element() > 0.0 {
                            DVec3::new(
                                safe_ratio(own.x, total.x),
                                safe_ratio(own.y, total.y),
                                safe_ratio(own.z, total.z),
                            ) * node_flux
                        } else {
                            node_flux
                        };
                        ClusteredLight {
                            light: l,
                            flux: share,
                            vpl_count: 0,
                        }
                    })
                    .collect()
            }
        }
    }

    /// The selected node whose region holds `p` in the octree (for routing invalid flux).
    pub fn selected_octree_node_at(&self, p: Vec3) -> Option<NodeRef> {
        let mut id = self.octree.leaf_at(p)?;
        loop {
            let r = NodeRef::Octree(id);
            if self.selected.contains(&r) {
                return Some(r);
            }
            let parent = self.octree.node(id).parent;
            if parent == octree::NO_NODE {
                return None;
            }
            id = parent;
        }
    }

    /// Σ luminous flux of the VPLs in the octree (lm).
    pub fn vpl_flux(&self) -> DVec3 {
        self.octree.flux(Octree::ROOT)
    }

    /// Children of a node in the forest.
    pub fn children(&self, node: NodeRef) -> Vec<NodeRef> {
        match node {
            NodeRef::Octree(id) => self.octree.children(id).map(NodeRef::Octree).collect(),
            NodeRef::Direct(e, n) => self
                .direct
                .get(&e)
                .and_then(|t| t.nodes[n as usize].children)
                .map(|c| c.iter().map(|&k| NodeRef::Direct(e, k)).collect())
                .unwrap_or_default(),
        }
    }

    /// Parent of a node in the forest (None for roots).
    pub fn parent(&self, node: NodeRef) -> Option<NodeRef> {
        match node {
            NodeRef::Octree(id) => {
                let p = self.octree.node(id).parent;
                (p != octree::NO_NODE).then_some(NodeRef::Octree(p))
            }
            NodeRef::Direct(e, n) => {
                let p = self.direct.get(&e)?.nodes[n as usize].parent;
                (p != u32::MAX).then_some(NodeRef::Direct(e, p))
            }
        }
    }

    fn octree_node(&self, id: NodeId) -> &octree::Node {
        self.octree.node(id)
    }
}

fn safe_ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        0.0
    }
}
