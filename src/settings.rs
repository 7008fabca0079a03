//! The settings that decide a bake's result, shared by the bake ([`crate::bake`]), the
//! engine ([`crate::engine`]) and the server; and their one-line text form, which a journal's
//! `origin.json` records so that `kiln replay JOURNAL_DIR` rebuilds the same engine.

use crate::accumulate::AccumulateSettings;
use crate::atlas::AtlasSettings;
use crate::cluster::ClusterSettings;
use crate::paths::{Bounces, PathSettings};

/// Everything that decides a bake's result, and how probes read it.
#[derive(Clone, Debug, Default)]
pub struct BakeSettings {
    pub atlas: AtlasSettings,
    pub paths: PathSettings,
    pub clusters: ClusterSettings,
    pub accumulate: AccumulateSettings,
    /// How finely probes of the baked lights sample shadows. Not in the origin text: probes
    /// read a bake, they do not change it.
    pub probes: crate::engine::ProbeSettings,
}

/// A settings line that [`BakeSettings::from_origin_text`] cannot read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingsError {
    #[error("settings '{text}': no {key}=")]
    Missing { text: String, key: &'static str },
    #[error("settings '{text}': '{value}' is not a valid value for {key}")]
    Invalid {
        text: String,
        key: &'static str,
        value: String,
    },
}

/// The keys of [`BakeSettings::origin_text`], in the order it writes them.
const ORIGIN_KEYS: [&str; 7] = [
    "paths",
    "bounces",
    "budget",
    "k",
    "shadow_samples",
    "texels_per_metre",
    "page_size",
];

impl BakeSettings {
    /// The settings a command line can change, as one line of `key=value` pairs: what a
    /// journal's origin records. (The memory for recorded contributions and the backend are
    /// left out: the result is the same bit for bit whatever they are.) The format is the one
    /// journals have always had, so older journals still compare equal.
    pub fn origin_text(&self) -> String {
        format!(
            "paths={} bounces={:?} budget={} k={} shadow_samples={} texels_per_metre={} page_size={}",
            self.paths.paths,
            self.paths.bounces,
            self.clusters.budget,
            self.clusters.similarity.max_lights,
            self.accumulate.shadow_samples,
            self.atlas.texels_per_metre,
            self.atlas.page_size
        )
    }

    /// The settings [`BakeSettings::origin_text`] wrote, on top of the defaults.
    pub fn from_origin_text(text: &str) -> Result<BakeSettings, SettingsError> {
        let bad = |key: &'static str, value: &str| SettingsError::Invalid {
            text: text.to_string(),
            key,
            value: value.to_string(),
        };
        // Values may hold spaces (`bounces=Auto { threshold: 0.001 }`): each ends where the
        // next key starts.
        let mut starts = Vec::new();
        for key in ORIGIN_KEYS {
            let at = if text.starts_with(&format!("{key}=")) {
                Some(0)
            } else {
                text.find(&format!(" {key}=")).map(|i| i + 1)
            };
            let at = at.ok_or_else(|| SettingsError::Missing {
                text: text.to_string(),
                key,
            })?;
            starts.push((at, key));
        }
        starts.sort();
        let mut s = BakeSettings::default();
        for (i, &(at, key)) in starts.iter().enumerate() {
            let end = starts.get(i + 1).map_or(text.len(), |n| n.0);
            let value = text[at + key.len() + 1..end].trim();
            match key {
                "paths" => s.paths.paths = value.parse().map_err(|_| bad(key, value))?,
                "bounces" => {
                    s.paths.bounces = parse_bounces(value).ok_or_else(|| bad(key, value))?
                }
                "budget" => s.clusters.budget = value.parse().map_err(|_| bad(key, value))?,
                "k" => {
                    s.clusters.similarity.max_lights = value.parse().map_err(|_| bad(key, value))?
                }
                "shadow_samples" => {
                    s.accumulate.shadow_samples = value.parse().map_err(|_| bad(key, value))?
                }
                "texels_per_metre" => {
                    s.atlas.texels_per_metre = value
                        .parse::<f32>()
                        .ok()
                        .filter(|t| t.is_finite() && *t > 0.0)
                        .ok_or_else(|| bad(key, value))?
                }
                "page_size" => s.atlas.page_size = value.parse().map_err(|_| bad(key, value))?,
                _ => unreachable!("every key of ORIGIN_KEYS is handled"),
            }
        }
        Ok(s)
    }
}

/// `Fixed(3)` or `Auto { threshold: 0.001 }`: [`Bounces`] as `{:?}` writes it.
fn parse_bounces(value: &str) -> Option<Bounces> {
    if let Some(n) = value
        .strip_prefix("Fixed(")
        .and_then(|v| v.strip_suffix(')'))
    {
        return n.trim().parse().ok().map(Bounces::Fixed);
    }
    let t = value
        .strip_prefix("Auto {")?
        .strip_suffix('}')?
        .trim()
        .strip_prefix("threshold:")?
        .trim()
        .parse::<f32>()
        .ok()
        .filter(|t| t.is_finite() && *t >= 0.0)?;
    Some(Bounces::Auto { threshold: t })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_text_round_trips_every_setting_it_names() {
        let mut s = BakeSettings::default();
        s.paths.paths = 12_345;
        s.clusters.budget = 77;
        s.clusters.similarity.max_lights = 3;
        s.accumulate.shadow_samples = 9;
        s.atlas.texels_per_metre = 7.3;
        s.atlas.page_size = 512;
        for bounces in [
            Bounces::Fixed(0),
            Bounces::Fixed(5),
            Bounces::Auto { threshold: 1e-3 },
        ] {
            s.paths.bounces = bounces;
            let text = s.origin_text();
            let back = BakeSettings::from_origin_text(&text).unwrap();
            assert_eq!(back.origin_text(), text);
            assert_eq!(back.paths, s.paths);
            assert_eq!(back.atlas.texels_per_metre.to_bits(), 7.3f32.to_bits());
        }
    }

    #[test]
    fn a_journal_of_an_older_server_reads() {
        // Written by `kiln serve` before the settings had a parser.
        let text = "paths=50000 bounces=Auto { threshold: 0.001 } budget=512 k=4 shadow_samples=1 texels_per_metre=8 page_size=1024";
        let s = BakeSettings::from_origin_text(text).unwrap();
        assert_eq!(s.paths.paths, 50_000);
        assert_eq!(s.clusters.budget, 512);
        assert_eq!(s.accumulate.shadow_samples, 1);
        assert_eq!(s.atlas.texels_per_metre, 8.0);
        assert_eq!(s.origin_text(), text);
    }

    #[test]
    fn damaged_settings_are_refused_with_the_key_named() {
        let e = BakeSettings::from_origin_text("paths=1 bounces=Fixed(2) budget=x k=4 shadow_samples=1 texels_per_metre=8 page_size=1024")
            .unwrap_err().to_string();
        assert!(e.contains("budget"), "{e}");
        let e = BakeSettings::from_origin_text("paths=1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no bounces="), "{e}");
        let e = BakeSettings::from_origin_text("paths=1 bounces=Auto { threshold: nan } budget=1 k=4 shadow_samples=1 texels_per_metre=8 page_size=1024").unwrap_err().to_string();
        assert!(e.contains("bounces"), "{e}");
    }
}
