//! How seamless a transition is (issue 21): how far a whole state between an old and a new
//! converged lightmap strays outside the interval between them, texel by texel.
//!
//! A texel's *excursion* is the distance of its luminance from [min(old, new), max(old,
//! new)], over the brighter end. A state inside every interval is a blend of the two
//! lightmaps (no texel darker than both, none brighter than both): what a person watching
//! expects. A dark hole or doubled light is an excursion. The brighter end is floored at
//! 10⁻⁴ of the mean brighter end over the texels, so that a texel dark in both (0 lx) does
//! not count a rounding as a hole.

use super::Sums;
use crate::atlas::Atlas;

/// One state's excursions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Excursion {
    /// The largest excursion of any texel (a fraction of the brighter end).
    pub worst: f64,
    /// Shares of the lightmapped texels with an excursion above 2%, 10% and 30%.
    pub beyond_2: f64,
    pub beyond_10: f64,
    pub beyond_30: f64,
}

/// The luminance of each lightmapped texel of `sums` (lx), in atlas order.
fn luminances(atlas: &Atlas, scale: f32, sums: &Sums) -> Vec<f64> {
    let mut out = Vec::new();
    for (page, p) in sums.iter().zip(&atlas.pages) {
        for (s, t) in page.iter().zip(&p.texels) {
            if t.as_ref().is_none_or(|t| t.invalid) {
                continue;
            }
            let c = |k: usize| (s[k] as f64 / scale as f64) as f32;
            out.push(crate::paths::emitter::luminance(glam::Vec3::new(c(0), c(1), c(2))) as f64);
        }
    }
    out
}

/// Measures states of one transition against its two ends.
pub struct Transition {
    low: Vec<f64>,
    high: Vec<f64>,
    /// Per texel, the brighter end floored (the denominator of an excursion).
    reference: Vec<f64>,
    atlas_scale: f32,
}

impl Transition {
    pub fn new(atlas: &Atlas, scale: f32, old: &Sums, new: &Sums) -> Transition {
        let mut t = Transition::of_luminances(
            &luminances(atlas, scale, old),
            &luminances(atlas, scale, new),
        );
        t.atlas_scale = scale;
        t
    }

    /// A transition between two lists of texel luminances (lx, any texel order: what a
    /// subscriber rebuilds from f32 frames), measured with [`Transition::measure_luminances`].
    pub fn of_luminances(a: &[f64], b: &[f64]) -> Transition {
        let low: Vec<f64> = a.iter().zip(b).map(|(x, y)| x.min(*y)).collect();
        let high: Vec<f64> = a.iter().zip(b).map(|(x, y)| x.max(*y)).collect();
        let mean = high.iter().sum::<f64>() / high.len().max(1) as f64;
        let floor = (1e-4 * mean).max(f64::MIN_POSITIVE);
        let reference = high.iter().map(|h| h.max(floor)).collect();
        Transition {
            low,
            high,
            reference,
            atlas_scale: 1.0,
        }
    }

    /// Each texel's excursion in a state (atlas order, lightmapped texels).
    pub fn excursions(&self, atlas: &Atlas, state: &Sums) -> Vec<f64> {
        self.excursions_of(&luminances(atlas, self.atlas_scale, state))
    }

    /// Each texel's excursion in a state given as luminances, in the order of the ends.
    pub fn excursions_of(&self, state: &[f64]) -> Vec<f64> {
        state
            .iter()
            .zip(self.low.iter().zip(&self.high))
            .zip(&self.reference)
            .map(|((v, (lo, hi)), r)| (lo - v).max(v - hi).max(0.0) / r)
            .collect()
    }

    /// A state's excursions, summarized.
    pub fn measure(&self, atlas: &Atlas, state: &Sums) -> Excursion {
        self.summarize(&self.excursions(atlas, state))
    }

    /// [`Transition::measure`] of a state given as luminances.
    pub fn measure_luminances(&self, state: &[f64]) -> Excursion {
        self.summarize(&self.excursions_of(state))
    }

    fn summarize(&self, e: &[f64]) -> Excursion {
        let n = e.len().max(1) as f64;
        let share = |t: f64| e.iter().filter(|x| **x > t).count() as f64 / n;
        Excursion {
            worst: e.iter().copied().fold(0.0, f64::max),
            beyond_2: share(0.02),
            beyond_10: share(0.10),
            beyond_30: share(0.30),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_blend_has_no_excursion_and_a_hole_has_one() {
        let scene = crate::scene::demo::cornell();
        let atlas = crate::atlas::Atlas::build(
            scene.current(),
            &crate::atlas::AtlasSettings {
                texels_per_metre: 2.0,
                validity_rays: 0,
                ..Default::default()
            },
            None,
        )
        .unwrap();
        let lit: Sums = atlas
            .pages
            .iter()
            .map(|p| vec![[1000i64; 3]; p.texels.len()])
            .collect();
        let dim: Sums = lit
            .iter()
            .map(|p| p.iter().map(|_| [500i64; 3]).collect())
            .collect();
        let t = Transition::new(&atlas, 1000.0, &lit, &dim);
        let between: Sums = lit
            .iter()
            .map(|p| p.iter().map(|_| [700i64; 3]).collect())
            .collect();
        assert_eq!(t.measure(&atlas, &between), Excursion::default());
        // A texel at a tenth of the dim end: 0.4 of the brighter end below the interval.
        let mut hole = between.clone();
        let k = hole[0]
            .iter()
            .zip(&atlas.pages[0].texels)
            .position(|(_, t)| t.as_ref().is_some_and(|t| !t.invalid))
            .unwrap();
        hole[0][k] = [50, 50, 50];
        let m = t.measure(&atlas, &hole);
        assert!((m.worst - 0.45).abs() < 1e-6, "{m:?}");
        assert!(m.beyond_30 > 0.0 && m.beyond_30 == m.beyond_2);
    }
}
