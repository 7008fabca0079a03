//! Shadow hints (CPU backend only): for each shadow target, the triangle that last blocked a
//! ray to it. Neighbouring texels of a block see a light past the same occluder, so the
//! next ray to that target tries that triangle before walking the BVH.
//!
//! A hint changes no bit. It is taken only where its test proves that the walk (the
//! kernel's `first_blocker`, the WGSL's `any_hit`) would find the ray blocked: the ray
//! passes the hinted top-level leaf's box, the hinted bottom-level leaf's box and hits the
//! triangle, each tested with the walk's own arithmetic. That implies the walk reaches the triangle
//! where every box in the layout contains its children's boxes (in f32: the slab test's
//! subtraction and product are monotone in the box bounds, so a ray through a child's box
//! passes its parent's) and where the walk's stack never drops a node (no inner node deeper
//! than the stack allows). [`hints_are_exact`] checks both once per epoch; where either
//! fails, no hint is used. A hint whose test fails is no answer: the walk decides, and its
//! blocker becomes the new hint.

use super::abi::STACK;
use super::kernel::{Blocker, EpochLayout};
use crate::trace::gpu_layout::{GpuBvhNode, GpuSceneLayout};

/// Slots of the direct-mapped table: targets share a slot modulo this. A block's light
/// list rarely holds more targets; past that, colliding targets only evict each other.
const SLOTS: usize = 1024;

#[derive(Clone, Copy)]
struct Slot {
    /// The [`ShadowHints`] generation the hint belongs to (0: never written).
    generation: u32,
    target: u32,
    blocker: Blocker,
}

/// One thread's hints, for the rays it traces in one epoch at a time: a table keyed by
/// shadow target (its index in the packed batch's targets), forgotten whenever the epoch
/// changes.
pub struct ShadowHints {
    slots: Vec<Slot>,
    generation: u32,
    /// The epoch the hints were found in (its address, compared only while the caller
    /// borrows it, so it cannot be another epoch's) and whether hints are exact there.
    epoch: usize,
    exact: bool,
    /// Rays a hint answered (tests read it to see hints used).
    pub(super) taken: u64,
}

impl Default for ShadowHints {
    fn default() -> Self {
        ShadowHints::new()
    }
}

impl ShadowHints {
    pub fn new() -> ShadowHints {
        ShadowHints {
            slots: Vec::new(),
            generation: 0,
            epoch: 0,
            exact: false,
            taken: 0,
        }
    }

    /// Makes the hints those of `epoch`: all forgotten if they were another's.
    pub(super) fn on(&mut self, epoch: &EpochLayout) {
        let address = epoch as *const EpochLayout as usize;
        if address == self.epoch {
            return;
        }
        self.epoch = address;
        self.exact = epoch.hints_exact;
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            // Wrapped: old generations could read as current.
            self.slots.clear();
            self.generation = 1;
        }
    }

    /// The last blocker of rays to `target`, if hints are exact in this epoch.
    pub(super) fn get(&self, target: u32) -> Option<Blocker> {
        if !self.exact {
            return None;
        }
        let slot = self.slots.get(target as usize % SLOTS)?;
        (slot.generation == self.generation && slot.target == target).then_some(slot.blocker)
    }

    /// Records that `blocker` blocked a ray to `target`.
    pub(super) fn put(&mut self, target: u32, blocker: Blocker) {
        if !self.exact {
            return;
        }
        if self.slots.is_empty() {
            let empty = Slot {
                generation: 0,
                target: 0,
                blocker,
            };
            self.slots = vec![empty; SLOTS];
        }
        self.slots[target as usize % SLOTS] = Slot {
            generation: self.generation,
            target,
            blocker,
        };
    }
}

/// Whether a blocker hint's test implies the walk's answer in `layout` (see the module
/// comment): every inner node's box contains its children's, and no inner node is so deep
/// that the walk's stack would drop its children.
pub fn hints_are_exact(layout: &GpuSceneLayout) -> bool {
    if layout.tlas_nodes.is_empty() {
        return true;
    }
    let mut roots: Vec<u32> = layout.instances.iter().map(|i| i.blas_root).collect();
    roots.sort_unstable();
    roots.dedup();
    nested_and_shallow(&layout.tlas_nodes, 0)
        && roots
            .iter()
            .all(|&r| nested_and_shallow(&layout.blas_nodes, r))
}

/// [`hints_are_exact`] for one tree of `nodes` rooted at `root`. The walk pops a node with
/// at most its depth's worth of pending siblings on the stack and pushes two children only
/// where they fit: an inner node at depth d always fits them when d + 2 ≤ the stack.
fn nested_and_shallow(nodes: &[GpuBvhNode], root: u32) -> bool {
    let contains = |outer: &GpuBvhNode, inner: &GpuBvhNode| {
        (0..3).all(|a| outer.min[a] <= inner.min[a] && outer.max[a] >= inner.max[a])
    };
    let mut stack = vec![(root, 0usize)];
    while let Some((i, depth)) = stack.pop() {
        let Some(node) = nodes.get(i as usize) else {
            return false;
        };
        if node.count > 0 {
            continue;
        }
        if depth + 2 > STACK {
            return false;
        }
        for c in [node.index, node.index + 1] {
            match nodes.get(c as usize) {
                Some(child) if contains(node, child) => stack.push((c, depth + 1)),
                _ => return false,
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::gpu_layout::GpuInstance;
    use std::sync::Arc;

    fn node(min: f32, max: f32, count: u32, index: u32) -> GpuBvhNode {
        GpuBvhNode {
            min: [min; 3],
            count,
            max: [max; 3],
            index,
        }
    }

    /// One instance whose bottom level is `blas` (root 0) under a one-leaf top level.
    fn layout_with(blas: Vec<GpuBvhNode>) -> GpuSceneLayout {
        let mut layout = GpuSceneLayout::default();
        layout.tlas_nodes = vec![node(-1.0, 1.0, 1, 0)];
        layout.instances = vec![GpuInstance::default()];
        layout.blas_nodes = Arc::new(blas);
        layout
    }

    #[test]
    fn hints_need_nested_boxes_and_a_stack_that_drops_nothing() {
        let nested = vec![
            node(-1.0, 1.0, 0, 1),
            node(-1.0, 0.0, 1, 0),
            node(0.0, 1.0, 1, 1),
        ];
        assert!(hints_are_exact(&layout_with(nested.clone())));
        // A child sticking out of its parent by one ulp.
        let mut escaping = nested.clone();
        escaping[2].max[1] = 1.0f32.next_up();
        assert!(!hints_are_exact(&layout_with(escaping)));
        let mut nan = nested;
        nan[1].min[0] = f32::NAN;
        assert!(!hints_are_exact(&layout_with(nan)));
        // A chain of `depth` inner nodes, the one at depth d at 2d with children a leaf
        // (2d + 1) and the next (2d + 2; a leaf after the last): the walk holds d pending
        // leaves when it pops the inner node at depth d.
        let chain = |depth: u32| {
            let mut nodes = Vec::new();
            for d in 0..depth {
                nodes.push(node(-1.0, 1.0, 0, 2 * d + 1));
                nodes.push(node(-1.0, 1.0, 1, 0));
            }
            nodes.push(node(-1.0, 1.0, 1, 0));
            nodes
        };
        assert!(hints_are_exact(&layout_with(chain(STACK as u32 - 1))));
        assert!(!hints_are_exact(&layout_with(chain(STACK as u32))));
    }

    #[test]
    fn hints_are_forgotten_with_their_epoch() {
        let layout = layout_with(vec![node(-1.0, 1.0, 1, 0)]);
        let (a, b) = (EpochLayout::new(layout.clone()), EpochLayout::new(layout));
        assert!(a.hints_exact && b.hints_exact);
        let mut hints = ShadowHints::new();
        let blocker = Blocker::for_tests(0, 0, 0, 0);
        hints.on(&a);
        assert!(hints.get(7).is_none());
        hints.put(7, blocker);
        assert!(hints.get(7).is_some());
        // Another target in the same slot evicts it; the slot answers only its own target.
        assert!(hints.get(7 + SLOTS as u32).is_none());
        hints.on(&a);
        assert!(hints.get(7).is_some(), "the same epoch keeps its hints");
        hints.on(&b);
        assert!(hints.get(7).is_none(), "another epoch's hints are gone");
    }
}
