//! The IES LM-63 parser (1986, 1991, 1995, 2002 and 2019 formats; Type A, B and C tables):
//! keywords, TILT, the angle lists and the candela table, errors naming the line.

use super::*;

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
}
