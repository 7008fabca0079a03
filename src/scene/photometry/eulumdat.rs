//! The EULUMDAT (.ldt) parser: the fixed line layout, the symmetry indicator, the C-plane
//! and γ lists and the intensities in cd/klm, errors naming the line.

use super::*;

impl PhotometricTable {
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
}
