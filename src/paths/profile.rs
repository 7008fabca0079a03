//! Emission directions distributed exactly as a light's intensity profile, so that every path
//! of a light carries the same energy (paper Section 3.3): the probability of a direction is
//! its relative intensity divided by the profile's solid-angle integral.
//!
//! Directions are in the light's local frame (−Z is the emission axis, see `scene::light`).
//! Photometric tables are sampled exactly as the bilinear interpolant that
//! [`PhotometricTable::luminous_flux`] integrates: a cell is picked by its exact mass, the
//! horizontal angle from the cell's linear marginal in closed form, the vertical angle by
//! inverting the closed-form conditional CDF (safeguarded Newton).

use crate::scene::light::EmissionProfile;
use crate::scene::photometry::{PhotometricTable, PhotometricType};
use glam::{DVec3, Vec3};
use std::f64::consts::PI;

/// A sampler of directions for one emission profile.
#[derive(Clone, Debug, PartialEq)]
pub enum ProfileSampler {
    Isotropic,
    Lambertian,
    /// Cosines of the glTF spot cone angles.
    Spot {
        cos_inner: f64,
        cos_outer: f64,
    },
    Table(TableSampler),
}

impl ProfileSampler {
    pub fn new(profile: &EmissionProfile) -> ProfileSampler {
        match profile {
            EmissionProfile::Isotropic => ProfileSampler::Isotropic,
            EmissionProfile::Lambertian => ProfileSampler::Lambertian,
            EmissionProfile::Spot {
                inner_cone,
                outer_cone,
            } => ProfileSampler::Spot {
                cos_inner: (*inner_cone as f64).cos(),
                cos_outer: (*outer_cone as f64).cos(),
            },
            EmissionProfile::Photometric(t) => ProfileSampler::Table(TableSampler::new(t)),
        }
    }

    /// A direction (unit, local frame) from three uniform numbers in [0, 1).
    pub fn sample(&self, u: f32, v: f32, w: f32) -> Vec3 {
        let (u, v, w) = (u as f64, v as f64, w as f64);
        let d = match self {
            ProfileSampler::Isotropic => from_axis_cosine(1.0 - 2.0 * u, v),
            ProfileSampler::Lambertian => from_axis_cosine((1.0 - u).sqrt(), v),
            ProfileSampler::Spot {
                cos_inner,
                cos_outer,
            } => from_axis_cosine(spot_cosine(*cos_inner, *cos_outer, u), v),
            ProfileSampler::Table(t) => t.sample(w, u, v),
        };
        d.as_vec3().normalize()
    }
}

/// The direction at angle acos(μ) from −Z and azimuth 2πv around it.
fn from_axis_cosine(mu: f64, v: f64) -> DVec3 {
    let mu = mu.clamp(-1.0, 1.0);
    let s = (1.0 - mu * mu).max(0.0).sqrt();
    let phi = 2.0 * PI * v;
    DVec3::new(s * phi.cos(), s * phi.sin(), -mu)
}

/// Inverse CDF of the glTF spot profile over μ = cos θ: constant above cos inner, the
/// quadratic ramp ((μ − co)/(ci − co))² between the cones. Mass is taken from μ = 1 down.
fn spot_cosine(ci: f64, co: f64, u: f64) -> f64 {
    let w = (ci - co).max(0.0);
    let core = 1.0 - ci;
    let total = core + w / 3.0;
    let m = u * total;
    if m <= core || w == 0.0 {
        return 1.0 - m;
    }
    // ∫_μ^ci ((x − co)/w)² dx = (w³ − (μ − co)³)/(3w²) = m − core.
    let r = m - core;
    co + (w * w * w - 3.0 * w * w * r).max(0.0).cbrt()
}

/// Exact sampler of a candela table, unfolded over its symmetry onto the full angle range.
#[derive(Clone, Debug, PartialEq)]
pub struct TableSampler {
    photometric_type: PhotometricType,
    /// Horizontal node angles (radians) covering the full range.
    horizontal: Vec<f64>,
    /// Vertical node angles (radians) covering the measured range.
    vertical: Vec<f64>,
    /// Candela at every node, `values[h * vertical.len() + v]`.
    values: Vec<f64>,
    /// Cumulative mass of the cells in row-major (h, v) order, normalized to end at 1.
    cdf: Vec<f64>,
}

impl TableSampler {
    pub fn new(table: &PhotometricTable) -> TableSampler {
        let kind = table.photometric_type;
        // Every breakpoint of the interpolant in the horizontal angle is an image of a
        // measured angle under one of the symmetry maps; a superset of them keeps the
        // interpolant bilinear on every cell.
        let mut horizontal: Vec<f64> = Vec::new();
        for &a in &table.horizontal_angles {
            let images = match kind {
                PhotometricType::C => [a, 180.0 - a, 180.0 + a, 360.0 - a, 540.0 - a, a - 180.0],
                PhotometricType::B => [a, -a, a, -a, a, -a],
            };
            horizontal.extend(images);
        }
        let (lo, hi) = match kind {
            PhotometricType::C => (0.0, 360.0),
            PhotometricType::B => (-180.0, 180.0),
        };
        horizontal.extend([lo, hi]);
        horizontal.retain(|h| (lo..=hi).contains(h));
        horizontal.sort_by(f64::total_cmp);
        horizontal.dedup();
        let mirrored_vertical = kind == PhotometricType::B && table.vertical_angles[0] >= 0.0;
        let mut vertical: Vec<f64> = table.vertical_angles.clone();
        if mirrored_vertical {
            vertical.extend(table.vertical_angles.iter().map(|a| -a));
            vertical.sort_by(f64::total_cmp);
            vertical.dedup();
        }
        let values: Vec<f64> = horizontal
            .iter()
            .flat_map(|&h| vertical.iter().map(move |&v| (h, v)))
            .map(|(h, v)| table.candela_at(h, v))
            .collect();
        let horizontal: Vec<f64> = horizontal.iter().map(|a| a.to_radians()).collect();
        let vertical: Vec<f64> = vertical.iter().map(|a| a.to_radians()).collect();
        let mut sampler = TableSampler {
            photometric_type: kind,
            horizontal,
            vertical,
            values,
            cdf: Vec::new(),
        };
        let mut total = 0.0;
        let mut cdf = Vec::new();
        for i in 0..sampler.horizontal.len().saturating_sub(1) {
            for j in 0..sampler.vertical.len().saturating_sub(1) {
                total += sampler.cell_mass(i, j);
                cdf.push(total);
            }
        }
        if total > 0.0 {
            cdf.iter_mut().for_each(|c| *c /= total);
        }
        sampler.cdf = cdf;
        sampler
    }

    /// ∫∫ over the table of I dω (sr·cd): the luminous flux of the interpolant.
    pub fn flux(&self) -> f64 {
        let mut total = 0.0;
        for i in 0..self.horizontal.len().saturating_sub(1) {
            for j in 0..self.vertical.len().saturating_sub(1) {
                total += self.cell_mass(i, j);
            }
        }
        total
    }

    fn value(&self, h: usize, v: usize) -> f64 {
        self.values[h * self.vertical.len() + v]
    }

    /// ∫ w over [a, x] and ∫ (y − a)·w over [a, x], with w the solid-angle weight of the
    /// vertical angle (sin γ for Type C, cos V for Type B).
    fn weight_moments(&self, a: f64, x: f64) -> (f64, f64) {
        let d = x - a;
        match self.photometric_type {
            PhotometricType::C => (a.cos() - x.cos(), -d * x.cos() + x.sin() - a.sin()),
            PhotometricType::B => (x.sin() - a.sin(), d * x.sin() + x.cos() - a.cos()),
        }
    }

    fn weight(&self, x: f64) -> f64 {
        match self.photometric_type {
            PhotometricType::C => x.sin(),
            PhotometricType::B => x.cos(),
        }
    }

    /// ∫ of the column at horizontal node `h` times the weight over vertical cell `j`.
    fn column_cell(&self, h: usize, j: usize) -> f64 {
        let (a, b) = (self.vertical[j], self.vertical[j + 1]);
        let (w0, w1) = self.weight_moments(a, b);
        let (ia, ib) = (self.value(h, j), self.value(h, j + 1));
        (ia * w0 + (ib - ia) / (b - a) * w1).max(0.0)
    }

    fn cell_mass(&self, i: usize, j: usize) -> f64 {
        let dh = self.horizontal[i + 1] - self.horizontal[i];
        0.5 * (self.column_cell(i, j) + self.column_cell(i + 1, j)) * dh
    }

    /// A local direction: `w` picks the cell, `u` the horizontal and `v` the vertical angle.
    fn sample(&self, w: f64, u: f64, v: f64) -> DVec3 {
        if self.cdf.is_empty() || *self.cdf.last().unwrap() <= 0.0 {
            return DVec3::NEG_Z;
        }
        let cell = self
            .cdf
            .partition_point(|&c| c <= w)
            .min(self.cdf.len() - 1);
        let rows = self.vertical.len() - 1;
        let (i, j) = (cell / rows, cell % rows);
        // Horizontal fraction s from the linear marginal A(1 − s) + B s.
        let (a_mass, b_mass) = (self.column_cell(i, j), self.column_cell(i + 1, j));
        let s = if a_mass + b_mass <= 0.0 {
            u
        } else {
            let root = (a_mass * a_mass + (b_mass * b_mass - a_mass * a_mass) * u)
                .max(0.0)
                .sqrt();
            (u * (a_mass + b_mass) / (a_mass + root)).clamp(0.0, 1.0)
        };
        let h = self.horizontal[i] + s * (self.horizontal[i + 1] - self.horizontal[i]);
        // Vertical angle from the conditional density (c0 + (c1 − c0) t)·w(x).
        let c0 = (1.0 - s) * self.value(i, j) + s * self.value(i + 1, j);
        let c1 = (1.0 - s) * self.value(i, j + 1) + s * self.value(i + 1, j + 1);
        let (a, b) = (self.vertical[j], self.vertical[j + 1]);
        let cdf_at = |x: f64| {
            let (w0, w1) = self.weight_moments(a, x);
            c0 * w0 + (c1 - c0) / (b - a) * w1
        };
        let target = v * cdf_at(b);
        let (mut lo, mut hi) = (a, b);
        let mut x = a + v * (b - a);
        for _ in 0..60 {
            let f = cdf_at(x) - target;
            if f.abs() <= 1e-14 * target.abs().max(1e-300) {
                break;
            }
            if f > 0.0 {
                hi = x;
            } else {
                lo = x;
            }
            let density = (c0 + (c1 - c0) * (x - a) / (b - a)) * self.weight(x);
            let newton = x - f / density;
            x = if density > 0.0 && newton > lo && newton < hi {
                newton
            } else {
                0.5 * (lo + hi)
            };
            if hi - lo < 1e-15 {
                break;
            }
        }
        match self.photometric_type {
            PhotometricType::C => {
                let (sg, cg) = x.sin_cos();
                DVec3::new(sg * h.cos(), sg * h.sin(), -cg)
            }
            PhotometricType::B => {
                let (sv, cv) = x.sin_cos();
                DVec3::new(cv * h.sin(), sv, -cv * h.cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed-form spot inverse CDF reproduces the profile's mass in every zone.
    #[test]
    fn spot_cosine_matches_the_falloff_distribution() {
        let (ci, co) = (0.3f64.cos(), 0.7f64.cos());
        let n = 100_000;
        let zones = 20;
        let mut counts = vec![0usize; zones];
        for k in 0..n {
            let mu = spot_cosine(ci, co, (k as f64 + 0.5) / n as f64);
            assert!((co..=1.0).contains(&mu));
            let z = (((1.0 - mu) / (1.0 - co)) * zones as f64).min(zones as f64 - 1.0) as usize;
            counts[z] += 1;
        }
        let falloff = |mu: f64| crate::scene::light::spot_falloff(mu as f32, ci as f32, co as f32);
        let total: f64 = (0..200_000)
            .map(|k| falloff(co + (1.0 - co) * (k as f64 + 0.5) / 200_000.0) as f64)
            .sum();
        for (z, &count) in counts.iter().enumerate() {
            let (hi, lo) = (
                1.0 - (1.0 - co) * z as f64 / zones as f64,
                1.0 - (1.0 - co) * (z + 1) as f64 / zones as f64,
            );
            let steps = 10_000;
            let mass: f64 = (0..steps)
                .map(|k| falloff(lo + (hi - lo) * (k as f64 + 0.5) / steps as f64) as f64)
                .sum::<f64>()
                * (hi - lo)
                / steps as f64
                / ((1.0 - co) / 200_000.0 * total);
            let got = count as f64 / n as f64;
            assert!((got - mass).abs() < 2e-3, "zone {z}: {got} vs {mass}");
        }
    }
}
