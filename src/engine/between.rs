//! Whole states that stay between the old and the new lightmap (issue 21; invariant 7,
//! docs/invariants.md), and the estimate's calibration against what the samples saw.
//!
//! Each pending update has a predicted change per estimate sample ([`Engine::change_terms`],
//! [`Engine::relight_terms`]: footprints without visibility, signed). Their sum is the
//! change still to come at each sample, so [current, current + that sum] is where a state on
//! the way should keep each sample. After a step applies an update, a sample the updates
//! applied so far take outside that interval, by more than [`TOLERANCE`] of its brighter
//! end, is a hole or doubled light in the making. The step then applies, in the same whole
//! state, the pending update that brings such samples back the most, and repeats until none
//! of them is out or no pending update helps; the samples those helpers move in turn are
//! not chased (that pulled most of a transition into its first state). Updates of unknown
//! sign (a moved object's shadows) predict no change here; the moved-object preview keeps
//! those in step.

use super::weights::Terms;
use super::*;

/// How far outside [current, current + pending change] a sample may go, as a share of the
/// brighter end, before the step pulls in the updates that bring it back.
pub(super) const TOLERANCE: f32 = 0.02;

/// A step stops pulling in helpers for one update where the next would bring back less than
/// this share of what the first did (texel-weighted lx). Measured on the engine bench
/// (texel-light evaluations to 90% of the error gone, against the same steps without
/// helpers; benchmarks.md, seventh session): all of the tail, 0.99–1.55×; a fifth,
/// 0.98–1.55× with the worst excursions within 0.05 of the whole tail's; a half, cheaper
/// still, but warehouse 4's light rotation then reaches 0.53 instead of 0.09.
pub(super) const TAIL: f64 = 0.2;

/// A step's picture of its samples. Pending changes are kept as footprints with signs: their
/// sum is one pass over the samples per footprint when the step begins, and each update the
/// step applies adds its own. (Summed lazily per sample instead, reading every pending
/// footprint at each sample a step needed, it was 13% of a power change's step time on
/// the cornell box.)
pub(super) struct Between {
    /// The lightmap's luminance at each sample when the step began (lx).
    current: Vec<f32>,
    /// The predicted change of everything pending when the step began (lx, signed).
    total: Vec<f32>,
    /// The predicted change of the updates the step applied so far.
    applied: Vec<f32>,
    /// The pending updates not applied yet, with their predicted changes.
    pending: BTreeMap<Pending, Terms>,
    /// The magnitude of the visibility changes (of unknown sign) the step applied so far:
    /// the footprints of stale nodes' updates where a changed box meets their shadows.
    applied_visibility: Vec<f32>,
    /// The texels each sample stands for.
    weights: Vec<f32>,
}

/// A change's value at one sample.
fn at(terms: &[(Footprint, f32)], s: usize) -> f32 {
    terms.iter().map(|(f, k)| k * f.0[s]).sum()
}

impl Between {
    fn new(current: Vec<f32>, weights: Vec<f32>, pending: BTreeMap<Pending, Terms>) -> Between {
        let n = current.len();
        // Summed footprint by footprint: a pass over the samples per term, in memory order.
        let mut total = vec![0.0f32; n];
        for (f, k) in pending.values().flatten() {
            total.iter_mut().zip(&f.0).for_each(|(t, v)| *t += k * v);
        }
        Between {
            current,
            total,
            applied: vec![0.0; n],
            pending,
            applied_visibility: vec![0.0; n],
            weights,
        }
    }

    /// Sample `s`'s interval for the changes the step applies.
    fn bounds(&self, s: usize) -> Bounds {
        let d = self.total[s];
        let (lo, hi) = (d.min(0.0), d.max(0.0));
        Bounds {
            lo,
            hi,
            tolerance: TOLERANCE * (self.current[s] + hi).max(0.0),
            weight: self.weights[s] as f64,
        }
    }

    /// Samples outside their interval now.
    pub(super) fn out(&self) -> Vec<usize> {
        (0..self.applied.len())
            .filter(|&s| {
                let a = self.applied[s];
                // Outside by more than the tolerance of the brighter end means beyond it of
                // the current value too, and no further out than what was applied.
                a.abs() > TOLERANCE * self.current[s].max(0.0) && self.bounds(s).excess(a) > 0.0
            })
            .collect()
    }

    /// Records that the step applied `p`, and `visibility`, the footprint of its change of
    /// unknown sign, if any.
    pub(super) fn applied(&mut self, p: Pending, visibility: Option<&[f32]>) {
        if let Some(terms) = self.pending.remove(&p) {
            for (f, k) in &terms {
                self.applied
                    .iter_mut()
                    .zip(&f.0)
                    .for_each(|(a, v)| *a += k * v);
            }
        }
        if let Some(v) = visibility {
            self.applied_visibility
                .iter_mut()
                .zip(v)
                .for_each(|(a, v)| *a += v);
        }
    }

    /// What the step's visibility changes did against what their footprints predicted, at
    /// the samples they reach (texel-weighted lx, both): the change measured there less the
    /// predicted change of known sign, and the footprints.
    fn visibility_evidence(&self, after: &[f32]) -> (f64, f64) {
        let (mut measured, mut predicted) = (0.0f64, 0.0f64);
        for (s, after) in after.iter().enumerate() {
            let v = self.applied_visibility[s];
            if v > 0.0 {
                let w = self.weights[s] as f64;
                let change = after - self.current[s] - self.applied[s];
                measured += w * change.abs() as f64;
                predicted += w * v as f64;
            }
        }
        (measured, predicted)
    }

    /// The pending updates that change any of `seeds` (the samples one update took out), with
    /// their changes there, for [`Between::helper`] to choose from: read once, since a step
    /// may pull in hundreds of helpers for the same seeds.
    pub(super) fn pull(&self, seeds: Vec<usize>) -> Pull {
        let candidates: Vec<(Pending, Vec<f32>)> = self
            .pending
            .iter()
            .map(|(&p, terms)| (p, seeds.iter().map(|&s| at(terms, s)).collect::<Vec<_>>()))
            .filter(|(_, at_seeds)| at_seeds.iter().any(|&v| v != 0.0))
            .collect();
        let bounds: Vec<Bounds> = seeds.iter().map(|&s| self.bounds(s)).collect();
        // What each candidate could bring back at most: its whole change at every seed.
        let most: Vec<f64> = candidates
            .iter()
            .map(|(_, at_seeds)| {
                at_seeds
                    .iter()
                    .zip(&bounds)
                    .map(|(v, b)| b.weight * v.abs() as f64)
                    .sum()
            })
            .collect();
        let mut by_most: Vec<usize> = (0..candidates.len()).collect();
        by_most.sort_by(|&a, &b| most[b].total_cmp(&most[a]).then(a.cmp(&b)));
        Pull {
            seeds,
            bounds,
            gone: vec![false; candidates.len()],
            candidates,
            most,
            by_most,
        }
    }

    /// Of the updates not applied yet, the one that brings the pull's seeds still out back
    /// the most (texel-weighted), if it brings back something and at least `floor`
    /// (texel-weighted lx); with how much it brings back. Ties go to the first in
    /// update order. The caller applies it.
    pub(super) fn helper(&self, pull: &mut Pull, floor: f64) -> Option<(f64, Pending)> {
        let out = self.still_out(pull);
        if out.is_empty() {
            return None;
        }
        // Candidates by what they could bring back at most: past the floor, or the best
        // found so far, none can be the one.
        let mut best: Option<(f64, usize)> = None;
        for &i in &pull.by_most {
            let most = pull.most[i];
            if most < floor || best.is_some_and(|(g, _)| most < g) {
                break;
            }
            if pull.gone[i] {
                continue;
            }
            let g = pull.gain(&out, i);
            let better = match best {
                None => g > 0.0,
                Some((bg, bi)) => g > bg || (g == bg && i < bi),
            };
            if better {
                best = Some((g, i));
            }
        }
        let (gain, i) = best.filter(|b| b.0 >= floor)?;
        pull.gone[i] = true;
        Some((gain, pull.candidates[i].0))
    }

    /// (seed, its applied change, its excess) of the pull's seeds still out.
    fn still_out(&self, pull: &Pull) -> Vec<(usize, f32, f32)> {
        pull.seeds
            .iter()
            .zip(&pull.bounds)
            .enumerate()
            .map(|(k, (&s, b))| (k, self.applied[s], b.excess(self.applied[s])))
            .filter(|o| o.2 > 0.0)
            .collect()
    }
}

impl Pull {
    /// What candidate `i` brings back at the seeds `out` ([`Between::still_out`]),
    /// texel-weighted. At a seed that is at most its change there, so the sum is at most
    /// its `most`, summed in the same order (floating-point sums of smaller terms are no
    /// larger); the `min` keeps rounding from exceeding it.
    fn gain(&self, out: &[(usize, f32, f32)], i: usize) -> f64 {
        let at_seeds = &self.candidates[i].1;
        out.iter()
            .map(|&(k, applied, before)| {
                let b = &self.bounds[k];
                let after = b.excess(applied + at_seeds[k]).max(0.0);
                b.weight * (before - after).min(at_seeds[k].abs()) as f64
            })
            .sum()
    }
}

/// A step's search for the helpers of one update ([`Between::pull`]).
#[derive(Clone)]
pub(super) struct Pull {
    seeds: Vec<usize>,
    /// Each seed's interval and weight, read once.
    bounds: Vec<Bounds>,
    /// Updates not applied yet and their changes at the seeds, in update order.
    candidates: Vec<(Pending, Vec<f32>)>,
    /// Candidates applied since.
    gone: Vec<bool>,
    /// The most each candidate can bring back (texel-weighted lx), and the candidates by
    /// that, largest first (the first in update order on ties).
    most: Vec<f64>,
    by_most: Vec<usize>,
}

/// One sample's interval for the changes a step applies, relative to its value when the
/// step began (lx), with the tolerance beyond it (lx) and the texels it stands for.
#[derive(Clone)]
struct Bounds {
    lo: f32,
    hi: f32,
    tolerance: f32,
    weight: f64,
}

impl Bounds {
    /// How far the sample would lie outside its interval with the change `applied` (lx,
    /// beyond the tolerance; ≤ 0 inside).
    fn excess(&self, applied: f32) -> f32 {
        let out = (self.lo - applied).max(applied - self.hi).max(0.0);
        out - self.tolerance
    }
}

impl Engine {
    /// Whether anything pending can take light away from a texel: a baked node that changes,
    /// leaves or was baked under older geometry. Only then can a state stray outside [old,
    /// new] (a first bake only adds).
    fn can_subtract(&self) -> bool {
        !self.invalid.is_empty()
            || self.baked.values().any(|b| !b.epoch.same(&self.epoch))
            || self
                .changes
                .iter()
                .any(|c| c.left.iter().any(|n| self.baked.contains_key(n)))
    }

    /// The step's [`Between`] over its pending updates, or None where nothing pending can
    /// take light away.
    pub(super) fn between(
        &self,
        pending: &[Pending],
        groups: &[Option<ChangeGroup>],
    ) -> Option<Between> {
        if !self.can_subtract() || self.tiles.is_empty() {
            return None;
        }
        let pending: BTreeMap<Pending, Terms> = {
            use rayon::prelude::*;
            pending
                .par_iter()
                .map(|&p| (p, self.pending_terms(p, groups)))
                .collect()
        };
        Some(Between::new(
            self.tiles.values(&self.lightmap),
            self.tiles.weights(),
            pending,
        ))
    }

    /// After a step's updates landed: adds what its visibility changes did at the samples
    /// to the calibration of the estimate's visibility part ([`Calibration`]).
    pub(super) fn calibrate(&mut self, between: &Between) {
        let after = self.tiles.values(&self.lightmap);
        self.visibility.add(between.visibility_evidence(&after));
    }

    /// The predicted change of one pending update on the estimate's samples.
    fn pending_terms(&self, p: Pending, groups: &[Option<ChangeGroup>]) -> Terms {
        match p {
            Pending::Node(n) if self.invalid.contains_key(&n) => {
                self.relight_terms(n).unwrap_or_default()
            }
            Pending::Node(_) => Vec::new(),
            Pending::Group(i) => groups[i].as_ref().map_or_else(Vec::new, |g| {
                g.changes
                    .iter()
                    .flat_map(|(_, c)| self.change_terms(c, Sampling::Estimate))
                    .collect()
            }),
        }
    }
}

/// How much of a visibility footprint a stale node's update turns out to change at the
/// estimate's samples. A footprint counts a light's whole unshadowed illuminance wherever
/// the segment to it meets a changed object's box, old or new; the update changes only where
/// the object itself blocks one epoch's ray and not the other's. The engine measures that
/// after every step that applies such updates (the change the samples saw, less the
/// predicted change of known sign), and scales the estimate's visibility part by measured /
/// predicted, at most 1 (the footprint is an upper bound at its sample). Evidence counts half
/// at each edit, so the ratio follows the scene; with none yet it is 1.
///
/// Changes of known sign are not scaled: measured the same way where only they landed, the
/// share swung from 0.5 to 1.5 with where the moved-object preview's shares lay, and the
/// cornell move's estimate with it (0.45–1.70× of the true error against 0.79–1.38×
/// unscaled).
#[derive(Clone, Copy, Debug)]
pub(super) struct Calibration {
    measured: f64,
    predicted: f64,
    /// Where measured / predicted is held.
    range: (f64, f64),
}

impl Calibration {
    pub(super) fn new(range: (f64, f64)) -> Calibration {
        Calibration {
            measured: 0.0,
            predicted: 0.0,
            range,
        }
    }

    /// Adds a step's (measured, predicted).
    fn add(&mut self, (measured, predicted): (f64, f64)) {
        self.measured += measured;
        self.predicted += predicted;
    }

    /// measured / predicted, 1 without evidence.
    pub(super) fn ratio(&self) -> f32 {
        if self.predicted > 0.0 {
            (self.measured / self.predicted).clamp(self.range.0, self.range.1) as f32
        } else {
            1.0
        }
    }

    /// An edit: older evidence weighs half.
    pub(super) fn age(&mut self) {
        self.measured *= 0.5;
        self.predicted *= 0.5;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn between(current: Vec<f32>, deltas: Vec<(Pending, Vec<f32>)>) -> Between {
        let weights = vec![1.0; current.len()];
        let pending = deltas
            .into_iter()
            .map(|(p, d)| {
                let mass = d.iter().map(|&v| v as f64).sum();
                (p, vec![(Arc::new((d, mass)), 1.0)])
            })
            .collect();
        Between::new(current, weights, pending)
    }

    /// The helper for the samples out now.
    fn help(b: &mut Between) -> Option<Pending> {
        let mut pull = b.pull(b.out());
        b.helper(&mut pull, 0.0).map(|(_, p)| p)
    }

    const A: Pending = Pending::Group(0);
    const B: Pending = Pending::Group(1);
    const C: Pending = Pending::Group(2);

    #[test]
    fn the_update_that_cancels_lands_with_the_one_it_cancels() {
        // A brightens sample 0 by 8 lx and B darkens it by 7: 1 lx is to come. C is elsewhere.
        let mut b = between(
            vec![10.0, 10.0],
            vec![
                (A, vec![8.0, 0.0]),
                (B, vec![-7.0, 0.0]),
                (C, vec![0.0, 1.0]),
            ],
        );
        assert_eq!(help(&mut b), None, "nothing applied, nothing out");
        b.applied(A, None);
        assert_eq!(help(&mut b), Some(B), "A alone is 7 lx of doubled light");
        b.applied(B, None);
        assert_eq!(help(&mut b), None, "A and B together are inside");
        b.applied(C, None);
        assert_eq!(help(&mut b), None);
    }

    #[test]
    fn one_pull_brings_in_helpers_until_the_seeds_are_back() {
        // A brightens sample 0 by 8 lx; B and C darken it by 4 and 3: 1 lx is to come. D
        // touches only sample 1, which A leaves alone.
        let mut b = between(
            vec![10.0, 10.0],
            vec![
                (A, vec![8.0, 0.0]),
                (B, vec![-4.0, 0.0]),
                (C, vec![-3.0, 0.0]),
                (Pending::Group(3), vec![0.0, 5.0]),
            ],
        );
        b.applied(A, None);
        let mut pull = b.pull(b.out());
        assert_eq!(pull.seeds, vec![0]);
        assert_eq!(pull.candidates.len(), 2, "D changes no seed");
        // B brings back the most (4 of the 7 lx out), then C the rest.
        let (gain, first) = b.helper(&mut pull, 0.0).unwrap();
        assert_eq!((first, gain), (B, 4.0));
        b.applied(B, None);
        let (_, second) = b.helper(&mut pull, 0.0).unwrap();
        assert_eq!(second, C);
        b.applied(C, None);
        assert_eq!(b.helper(&mut pull, 0.0), None, "the seed is back inside");
        assert!(b.out().is_empty());
    }

    /// The search in order of what candidates could bring back at most, stopping early,
    /// picks what weighing every candidate picks (the largest gain, the first on ties), and
    /// a floor only stops it where nothing reaches the floor.
    #[test]
    fn the_pruned_search_picks_what_weighing_every_candidate_picks() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32) / (1u64 << 31) as f32
        };
        let mut helpers = 0;
        for _ in 0..200 {
            let samples = 6;
            let current: Vec<f32> = (0..samples).map(|_| 20.0 * next()).collect();
            let deltas: Vec<(Pending, Vec<f32>)> = (0..12)
                .map(|g| {
                    let d = (0..samples)
                        .map(|_| {
                            if next() < 0.3 {
                                0.0
                            } else {
                                (next() - 0.5) * 20.0
                            }
                        })
                        .collect();
                    (Pending::Group(g), d)
                })
                .collect();
            let mut b = between(current, deltas);
            b.applied(Pending::Group(0), None);
            let mut pull = b.pull(b.out());
            loop {
                let out = b.still_out(&pull);
                let everything = (!out.is_empty())
                    .then(|| {
                        (0..pull.candidates.len())
                            .filter(|&i| !pull.gone[i])
                            .map(|i| (pull.gain(&out, i), i))
                            .filter(|g| g.0 > 0.0)
                            .reduce(|a, c| if c.0 > a.0 { c } else { a })
                    })
                    .flatten();
                let floor = everything.map_or(0.0, |(g, _)| g);
                // Just above the best gain, nothing may come back; at it, the best.
                let mut probe = pull.clone();
                assert_eq!(b.helper(&mut probe, floor * 1.001 + 1e-9), None);
                let found = b.helper(&mut pull, 0.0);
                assert_eq!(
                    found.map(|f| f.1),
                    everything.map(|(_, i)| pull.candidates[i].0)
                );
                let Some((_, p)) = found else { break };
                b.applied(p, None);
                helpers += 1;
            }
        }
        assert!(helpers > 50, "{helpers} helpers: the cases pull in too few");
    }

    #[test]
    fn within_the_tolerance_nothing_is_pulled_in() {
        // Sample at 100 lx going to 99: a 1 lx overshoot is within 2% of the brighter end.
        let mut b = between(vec![100.0], vec![(A, vec![1.0]), (B, vec![-2.0])]);
        b.applied(A, None);
        assert_eq!(help(&mut b), None);
        // 3 lx is not.
        let mut b = between(vec![100.0], vec![(A, vec![3.0]), (B, vec![-4.0])]);
        b.applied(A, None);
        assert_eq!(help(&mut b), Some(B));
    }

    #[test]
    fn the_visibility_share_is_what_the_samples_saw() {
        let mut b = between(vec![10.0, 10.0], vec![(A, vec![2.0, 0.0])]);
        // A stale update predicted 4 lx of unknown sign at each sample, and a known +2 at
        // the first.
        b.applied(A, Some(&[4.0, 4.0]));
        // The samples saw +3 (so 1 of visibility) and −2.
        let (measured, predicted) = b.visibility_evidence(&[13.0, 8.0]);
        assert_eq!((measured, predicted), (3.0, 8.0));
        let mut c = Calibration::new((0.01, 1.0));
        assert_eq!(c.ratio(), 1.0, "no evidence");
        c.add((measured, predicted));
        assert_eq!(c.ratio(), 0.375);
        c.age();
        assert_eq!(
            c.ratio(),
            0.375,
            "ageing weighs old evidence less, it does not change it"
        );
    }
}
