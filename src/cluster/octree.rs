//! The incremental VPL octree (paper Section 4.1) with exact aggregates.
//!
//! Every aggregate is a sum of integers: each VPL's flux, position, normal and balancing
//! statistics are quantized once (fixed point, the same way whenever the same VPL is seen),
//! so adding and removing in any order gives exactly the same node values, and an octree
//! maintained through any history equals one built from its final VPL set. The structure is
//! a function of the set too: a node is split exactly when it holds more than
//! `leaf_capacity` VPLs (and is above `max_depth`), so an insert or remove touches only the
//! path from the root to its leaf, plus a local split or collapse.

use crate::paths::{Continuation, PathRef, Vpl};
use crate::scene::LUMINANCE_WEIGHTS;
use glam::{DVec3, Vec3};
use std::collections::BTreeMap;

/// Fixed-point bits of a position inside the root cube, of a normal component and of an
/// albedo or distance.
const POSITION_BITS: i32 = 24;
const NORMAL_BITS: i32 = 24;
const STAT_BITS: i32 = 24;
/// The energy per path maps to 2^40 flux units.
const FLUX_BITS: i32 = 40;

/// Index of a node in the octree arena.
pub type NodeId = u32;
pub const NO_NODE: NodeId = u32::MAX;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OctreeSettings {
    /// A node with more VPLs than this is split.
    pub leaf_capacity: usize,
    pub max_depth: u8,
}

impl Default for OctreeSettings {
    fn default() -> Self {
        OctreeSettings {
            leaf_capacity: 16,
            max_depth: 24,
        }
    }
}

/// Exact sums over the VPLs below a node.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Aggregate {
    pub count: u64,
    /// Σ flux per channel, fixed point.
    pub flux: [i128; 3],
    /// Σ luminous flux w (the weight of the moments below).
    pub luminous: i128,
    /// Σ w·position (position in root-cube fixed point).
    pub moment: [i128; 3],
    /// Σ w·|position|².
    pub moment2: i128,
    /// Σ w·normal.
    pub normal: [i128; 3],
    /// VPLs whose path was scattered on (N_s) and of those, the ones that hit (N_h).
    pub scattered: u64,
    pub hits: u64,
    /// Σ albedo at the hits, and Σ distance to them (root-cube fixed point).
    pub hit_albedo: u64,
    pub hit_distance: i128,
}

impl Aggregate {
    fn add(&mut self, o: &Aggregate) {
        self.count += o.count;
        for k in 0..3 {
            self.flux[k] += o.flux[k];
            self.moment[k] += o.moment[k];
            self.normal[k] += o.normal[k];
        }
        self.luminous += o.luminous;
        self.moment2 += o.moment2;
        self.scattered += o.scattered;
        self.hits += o.hits;
        self.hit_albedo += o.hit_albedo;
        self.hit_distance += o.hit_distance;
    }

    fn sub(&mut self, o: &Aggregate) {
        self.count -= o.count;
        for k in 0..3 {
            self.flux[k] -= o.flux[k];
            self.moment[k] -= o.moment[k];
            self.normal[k] -= o.normal[k];
        }
        self.luminous -= o.luminous;
        self.moment2 -= o.moment2;
        self.scattered -= o.scattered;
        self.hits -= o.hits;
        self.hit_albedo -= o.hit_albedo;
        self.hit_distance -= o.hit_distance;
    }
}

/// One octree cell.
#[derive(Clone, Debug)]
pub struct Node {
    pub min: Vec3,
    pub size: f32,
    pub depth: u8,
    pub parent: NodeId,
    /// Child per octant (x, y, z bits), `NO_NODE` where the octant is empty.
    pub children: [NodeId; 8],
    pub aggregate: Aggregate,
    /// The VPLs of a leaf (empty for inner nodes), in no particular order.
    pub vpls: Vec<Vpl>,
}

impl Node {
    pub fn is_leaf(&self) -> bool {
        self.children.iter().all(|&c| c == NO_NODE)
    }

    pub fn center(&self) -> Vec3 {
        self.min + Vec3::splat(self.size * 0.5)
    }

    pub fn contains(&self, p: Vec3) -> bool {
        p.cmpge(self.min).all() && p.cmplt(self.min + Vec3::splat(self.size)).all()
    }
}

/// What an insert or remove did to the tree's shape, for the node selection to follow.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StructureEvent {
    /// A node appeared under `parent` (an octant that was empty).
    Created { node: NodeId, parent: NodeId },
    /// A node and its whole subtree went away (emptied).
    Emptied { node: NodeId },
    /// These descendants of `into` went away; `into` is a leaf holding their VPLs.
    Collapsed { into: NodeId, removed: Vec<NodeId> },
}

/// Why an octree operation was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum OctreeError {
    #[error("VPL at {0:?} lies outside the octree's root cube")]
    Outside([f32; 3]),
    #[error("VPL {0:?} bounce {1} is not in the octree with these values")]
    NotFound(PathRef, u8),
}

/// Cell (depth, integer corner) → exact aggregate and the VPL keys of a leaf.
pub type CanonicalTree = BTreeMap<(u8, [u32; 3]), (Aggregate, Vec<(PathRef, u8)>)>;

/// The VPL octree.
#[derive(Clone, Debug)]
pub struct Octree {
    settings: OctreeSettings,
    root_min: Vec3,
    root_size: f32,
    /// Flux units per lm (a power of two).
    flux_scale: f64,
    nodes: Vec<Node>,
    free: Vec<NodeId>,
}

/// The root cube for a scene box: a power-of-two size at least 1.25 × the largest extent,
/// its corner snapped to a sixteenth of that size and then offset by 0.382 of a grid step,
/// so the cell faces of every level avoid round coordinates where walls and floors usually
/// lie (VPLs on a surface that coincides with a cell face would split between cells by
/// rounding).
pub fn root_cube(min: Vec3, max: Vec3) -> (Vec3, f32) {
    let extent = (max - min).max_element().max(1e-3);
    let size = (extent * 1.25).log2().ceil().exp2();
    let grid = size / 16.0;
    let center = ((min + max) * 0.5 / grid).floor() * grid;
    (center - Vec3::splat(size * 0.5 - grid * 0.382), size)
}

impl Octree {
    /// An empty octree over the given root cube; `energy_per_path` sets the flux fixed point.
    pub fn new(
        root_min: Vec3,
        root_size: f32,
        energy_per_path: f64,
        settings: OctreeSettings,
    ) -> Octree {
        let reference = if energy_per_path > 0.0 && energy_per_path.is_finite() {
            energy_per_path
        } else {
            1.0
        };
        let flux_scale = ((FLUX_BITS as f64) - reference.log2().ceil()).exp2();
        let mut tree = Octree {
            settings,
            root_min,
            root_size,
            flux_scale,
            nodes: Vec::new(),
            free: Vec::new(),
        };
        tree.alloc(root_min, root_size, 0, NO_NODE);
        tree
    }

    pub const ROOT: NodeId = 0;

    pub fn settings(&self) -> &OctreeSettings {
        &self.settings
    }

    pub fn root(&self) -> (Vec3, f32) {
        (self.root_min, self.root_size)
    }

    pub fn node(&self, id: NodeId) -> &Node {
        &self.nodes[id as usize]
    }

    /// Whether `id` names a live node.
    pub fn is_live(&self, id: NodeId) -> bool {
        (id as usize) < self.nodes.len()
            && (id == Self::ROOT || self.nodes[id as usize].parent != NO_NODE)
    }

    pub fn children(&self, id: NodeId) -> impl Iterator<Item = NodeId> + '_ {
        self.nodes[id as usize]
            .children
            .iter()
            .copied()
            .filter(|&c| c != NO_NODE)
    }

    fn alloc(&mut self, min: Vec3, size: f32, depth: u8, parent: NodeId) -> NodeId {
        let node = Node {
            min,
            size,
            depth,
            parent,
            children: [NO_NODE; 8],
            aggregate: Aggregate::default(),
            vpls: Vec::new(),
        };
        if let Some(id) = self.free.pop() {
            self.nodes[id as usize] = node;
            id
        } else {
            self.nodes.push(node);
            (self.nodes.len() - 1) as NodeId
        }
    }

    fn release(&mut self, id: NodeId) {
        let n = &mut self.nodes[id as usize];
        n.parent = NO_NODE;
        n.vpls = Vec::new();
        n.children = [NO_NODE; 8];
        n.aggregate = Aggregate::default();
        self.free.push(id);
    }

    /// The exact integer contribution of one VPL.
    pub fn contribution(&self, v: &Vpl) -> Aggregate {
        let q = |x: f64, bits: i32| (x * (bits as f64).exp2()).round() as i128;
        let flux = v.flux.as_dvec3() * self.flux_scale;
        let w = (v.flux.dot(LUMINANCE_WEIGHTS) as f64 * self.flux_scale).round() as i128;
        let rel = ((v.position - self.root_min) / self.root_size).as_dvec3();
        let p = [
            q(rel.x, POSITION_BITS),
            q(rel.y, POSITION_BITS),
            q(rel.z, POSITION_BITS),
        ];
        let n = v.normal.as_dvec3();
        let nq = [
            q(n.x, NORMAL_BITS),
            q(n.y, NORMAL_BITS),
            q(n.z, NORMAL_BITS),
        ];
        let (scattered, hits, albedo, distance) = match v.continuation {
            Continuation::NotScattered => (0, 0, 0, 0),
            Continuation::Escaped => (1, 0, 0, 0),
            Continuation::Hit { distance, albedo } => (
                1,
                1,
                q(albedo as f64, STAT_BITS) as u64,
                q(distance as f64 / self.root_size as f64, STAT_BITS),
            ),
        };
        Aggregate {
            count: 1,
            flux: [
                flux.x.round() as i128,
                flux.y.round() as i128,
                flux.z.round() as i128,
            ],
            luminous: w,
            moment: p.map(|c| c * w),
            moment2: (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) * w,
            normal: nq.map(|c| c * w),
            scattered,
            hits,
            hit_albedo: albedo,
            hit_distance: distance,
        }
    }

    fn octant(node: &Node, p: Vec3) -> usize {
        let c = node.center();
        (p.x >= c.x) as usize | ((p.y >= c.y) as usize) << 1 | ((p.z >= c.z) as usize) << 2
    }

    fn child_min(node: &Node, octant: usize) -> Vec3 {
        let h = node.size * 0.5;
        node.min
            + Vec3::new(
                (octant & 1) as f32 * h,
                ((octant >> 1) & 1) as f32 * h,
                ((octant >> 2) & 1) as f32 * h,
            )
    }

    /// Adds a VPL.
    pub fn insert(&mut self, v: Vpl, events: &mut Vec<StructureEvent>) -> Result<(), OctreeError> {
        if !self.nodes[0].contains(v.position) {
            return Err(OctreeError::Outside(v.position.to_array()));
        }
        let c = self.contribution(&v);
        let mut id = Self::ROOT;
        loop {
            self.nodes[id as usize].aggregate.add(&c);
            if self.nodes[id as usize].is_leaf() {
                break;
            }
            let o = Self::octant(&self.nodes[id as usize], v.position);
            let child = self.nodes[id as usize].children[o];
            id = if child == NO_NODE {
                let (min, size, depth) = {
                    let n = &self.nodes[id as usize];
                    (Self::child_min(n, o), n.size * 0.5, n.depth + 1)
                };
                let new = self.alloc(min, size, depth, id);
                self.nodes[id as usize].children[o] = new;
                events.push(StructureEvent::Created {
                    node: new,
                    parent: id,
                });
                new
            } else {
                child
            };
        }
        self.nodes[id as usize].vpls.push(v);
        self.split_if_needed(id);
        Ok(())
    }

    fn split_if_needed(&mut self, id: NodeId) {
        let n = &self.nodes[id as usize];
        if n.vpls.len() <= self.settings.leaf_capacity || n.depth >= self.settings.max_depth {
            return;
        }
        let vpls = std::mem::take(&mut self.nodes[id as usize].vpls);
        for v in vpls {
            let o = Self::octant(&self.nodes[id as usize], v.position);
            let mut child = self.nodes[id as usize].children[o];
            if child == NO_NODE {
                let (min, size, depth) = {
                    let n = &self.nodes[id as usize];
                    (Self::child_min(n, o), n.size * 0.5, n.depth + 1)
                };
                child = self.alloc(min, size, depth, id);
                self.nodes[id as usize].children[o] = child;
            }
            let c = self.contribution(&v);
            self.nodes[child as usize].aggregate.add(&c);
            self.nodes[child as usize].vpls.push(v);
        }
        for child in self.children(id).collect::<Vec<_>>() {
            self.split_if_needed(child);
        }
    }

    /// Removes a VPL, which must have exactly the values it was inserted with.
    pub fn remove(&mut self, v: &Vpl, events: &mut Vec<StructureEvent>) -> Result<(), OctreeError> {
        let not_found = || OctreeError::NotFound(v.path, v.bounce);
        if !self.nodes[0].contains(v.position) {
            return Err(not_found());
        }
        let mut path = vec![Self::ROOT];
        let mut id = Self::ROOT;
        while !self.nodes[id as usize].is_leaf() {
            let o = Self::octant(&self.nodes[id as usize], v.position);
            id = self.nodes[id as usize].children[o];
            if id == NO_NODE {
                return Err(not_found());
            }
            path.push(id);
        }
        let leaf = &mut self.nodes[id as usize].vpls;
        let at = leaf
            .iter()
            .position(|x| x.path == v.path && x.bounce == v.bounce)
            .ok_or_else(not_found)?;
        if leaf[at] != *v {
            return Err(not_found());
        }
        leaf.swap_remove(at);
        let c = self.contribution(v);
        for &n in &path {
            self.nodes[n as usize].aggregate.sub(&c);
        }
        // Drop emptied nodes (deepest first), then collapse the highest node that no longer
        // needs splitting.
        for &n in path.iter().rev() {
            if n != Self::ROOT && self.nodes[n as usize].aggregate.count == 0 {
                let parent = self.nodes[n as usize].parent;
                let slot = self.nodes[parent as usize]
                    .children
                    .iter()
                    .position(|&c| c == n)
                    .unwrap();
                self.nodes[parent as usize].children[slot] = NO_NODE;
                self.release(n);
                events.push(StructureEvent::Emptied { node: n });
            }
        }
        if let Some(&top) = path.iter().find(|&&n| {
            self.is_live(n)
                && !self.nodes[n as usize].is_leaf()
                && self.nodes[n as usize].aggregate.count as usize <= self.settings.leaf_capacity
        }) {
            let mut removed = Vec::new();
            let mut vpls = Vec::new();
            let mut stack: Vec<NodeId> = self.children(top).collect();
            while let Some(n) = stack.pop() {
                stack.extend(self.children(n));
                vpls.append(&mut self.nodes[n as usize].vpls);
                removed.push(n);
            }
            for &n in &removed {
                self.release(n);
            }
            self.nodes[top as usize].children = [NO_NODE; 8];
            self.nodes[top as usize].vpls = vpls;
            events.push(StructureEvent::Collapsed { into: top, removed });
        }
        Ok(())
    }

    /// The VPLs below a node, sorted by (path, bounce): the canonical order clustering uses.
    pub fn vpls_below(&self, id: NodeId) -> Vec<Vpl> {
        let mut out = Vec::new();
        let mut stack = vec![id];
        while let Some(n) = stack.pop() {
            out.extend_from_slice(&self.nodes[n as usize].vpls);
            stack.extend(self.children(n));
        }
        out.sort_by_key(|v| (v.path, v.bounce));
        out
    }

    /// The deepest node containing `p` (None outside the root).
    pub fn leaf_at(&self, p: Vec3) -> Option<NodeId> {
        if !self.nodes[0].contains(p) {
            return None;
        }
        let mut id = Self::ROOT;
        loop {
            let o = Self::octant(&self.nodes[id as usize], p);
            let c = self.nodes[id as usize].children[o];
            if c == NO_NODE {
                return Some(id);
            }
            id = c;
        }
    }

    /// Σ flux per channel below a node (lm), from the exact sums.
    pub fn flux(&self, id: NodeId) -> DVec3 {
        let a = &self.nodes[id as usize].aggregate;
        DVec3::new(a.flux[0] as f64, a.flux[1] as f64, a.flux[2] as f64) / self.flux_scale
    }

    /// Luminous flux below a node (lm).
    pub fn luminous_flux(&self, id: NodeId) -> f64 {
        self.nodes[id as usize].aggregate.luminous as f64 / self.flux_scale
    }

    /// Flux-weighted centroid and RMS radius of the VPLs below a node (None when they carry
    /// no luminous flux).
    pub fn centroid_and_radius(&self, id: NodeId) -> Option<(Vec3, f32)> {
        let a = &self.nodes[id as usize].aggregate;
        if a.luminous <= 0 {
            return None;
        }
        let unit = (POSITION_BITS as f64).exp2();
        let w = a.luminous as f64;
        let m = DVec3::new(a.moment[0] as f64, a.moment[1] as f64, a.moment[2] as f64) / w;
        let var = (a.moment2 as f64 / w - m.length_squared()).max(0.0);
        let size = self.root_size as f64;
        let centroid = self.root_min.as_dvec3() + m / unit * size;
        Some((centroid.as_vec3(), (var.sqrt() / unit * size) as f32))
    }

    /// Mean distance to the surfaces the VPLs' scattered paths hit (None without hits).
    pub fn mean_hit_distance(&self, id: NodeId) -> Option<f64> {
        let a = &self.nodes[id as usize].aggregate;
        (a.hits > 0).then(|| {
            a.hit_distance as f64 / (STAT_BITS as f64).exp2() * self.root_size as f64
                / a.hits as f64
        })
    }

    /// Σ albedo at hits / N_s: the share of the flux the environment reflects (None when
    /// nothing was scattered).
    pub fn reflected_fraction(&self, id: NodeId) -> Option<f64> {
        let a = &self.nodes[id as usize].aggregate;
        (a.scattered > 0)
            .then(|| a.hit_albedo as f64 / (STAT_BITS as f64).exp2() / a.scattered as f64)
    }

    /// A canonical description of the tree (cells, exact aggregates, VPL sets), for
    /// comparing an incrementally maintained tree with a rebuilt one.
    pub fn canonical(&self) -> CanonicalTree {
        let mut out = BTreeMap::new();
        let mut stack = vec![Self::ROOT];
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            let cell = ((node.min - self.root_min) / node.size)
                .round()
                .as_uvec3()
                .to_array();
            let mut keys: Vec<(PathRef, u8)> =
                node.vpls.iter().map(|v| (v.path, v.bounce)).collect();
            keys.sort();
            out.insert((node.depth, cell), (node.aggregate, keys));
            stack.extend(self.children(n));
        }
        out
    }

    pub fn node_count(&self) -> usize {
        self.nodes.len() - self.free.len()
    }
}
