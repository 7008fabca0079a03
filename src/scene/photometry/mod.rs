//! Measured luminaire photometry: IES LM-63 (1986, 1991, 1995, 2002, 2019) candela tables,
//! Type C (required) and Type B, EULUMDAT (.ldt) files, and the luminous flux integrated
//! exactly from the table.
//!
//! Angles follow LM-63: Type C vertical angles γ are measured from the nadir (the light's
//! local −Z), horizontal angles C around it from +X (C0) towards +Y (C90). Type B: horizontal
//! angles H rotate about the luminaire's lateral axis (local +Y), vertical angles V are the
//! elevation towards +Y; (H, V) = (0, 0) is the nadir.

mod eulumdat;
mod ies;

use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Which photometric coordinate system the table uses (LM-63 field "photometric type").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PhotometricType {
    /// Type C: vertical axis through the luminaire (architectural and road lighting).
    C,
    /// Type B: horizontal polar axis (floodlights).
    B,
}

/// Header fields of an LM-63 file that a user may want to see.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IesHeader {
    /// "LM-63-2002" etc.; "LM-63-1986" when the file has no version line.
    pub version: String,
    /// Keyword lines (`[MANUFAC] ...`), in file order; `[MORE]` lines are joined to the previous.
    pub keywords: Vec<(String, String)>,
    pub tilt: String,
    pub lamp_count: u32,
    /// Rated lumens per lamp, or −1 for absolute photometry.
    pub lumens_per_lamp: f64,
    pub candela_multiplier: f64,
    /// Luminous opening in metres (converted from feet where the file says so).
    pub width_m: f64,
    pub length_m: f64,
    pub height_m: f64,
    pub ballast_factor: f64,
    pub input_watts: f64,
}

/// A candela table. Values are absolute candela (multipliers applied).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhotometricTable {
    pub photometric_type: PhotometricType,
    /// Vertical angles in degrees, strictly ascending.
    pub vertical_angles: Vec<f64>,
    /// Horizontal angles in degrees, strictly ascending.
    pub horizontal_angles: Vec<f64>,
    /// `candela[h * vertical_angles.len() + v]`.
    pub candela: Vec<f64>,
    pub peak_candela: f64,
    pub header: Option<IesHeader>,
}

/// A malformed photometric file: what is wrong and on which line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PhotometryError {
    pub line: usize,
    pub message: String,
}

impl fmt::Display for PhotometryError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.message)
    }
}

impl std::error::Error for PhotometryError {}

/// Upper bound on angle counts: real files have a few hundred at most.
const MAX_ANGLES: usize = 10_000;

struct Tokens<'a> {
    items: Vec<(usize, &'a str)>,
    pos: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn number(&mut self, what: &str) -> Result<f64, PhotometryError> {
        let Some(&(line, tok)) = self.items.get(self.pos) else {
            return Err(PhotometryError {
                line: self.last_line,
                message: format!("file ends where {what} was expected"),
            });
        };
        self.pos += 1;
        match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(PhotometryError {
                line,
                message: format!("{what}: '{tok}' is not a finite number"),
            }),
        }
    }

    fn count(&mut self, what: &str) -> Result<usize, PhotometryError> {
        let line = self.items.get(self.pos).map_or(self.last_line, |t| t.0);
        let v = self.number(what)?;
        if v.fract() != 0.0 || v < 1.0 || v > MAX_ANGLES as f64 {
            return Err(PhotometryError {
                line,
                message: format!("{what} must be a whole number from 1 to {MAX_ANGLES}, got {v}"),
            });
        }
        Ok(v as usize)
    }

    fn line(&self) -> usize {
        self.items.get(self.pos).map_or(self.last_line, |t| t.0)
    }
}

impl PhotometricTable {
    /// Builds a table from angles and values, checking the angle ranges the coordinate
    /// system allows.
    pub fn new(
        photometric_type: PhotometricType,
        vertical_angles: Vec<f64>,
        horizontal_angles: Vec<f64>,
        candela: Vec<f64>,
        header: Option<IesHeader>,
    ) -> Result<PhotometricTable, String> {
        if candela.len() != vertical_angles.len() * horizontal_angles.len() {
            return Err("candela count differs from vertical × horizontal angle count".into());
        }
        if vertical_angles.is_empty() || horizontal_angles.is_empty() {
            return Err("angle lists must not be empty".into());
        }
        let ascending =
            |a: &[f64]| a.iter().all(|x| x.is_finite()) && a.windows(2).all(|w| w[0] < w[1]);
        if !ascending(&vertical_angles) || !ascending(&horizontal_angles) {
            return Err("angles must be finite and strictly ascending".into());
        }
        if candela.iter().any(|c| !c.is_finite() || *c < 0.0) {
            return Err("candela values must be finite and non-negative".into());
        }
        let (v0, v1) = (vertical_angles[0], *vertical_angles.last().unwrap());
        let (h0, h1) = (horizontal_angles[0], *horizontal_angles.last().unwrap());
        match photometric_type {
            PhotometricType::C => {
                if v0 < 0.0 || v1 > 180.0 {
                    return Err(format!(
                        "Type C vertical angles must lie in 0°..180°, got {v0}..{v1}"
                    ));
                }
                if h0 < 0.0 || h1 > 360.0 {
                    return Err(format!(
                        "Type C horizontal angles must lie in 0°..360°, got {h0}..{h1}"
                    ));
                }
            }
            PhotometricType::B => {
                if v0 < -90.0 || v1 > 90.0 || h0 < -90.0 || h1 > 90.0 {
                    return Err("Type B angles must lie in −90°..90°".into());
                }
            }
        }
        let peak_candela = candela.iter().copied().fold(0.0, f64::max);
        Ok(PhotometricTable {
            photometric_type,
            vertical_angles,
            horizontal_angles,
            candela,
            peak_candela,
            header,
        })
    }

    /// Re-checks a table that arrived from outside (e.g. deserialized in an edit).
    pub fn validate(&self) -> Result<(), String> {
        if self.vertical_angles.len() > MAX_ANGLES || self.horizontal_angles.len() > MAX_ANGLES {
            return Err(format!("at most {MAX_ANGLES} angles per axis"));
        }
        let rebuilt = PhotometricTable::new(
            self.photometric_type,
            self.vertical_angles.clone(),
            self.horizontal_angles.clone(),
            self.candela.clone(),
            None,
        )?;
        if rebuilt.peak_candela != self.peak_candela {
            return Err("peak_candela does not match the table".into());
        }
        Ok(())
    }

    fn value(&self, h: usize, v: usize) -> f64 {
        self.candela[h * self.vertical_angles.len() + v]
    }

    /// Candela along a vertical column at horizontal index `h`, linearly interpolated in the
    /// vertical angle; zero outside the measured range.
    fn column(&self, h: usize, angle: f64) -> f64 {
        let va = &self.vertical_angles;
        if angle < va[0] || angle > *va.last().unwrap() {
            return 0.0;
        }
        if va.len() == 1 {
            return self.value(h, 0);
        }
        let k = va.partition_point(|&a| a <= angle).clamp(1, va.len() - 1);
        let t = (angle - va[k - 1]) / (va[k] - va[k - 1]);
        self.value(h, k - 1) * (1.0 - t) + self.value(h, k) * t
    }

    /// How the measured horizontal range is replicated around the axis.
    fn horizontal_symmetry(&self) -> HorizontalSymmetry {
        let ha = &self.horizontal_angles;
        let (h0, h1) = (ha[0], *ha.last().unwrap());
        match self.photometric_type {
            PhotometricType::C if ha.len() == 1 => HorizontalSymmetry::Axial,
            PhotometricType::C if h0 == 0.0 && h1 == 90.0 => HorizontalSymmetry::Quadrant,
            PhotometricType::C if h0 == 0.0 && h1 == 180.0 => HorizontalSymmetry::Bilateral0To180,
            PhotometricType::C if h0 == 90.0 && h1 == 270.0 => HorizontalSymmetry::Bilateral90To270,
            PhotometricType::C => HorizontalSymmetry::Full,
            PhotometricType::B if ha.len() == 1 => HorizontalSymmetry::Axial,
            PhotometricType::B if h0 == 0.0 => HorizontalSymmetry::MirrorB,
            PhotometricType::B => HorizontalSymmetry::Full,
        }
    }

    /// Candela towards the table angles (degrees), applying the symmetry the file implies.
    pub fn candela_at(&self, horizontal: f64, vertical: f64) -> f64 {
        let ha = &self.horizontal_angles;
        let mut h = horizontal;
        match self.horizontal_symmetry() {
            HorizontalSymmetry::Axial => return self.column(0, vertical),
            HorizontalSymmetry::Quadrant => {
                h = h.rem_euclid(360.0);
                if h > 180.0 {
                    h = 360.0 - h;
                }
                if h > 90.0 {
                    h = 180.0 - h;
                }
            }
            HorizontalSymmetry::Bilateral0To180 => {
                h = h.rem_euclid(360.0);
                if h > 180.0 {
                    h = 360.0 - h;
                }
            }
            HorizontalSymmetry::Bilateral90To270 => {
                h = h.rem_euclid(360.0);
                if h < 90.0 {
                    h = 180.0 - h;
                } else if h > 270.0 {
                    h = 540.0 - h;
                }
            }
            HorizontalSymmetry::MirrorB => h = h.abs(),
            HorizontalSymmetry::Full => {
                if self.photometric_type == PhotometricType::C {
                    h = h.rem_euclid(360.0);
                }
            }
        }
        let vertical =
            if self.photometric_type == PhotometricType::B && self.vertical_angles[0] >= 0.0 {
                vertical.abs()
            } else {
                vertical
            };
        let (h0, h1) = (ha[0], *ha.last().unwrap());
        if h <= h0 || h >= h1 {
            // Outside the measured span (only possible for Full): Type C wraps from the last
            // column back to the first at h0 + 360°; Type B has no light there.
            if self.photometric_type == PhotometricType::C && ha.len() > 1 {
                let span = h0 + 360.0 - h1;
                if h == h0 {
                    return self.column(0, vertical);
                }
                if h == h1 || span <= 0.0 {
                    return self.column(ha.len() - 1, vertical);
                }
                let d = if h > h1 { h - h1 } else { h + 360.0 - h1 };
                let t = (d / span).clamp(0.0, 1.0);
                return self.column(ha.len() - 1, vertical) * (1.0 - t)
                    + self.column(0, vertical) * t;
            }
            if h == h0 {
                return self.column(0, vertical);
            }
            if h == h1 {
                return self.column(ha.len() - 1, vertical);
            }
            return 0.0;
        }
        let k = ha.partition_point(|&a| a <= h).clamp(1, ha.len() - 1);
        let t = (h - ha[k - 1]) / (ha[k] - ha[k - 1]);
        self.column(k - 1, vertical) * (1.0 - t) + self.column(k, vertical) * t
    }

    /// Table angles (horizontal, vertical) in degrees of a local direction.
    pub fn angles_of(&self, dir: Vec3) -> (f64, f64) {
        let d = dir.as_dvec3().normalize_or_zero();
        match self.photometric_type {
            PhotometricType::C => {
                let gamma = (-d.z).clamp(-1.0, 1.0).acos().to_degrees();
                let c = d.y.atan2(d.x).to_degrees().rem_euclid(360.0);
                (c, gamma)
            }
            PhotometricType::B => {
                let v = d.y.clamp(-1.0, 1.0).asin().to_degrees();
                let h = d.x.atan2(-d.z).to_degrees();
                (h, v)
            }
        }
    }

    /// Candela towards a local direction divided by the peak (0 for an all-dark table).
    pub fn relative_intensity(&self, dir: Vec3) -> f32 {
        if self.peak_candela <= 0.0 {
            return 0.0;
        }
        let (h, v) = self.angles_of(dir);
        (self.candela_at(h, v) / self.peak_candela) as f32
    }

    /// Total luminous flux in lm: the exact integral over the sphere of the table interpolated
    /// bilinearly in its angles, with the symmetry its horizontal range implies.
    pub fn luminous_flux(&self) -> f64 {
        let ha: Vec<f64> = self
            .horizontal_angles
            .iter()
            .map(|a| a.to_radians())
            .collect();
        let column_integral = |h: usize| self.column_integral(h);
        let g: Vec<f64> = (0..ha.len()).map(column_integral).collect();
        // Trapezoid in the horizontal angle is exact for a bilinear interpolant.
        let trapezoid = |from: usize, to: usize| -> f64 {
            (from..to)
                .map(|k| 0.5 * (g[k] + g[k + 1]) * (ha[k + 1] - ha[k]))
                .sum()
        };
        let n = ha.len();
        use std::f64::consts::PI;
        match self.horizontal_symmetry() {
            HorizontalSymmetry::Axial => {
                let full = if self.photometric_type == PhotometricType::C {
                    2.0 * PI
                } else {
                    PI
                };
                g[0] * full
            }
            HorizontalSymmetry::Quadrant => 4.0 * trapezoid(0, n - 1),
            HorizontalSymmetry::Bilateral0To180 | HorizontalSymmetry::Bilateral90To270 => {
                2.0 * trapezoid(0, n - 1)
            }
            HorizontalSymmetry::MirrorB => 2.0 * trapezoid(0, n - 1),
            HorizontalSymmetry::Full => {
                let mut total = trapezoid(0, n - 1);
                if self.photometric_type == PhotometricType::C {
                    let wrap = ha[0] + 2.0 * PI - ha[n - 1];
                    if wrap > 1e-9 {
                        total += 0.5 * (g[n - 1] + g[0]) * wrap;
                    }
                }
                total
            }
        }
    }

    /// ∫ relative intensity dω (sr): flux divided by peak.
    pub fn solid_angle_integral(&self) -> f64 {
        if self.peak_candela > 0.0 {
            self.luminous_flux() / self.peak_candela
        } else {
            0.0
        }
    }

    /// ∫ I(angle) w(angle) d(angle) along column `h` with I linear between samples; the
    /// weight is sin γ for Type C and cos V for Type B (the solid-angle element).
    fn column_integral(&self, h: usize) -> f64 {
        let va: Vec<f64> = self
            .vertical_angles
            .iter()
            .map(|a| a.to_radians())
            .collect();
        let mut sum = 0.0;
        for k in 0..va.len().saturating_sub(1) {
            let (a, b) = (va[k], va[k + 1]);
            let (ia, ib) = (self.value(h, k), self.value(h, k + 1));
            let d = b - a;
            let (w0, w1) = match self.photometric_type {
                // ∫ sin = cos a − cos b; ∫ (x−a) sin x dx = −d cos b + sin b − sin a
                PhotometricType::C => (a.cos() - b.cos(), -d * b.cos() + b.sin() - a.sin()),
                // ∫ cos = sin b − sin a; ∫ (x−a) cos x dx = d sin b + cos b − cos a
                PhotometricType::B => (b.sin() - a.sin(), d * b.sin() + b.cos() - a.cos()),
            };
            sum += ia * w0 + (ib - ia) / d * w1;
        }
        if self.photometric_type == PhotometricType::B && self.vertical_angles[0] >= 0.0 {
            sum *= 2.0; // V given for 0..90 only: mirrored below the horizontal plane.
        }
        sum
    }

    /// The LM-63 "10° zonal lumen" estimate (for comparison with photometric reports):
    /// the interpolated candela at each zone's mid angle times the zone's solid angle.
    pub fn zonal_lumens(&self, zone_deg: f64) -> f64 {
        use std::f64::consts::PI;
        let zones = (180.0 / zone_deg).round() as usize;
        let steps_h = 72;
        let mut total = 0.0;
        for z in 0..zones {
            let (g0, g1) = (
                (z as f64 * zone_deg).to_radians(),
                ((z + 1) as f64 * zone_deg).to_radians(),
            );
            let mid = (z as f64 + 0.5) * zone_deg;
            let omega = 2.0 * PI * (g0.cos() - g1.cos());
            let mean: f64 = (0..steps_h)
                .map(|k| {
                    let c = (k as f64 + 0.5) * 360.0 / steps_h as f64;
                    match self.photometric_type {
                        PhotometricType::C => self.candela_at(c, mid),
                        PhotometricType::B => {
                            let theta = mid.to_radians();
                            let phi = c.to_radians();
                            let dir = Vec3::new(
                                (theta.sin() * phi.cos()) as f32,
                                (theta.sin() * phi.sin()) as f32,
                                -theta.cos() as f32,
                            );
                            let (h, v) = self.angles_of(dir);
                            self.candela_at(h, v)
                        }
                    }
                })
                .sum::<f64>()
                / steps_h as f64;
            total += mean * omega;
        }
        total
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum HorizontalSymmetry {
    Axial,
    Quadrant,
    Bilateral0To180,
    Bilateral90To270,
    MirrorB,
    Full,
}
