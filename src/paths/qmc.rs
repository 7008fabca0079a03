//! The quasi-Monte Carlo numbers of a path (paper Section 3.3, invariant 3, docs/invariants.md).
//!
//! Path `i` of an emitter always draws the same numbers for the same purpose: an Owen-scrambled
//! Sobol sequence (`sobol_burley`) at index `i`, with a fixed dimension layout per bounce. A
//! path re-traced in an edited scene therefore changes only where the geometry or materials it
//! meets changed, and a validated path store equals a fresh trace bit for bit.
//!
//! `sobol_burley` supports 2^16 indices per sequence. Larger emitters are split into blocks of
//! 2^16 paths, each block its own independently scrambled sequence (block number folded into
//! the seed): every block is stratified on its own, and the union is still unbiased.

use glam::Vec3;

/// Dimensions used by emission: element pick, two for the position, three for the direction.
const EMISSION_DIMENSIONS: u32 = 6;
/// Dimensions per surface hit: Russian roulette, two for the scattered direction.
const DIMENSIONS_PER_HIT: u32 = 3;
/// Most surface hits a path can have; bounded by the 256 dimensions of the sequence.
pub const MAX_HITS: usize = 64;
const _: () = assert!(
    EMISSION_DIMENSIONS + DIMENSIONS_PER_HIT * MAX_HITS as u32 <= sobol_burley::NUM_DIMENSIONS
);

const BLOCK_BITS: u32 = 16;

/// Which emission number is asked for.
#[derive(Clone, Copy, Debug)]
pub enum EmissionDimension {
    /// Picks the emitting element (triangle of a mesh or polygon, side of a surface).
    Element = 0,
    PositionU = 1,
    PositionV = 2,
    DirectionU = 3,
    DirectionV = 4,
    /// Third direction number: the cell of a photometric table.
    DirectionCell = 5,
}

/// Which number at a surface hit is asked for.
#[derive(Clone, Copy, Debug)]
pub enum HitDimension {
    RussianRoulette = 0,
    DirectionU = 1,
    DirectionV = 2,
}

/// The number source of one path.
#[derive(Clone, Copy, Debug)]
pub struct PathSampler {
    index: u32,
    seed: u32,
}

impl PathSampler {
    /// The sampler of path `path` of the emitter whose sequences are seeded by `emitter_seed`.
    pub fn new(emitter_seed: u32, path: u32) -> PathSampler {
        let block = path >> BLOCK_BITS;
        PathSampler {
            index: path & ((1 << BLOCK_BITS) - 1),
            seed: hash(emitter_seed ^ hash(block.wrapping_add(0x3c6e_f372))),
        }
    }

    pub fn emission(&self, d: EmissionDimension) -> f32 {
        sobol_burley::sample(self.index, d as u32, self.seed)
    }

    /// A number of surface hit `hit` (0 = the first surface the path meets).
    pub fn hit(&self, hit: usize, d: HitDimension) -> f32 {
        debug_assert!(hit < MAX_HITS);
        let dim = EMISSION_DIMENSIONS + DIMENSIONS_PER_HIT * hit as u32 + d as u32;
        sobol_burley::sample(self.index, dim, self.seed)
    }
}

/// A 32-bit integer hash (lowbias32, by Chris Wellons) to derive seeds from ids.
pub fn hash(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// An orthonormal basis (t, b) completing unit vector `n` (Duff et al. 2017, branchless).
pub fn orthonormal_basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

/// A cosine-distributed direction about unit vector `n` (Malley's method on a concentric disk).
pub fn cosine_hemisphere(n: Vec3, u: f32, v: f32) -> Vec3 {
    let (x, y) = concentric_disk(u, v);
    let z = (1.0 - x * x - y * y).max(0.0).sqrt();
    let (t, b) = orthonormal_basis(n);
    (t * x + b * y + n * z).normalize()
}

/// Shirley–Chiu concentric map of the unit square onto the unit disk (area preserving).
pub fn concentric_disk(u: f32, v: f32) -> (f32, f32) {
    let a = 2.0 * u - 1.0;
    let b = 2.0 * v - 1.0;
    if a == 0.0 && b == 0.0 {
        return (0.0, 0.0);
    }
    let (r, phi) = if a.abs() > b.abs() {
        (a, std::f32::consts::FRAC_PI_4 * (b / a))
    } else {
        (
            b,
            std::f32::consts::FRAC_PI_2 - std::f32::consts::FRAC_PI_4 * (a / b),
        )
    };
    (r * phi.cos(), r * phi.sin())
}

/// A uniformly distributed point of a triangle (barycentric square-root map).
pub fn triangle_point(p: [Vec3; 3], u: f32, v: f32) -> Vec3 {
    let su = u.sqrt();
    p[0] * (1.0 - su) + p[1] * (su * (1.0 - v)) + p[2] * (su * v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn basis_is_orthonormal_for_any_normal() {
        for n in [
            Vec3::Z,
            Vec3::NEG_Z,
            Vec3::X,
            Vec3::new(0.0, -1.0, 1e-9).normalize(),
            Vec3::new(1.0, 2.0, -3.0).normalize(),
        ] {
            let (t, b) = orthonormal_basis(n);
            assert!((t.length() - 1.0).abs() < 1e-5 && (b.length() - 1.0).abs() < 1e-5);
            assert!(t.dot(n).abs() < 1e-5 && b.dot(n).abs() < 1e-5 && t.dot(b).abs() < 1e-5);
        }
    }

    /// Paths in different 2^16 blocks draw from different sequences; the same path always
    /// draws the same numbers.
    #[test]
    fn samplers_are_deterministic_and_blocks_differ() {
        let a = PathSampler::new(7, 5);
        let b = PathSampler::new(7, 5 + (1 << 16));
        assert_eq!(
            a.emission(EmissionDimension::DirectionU).to_bits(),
            PathSampler::new(7, 5)
                .emission(EmissionDimension::DirectionU)
                .to_bits()
        );
        assert_ne!(
            a.emission(EmissionDimension::DirectionU),
            b.emission(EmissionDimension::DirectionU)
        );
        let last = a.hit(MAX_HITS - 1, HitDimension::DirectionV);
        assert!((0.0..1.0).contains(&last));
    }

    /// Cosine sampling: the mean of cos θ over a cosine-weighted hemisphere is 2/3.
    #[test]
    fn cosine_hemisphere_has_the_right_mean() {
        let n = Vec3::new(0.3, -0.5, 0.8).normalize();
        let count = 4096;
        let mean: f64 = (0..count)
            .map(|i| {
                let p = PathSampler::new(3, i);
                let d = cosine_hemisphere(
                    n,
                    p.hit(0, HitDimension::DirectionU),
                    p.hit(0, HitDimension::DirectionV),
                );
                assert!(d.dot(n) >= -1e-6);
                d.dot(n) as f64
            })
            .sum::<f64>()
            / count as f64;
        assert!((mean - 2.0 / 3.0).abs() < 2e-3, "mean cos {mean}");
    }
}
