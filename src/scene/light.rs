//! Light sources (paper Section 3.2): an aperture (where light leaves), an emission profile
//! (the normalized angular shape of its intensity), an intensity and a colour. Intensity and
//! colour are kept apart from transform and aperture because an edit of only those can be
//! handled by rescaling existing paths instead of re-tracing them.
//!
//! Frame: a light's local −Z is its emission axis (the glTF convention for spot lights), +X and
//! +Y span its aperture plane. Photometric Type C tables put the nadir (γ = 0) on −Z and the
//! C0 half-plane on +X, C90 on +Y.

use super::photometry::PhotometricTable;
use glam::{Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::sync::Arc;

/// Where the light is emitted from, in the light's local frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum Aperture {
    /// A singular point.
    Point,
    /// A sphere emitting from its whole surface.
    Sphere { radius: f32 },
    /// A one-sided rectangle in the local XY plane, emitting towards −Z.
    Rectangle { width: f32, height: f32 },
    /// A one-sided disk in the local XY plane, emitting towards −Z.
    Disk { radius: f32 },
    /// A one-sided convex or simple polygon in the local XY plane (counter-clockwise seen from
    /// −Z... any winding is accepted), emitting towards −Z.
    Polygon { vertices: Vec<Vec2> },
    /// Parallel light arriving along −Z (a sun). `angular_radius` (radians) of its disk;
    /// 0 is a perfectly parallel source.
    Directional { angular_radius: f32 },
}

impl Aperture {
    /// Emitting area in m² (0 for points and directional lights).
    pub fn area(&self) -> f32 {
        match self {
            Aperture::Point | Aperture::Directional { .. } => 0.0,
            Aperture::Sphere { radius } => 4.0 * PI * radius * radius,
            Aperture::Rectangle { width, height } => width * height,
            Aperture::Disk { radius } => PI * radius * radius,
            Aperture::Polygon { vertices } => polygon_area(vertices).abs(),
        }
    }
}

/// Signed area of a 2-D polygon (shoelace formula).
pub fn polygon_area(vertices: &[Vec2]) -> f32 {
    let n = vertices.len();
    (0..n)
        .map(|i| vertices[i].perp_dot(vertices[(i + 1) % n]))
        .sum::<f32>()
        * 0.5
}

/// The angular shape of a light's intensity, normalized so that its peak is 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EmissionProfile {
    /// The same intensity in every direction.
    Isotropic,
    /// Cosine falloff from −Z over the lower hemisphere (a diffuse emitter).
    Lambertian,
    /// glTF KHR_lights_punctual spot: full intensity inside `inner_cone`, then
    /// `((cosθ − cos outer)/(cos inner − cos outer))²` down to zero at `outer_cone` (radians).
    Spot { inner_cone: f32, outer_cone: f32 },
    /// A measured candela table (IES LM-63 or EULUMDAT), normalized to its peak.
    Photometric(Arc<PhotometricTable>),
}

impl EmissionProfile {
    /// Relative intensity (peak = 1) towards local direction `dir` (unit length).
    pub fn relative_intensity(&self, dir: Vec3) -> f32 {
        let cos_theta = -dir.z;
        match self {
            EmissionProfile::Isotropic => 1.0,
            EmissionProfile::Lambertian => cos_theta.max(0.0),
            EmissionProfile::Spot {
                inner_cone,
                outer_cone,
            } => spot_falloff(cos_theta, inner_cone.cos(), outer_cone.cos()),
            EmissionProfile::Photometric(t) => t.relative_intensity(dir),
        }
    }

    /// ∫ relative intensity dω over the sphere (steradians): luminous flux = peak cd × this.
    pub fn solid_angle_integral(&self) -> f64 {
        use std::f64::consts::PI;
        match self {
            EmissionProfile::Isotropic => 4.0 * PI,
            EmissionProfile::Lambertian => PI,
            EmissionProfile::Spot {
                inner_cone,
                outer_cone,
            } => {
                // ∫ f(μ) dμ over [−1, 1] times 2π, with f = 1 above cos inner and the quadratic
                // ramp between: ∫ ((μ−co)/(ci−co))² dμ over [co, ci] = (ci−co)/3.
                let ci = (*inner_cone as f64).cos();
                let co = (*outer_cone as f64).cos();
                2.0 * PI * ((1.0 - ci) + (ci - co) / 3.0)
            }
            EmissionProfile::Photometric(t) => t.solid_angle_integral(),
        }
    }
}

/// glTF spot cone falloff (KHR_lights_punctual's reference implementation).
pub fn spot_falloff(cos_theta: f32, cos_inner: f32, cos_outer: f32) -> f32 {
    let scale = 1.0 / (cos_inner - cos_outer).max(1e-4);
    let a = ((cos_theta - cos_outer) * scale).clamp(0.0, 1.0);
    a * a
}

/// How bright a light is. Which unit fits depends on the aperture: `Candela` (peak intensity)
/// or `Lumens` (total flux) for anything with a position, `Lux` for directional lights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Intensity {
    /// Peak luminous intensity in cd (the profile's maximum direction).
    Candela(f32),
    /// Total luminous flux in lm.
    Lumens(f32),
    /// Illuminance in lx on a surface facing a directional light.
    Lux(f32),
}

impl Intensity {
    pub fn value(&self) -> f32 {
        match *self {
            Intensity::Candela(v) | Intensity::Lumens(v) | Intensity::Lux(v) => v,
        }
    }
}

/// A light source placed in the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    pub name: String,
    /// World position of the aperture's centre.
    pub position: Vec3,
    /// Rotation of the light's local frame (local −Z = emission axis).
    pub rotation: Quat,
    pub aperture: Aperture,
    pub profile: EmissionProfile,
    pub intensity: Intensity,
    /// Linear RGB tint; multiplies the intensity per channel (glTF convention).
    pub color: Vec3,
    /// KHR_lights_punctual `range` (m, point and spot lights): the light's intensity is
    /// windowed by clamp(1 − (d/range)⁴, 0, 1) at distance d, the spec's recommended
    /// attenuation, and is zero from `range` on. None: it reaches everywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<f32>,
}

/// The KHR_lights_punctual range window at distance² `d2` for 1/range² `inv_range2` (0
/// for an unbounded light, which gives exactly 1): clamp(1 − (d²/range²)², 0, 1). The f32
/// steps the kernel and its twin take.
pub fn range_window(d2: f32, inv_range2: f32) -> f32 {
    if inv_range2 > 0.0 {
        let q = d2 * inv_range2;
        (1.0 - q * q).clamp(0.0, 1.0)
    } else {
        1.0
    }
}

impl Light {
    /// Peak intensity in cd (None for directional lights).
    pub fn peak_candela(&self) -> Option<f64> {
        match self.intensity {
            Intensity::Candela(cd) => Some(cd as f64),
            Intensity::Lumens(lm) => {
                let omega = self.profile.solid_angle_integral();
                Some(if omega > 0.0 { lm as f64 / omega } else { 0.0 })
            }
            Intensity::Lux(_) => None,
        }
    }

    /// Luminous flux in lm integrated from the profile (None for directional lights, whose
    /// flux depends on the area they fall on). The colour is a tint and does not enter.
    pub fn luminous_flux(&self) -> Option<f64> {
        match self.intensity {
            Intensity::Lumens(lm) => Some(lm as f64),
            _ => Some(self.peak_candela()? * self.profile.solid_angle_integral()),
        }
    }

    /// Emission axis in world space.
    pub fn direction(&self) -> Vec3 {
        self.rotation * Vec3::NEG_Z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed-form spot flux equals a numerical integral of the glTF falloff.
    #[test]
    fn spot_solid_angle_matches_quadrature() {
        let profile = EmissionProfile::Spot {
            inner_cone: 0.3,
            outer_cone: 0.7,
        };
        let n = 200_000;
        let numeric: f64 = (0..n)
            .map(|i| {
                let mu = -1.0 + 2.0 * (i as f64 + 0.5) / n as f64;
                spot_falloff(mu as f32, 0.3f32.cos(), 0.7f32.cos()) as f64 * 2.0 / n as f64
            })
            .sum::<f64>()
            * 2.0
            * std::f64::consts::PI;
        let exact = profile.solid_angle_integral();
        assert!(
            (numeric - exact).abs() / exact < 1e-4,
            "{numeric} vs {exact}"
        );
    }

    #[test]
    fn lumens_and_candela_agree_through_the_profile() {
        let mut l = Light {
            range: None,
            name: "panel".into(),
            position: Vec3::ZERO,
            rotation: Quat::IDENTITY,
            aperture: Aperture::Rectangle {
                width: 1.0,
                height: 0.5,
            },
            profile: EmissionProfile::Lambertian,
            intensity: Intensity::Lumens(1000.0),
            color: Vec3::ONE,
        };
        // A Lambertian emitter's peak intensity is Φ/π.
        assert!((l.peak_candela().unwrap() - 1000.0 / std::f64::consts::PI).abs() < 1e-9);
        l.intensity = Intensity::Candela(100.0);
        assert!((l.luminous_flux().unwrap() - 100.0 * std::f64::consts::PI).abs() < 1e-9);
        assert!((polygon_area(&[Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y]) - 1.0).abs() < 1e-6);
    }
}
