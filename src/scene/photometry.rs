//! Measured luminaire photometry: IES LM-63 (1986, 1991, 1995, 2002, 2019) candela tables,
//! Type C (required) and Type B, EULUMDAT (.ldt) files, and the luminous flux integrated
//! exactly from the table.
//!
//! Angles follow LM-63: Type C vertical angles γ are measured from the nadir (the light's
//! local −Z), horizontal angles C around it from +X (C0) towards +Y (C90). Type B: horizontal
//! angles H rotate about the luminaire's lateral axis (local +Y), vertical angles V are the
//! elevation towards +Y; (H, V) = (0, 0) is the nadir.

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
    /// Parses an IES LM-63 file (any of the 1986–2019 revisions).
    pub fn parse_ies(text: &str) -> Result<PhotometricTable, PhotometryError> {
        let lines: Vec<&str> = text.lines().map(|l| l.trim_end_matches('\r')).collect();
        let err = |line: usize, message: String| PhotometryError { line, message };
        let mut i = 0;
        let first = lines.first().map(|l| l.trim()).unwrap_or("");
        let version = if let Some(v) = first
            .strip_prefix("IESNA:")
            .or_else(|| first.strip_prefix("IESNA91"))
            .or_else(|| first.strip_prefix("IES:"))
        {
            i = 1;
            let v = v.trim();
            if v.is_empty() {
                "LM-63-1991".to_string()
            } else {
                v.to_string()
            }
        } else {
            "LM-63-1986".to_string()
        };
        let mut keywords: Vec<(String, String)> = Vec::new();
        let tilt_line;
        loop {
            let Some(line) = lines.get(i) else {
                return Err(err(i, "no TILT= line found".into()));
            };
            let t = line.trim();
            i += 1;
            if let Some(rest) = t.strip_prefix("TILT=").or_else(|| t.strip_prefix("TILT =")) {
                tilt_line = (i, rest.trim().to_string());
                break;
            }
            if let Some(body) = t.strip_prefix('[') {
                if let Some(end) = body.find(']') {
                    let key = body[..end].to_string();
                    let value = body[end + 1..].trim().to_string();
                    if key == "MORE" {
                        if let Some(last) = keywords.last_mut() {
                            last.1.push('\n');
                            last.1.push_str(&value);
                            continue;
                        }
                    }
                    keywords.push((key, value));
                }
            }
            // Lines before TILT that are not keywords (1986 free text) are kept as-is nowhere:
            // they carry no photometric data.
        }
        let mut items = Vec::new();
        for (n, line) in lines.iter().enumerate().skip(i) {
            for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
                if !tok.is_empty() {
                    items.push((n + 1, tok));
                }
            }
        }
        let mut tokens = Tokens {
            items,
            pos: 0,
            last_line: lines.len(),
        };
        let tilt = tilt_line.1.clone();
        match tilt.as_str() {
            "NONE" => {}
            "INCLUDE" => {
                // Lamp-to-luminaire geometry, then tilt angle/multiplier pairs: read and
                // skip. The tilt multiplier only matters for lamps mounted off their
                // photometric position, which a scene light does not model.
                tokens.number("tilt lamp-to-luminaire geometry")?;
                let n = tokens.count("number of tilt angles")?;
                for _ in 0..2 * n {
                    tokens.number("tilt table value")?;
                }
            }
            other => {
                return Err(err(
                    tilt_line.0,
                    format!("TILT={other} refers to a separate tilt file, which is not supported; embed it with TILT=INCLUDE"),
                ))
            }
        }
        let lamp_count = tokens.number("number of lamps")?;
        let lumens_per_lamp = tokens.number("lumens per lamp")?;
        let multiplier_line = tokens.line();
        let candela_multiplier = tokens.number("candela multiplier")?;
        if candela_multiplier < 0.0 {
            return Err(err(
                multiplier_line,
                "candela multiplier must not be negative".into(),
            ));
        }
        let nv = tokens.count("number of vertical angles")?;
        let nh = tokens.count("number of horizontal angles")?;
        let type_line = tokens.line();
        let photometric_type =
            match tokens.number("photometric type")? as i64 {
                1 => PhotometricType::C,
                2 => PhotometricType::B,
                3 => return Err(err(
                    type_line,
                    "photometric type 3 (Type A) is not supported; Type C (1) and Type B (2) are"
                        .into(),
                )),
                t => {
                    return Err(err(
                        type_line,
                        format!("photometric type must be 1, 2 or 3, got {t}"),
                    ))
                }
            };
        let units_line = tokens.line();
        let to_metres = match tokens.number("units type")? as i64 {
            1 => 0.3048,
            2 => 1.0,
            u => {
                return Err(err(
                    units_line,
                    format!("units type must be 1 (feet) or 2 (metres), got {u}"),
                ))
            }
        };
        let width_m = tokens.number("luminous width")? * to_metres;
        let length_m = tokens.number("luminous length")? * to_metres;
        let height_m = tokens.number("luminous height")? * to_metres;
        let ballast_factor = tokens.number("ballast factor")?;
        // LM-63-1995/2002: "future use" (ballast-lamp photometric factor in 1991); 2019: file
        // generation type. Neither scales the table in current practice.
        tokens.number("ballast-lamp factor / file generation type")?;
        let input_watts = tokens.number("input watts")?;
        let read_angles =
            |tokens: &mut Tokens, n: usize, what: &str| -> Result<Vec<f64>, PhotometryError> {
                let mut out = Vec::with_capacity(n);
                for k in 0..n {
                    let line = tokens.line();
                    let a = tokens.number(what)?;
                    if !(-360.0..=360.0).contains(&a) {
                        return Err(err(line, format!("{what} {a} is outside −360°..360°")));
                    }
                    if k > 0 && a <= out[k - 1] {
                        return Err(err(
                            line,
                            format!(
                                "{what}s must be strictly ascending ({a} after {})",
                                out[k - 1]
                            ),
                        ));
                    }
                    out.push(a);
                }
                Ok(out)
            };
        let vertical_angles = read_angles(&mut tokens, nv, "vertical angle")?;
        let horizontal_angles = read_angles(&mut tokens, nh, "horizontal angle")?;
        let scale = candela_multiplier * ballast_factor;
        let mut candela = Vec::with_capacity(nv * nh);
        for h in 0..nh {
            for v in 0..nv {
                let line = tokens.line();
                let c = tokens.number(&format!("candela value (horizontal {h}, vertical {v})"))?;
                if c < 0.0 {
                    return Err(err(line, format!("candela value {c} is negative")));
                }
                candela.push(c * scale);
            }
        }
        let table = PhotometricTable::new(
            photometric_type,
            vertical_angles,
            horizontal_angles,
            candela,
            Some(IesHeader {
                version,
                keywords,
                tilt,
                lamp_count: lamp_count.max(0.0) as u32,
                lumens_per_lamp,
                candela_multiplier,
                width_m,
                length_m,
                height_m,
                ballast_factor,
                input_watts,
            }),
        )
        .map_err(|m| err(tokens.line(), m))?;
        Ok(table)
    }

    /// Parses a EULUMDAT (.ldt) file. Its C-planes and γ angles are Type C; the stored
    /// planes follow the file's symmetry indicator, and intensities given in cd/klm are
    /// scaled by the first lamp set's flux and the conversion factor to absolute candela.
    pub fn parse_eulumdat(text: &str) -> Result<PhotometricTable, PhotometryError> {
        let lines: Vec<&str> = text
            .lines()
            .map(|l| l.trim_end_matches('\r').trim())
            .collect();
        let err = |line: usize, message: String| PhotometryError { line, message };
        let get = |n: usize| -> Result<&str, PhotometryError> {
            lines
                .get(n - 1)
                .copied()
                .ok_or_else(|| err(n, "file ends inside the EULUMDAT header".into()))
        };
        let num = |n: usize, what: &str| -> Result<f64, PhotometryError> {
            let t = get(n)?;
            match t.replace(',', ".").parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(err(n, format!("{what}: '{t}' is not a finite number"))),
            }
        };
        let count = |n: usize, what: &str, max: usize| -> Result<usize, PhotometryError> {
            let v = num(n, what)?;
            if v.fract() != 0.0 || v < 0.0 || v > max as f64 {
                return Err(err(
                    n,
                    format!("{what} must be a whole number from 0 to {max}, got {v}"),
                ));
            }
            Ok(v as usize)
        };
        let symmetry = count(3, "symmetry indicator", 4)?;
        let mc = count(4, "number of C-planes", MAX_ANGLES)?;
        let ng = count(6, "number of intensities per C-plane", MAX_ANGLES)?;
        if mc == 0 || ng == 0 {
            return Err(err(
                if mc == 0 { 4 } else { 6 },
                "the table needs at least one C-plane and one γ angle".into(),
            ));
        }
        let conversion = num(24, "conversion factor")?;
        let sets = count(26, "number of lamp sets", 20)?;
        if sets == 0 {
            return Err(err(26, "at least one lamp set is required".into()));
        }
        // Lamp-set block: n lines each of count, type, flux, colour, CRI, watts.
        let flux_line = 27 + 2 * sets;
        let lamp_flux = num(flux_line, "total luminous flux of lamps")?;
        let after_sets = 27 + 6 * sets;
        let direct_ratios = 10;
        let mut tokens = Tokens {
            items: Vec::new(),
            pos: 0,
            last_line: lines.len(),
        };
        for (i, line) in lines
            .iter()
            .enumerate()
            .skip(after_sets - 1 + direct_ratios)
        {
            for tok in line.split_whitespace() {
                tokens.items.push((i + 1, tok));
            }
        }
        let c_all = (0..mc)
            .map(|_| tokens.number("C-plane angle"))
            .collect::<Result<Vec<_>, _>>()?;
        let gammas = (0..ng)
            .map(|_| tokens.number("γ angle"))
            .collect::<Result<Vec<_>, _>>()?;
        // Which planes the file stores, by its symmetry indicator.
        let stored: Vec<f64> = match symmetry {
            0 => c_all.clone(),
            1 => vec![0.0],
            2 => c_all.iter().copied().filter(|&c| c <= 180.0).collect(),
            3 => c_all
                .iter()
                .copied()
                .filter(|&c| (90.0..=270.0).contains(&c))
                .collect(),
            _ => c_all.iter().copied().filter(|&c| c <= 90.0).collect(),
        };
        let scale = conversion * lamp_flux.abs() / 1000.0;
        let mut candela = Vec::with_capacity(stored.len() * ng);
        for _ in 0..stored.len() * ng {
            let line = tokens.line();
            let v = tokens.number("luminous intensity")?;
            if v < 0.0 {
                return Err(err(line, format!("luminous intensity {v} is negative")));
            }
            candela.push(v * scale);
        }
        PhotometricTable::new(PhotometricType::C, gammas, stored, candela, None)
            .map_err(|m| err(tokens.line(), m))
    }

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
