//! A full bake of one scene from scratch: the update engine ([`crate::engine`]) built on the
//! scene (atlas, particle paths, clusters) and stepped until converged, so a bake and an
//! incrementally updated lightmap are one code path. Plus the probe-point parser the CLI
//! uses.

use crate::accumulate::{AccumulateStats, Backend};
use crate::engine::{Engine, EngineError, StepBudget};
use crate::scene::Scene;
use crate::settings::BakeSettings;
use glam::Vec3;
use std::time::Instant;

/// Progress of a bake, for a progress bar: (stage, done, total).
pub type Progress<'a> = &'a mut dyn FnMut(&str, u64, u64);

/// Time spent per stage and work counters.
#[derive(Clone, Debug, Default)]
pub struct BakeReport {
    pub atlas_s: f64,
    pub paths_s: f64,
    pub clusters_s: f64,
    pub accumulate_s: f64,
    pub texels: usize,
    pub paths: u64,
    pub vpls: u64,
    pub selected_nodes: usize,
    pub virtual_lights: usize,
    pub accumulate: AccumulateStats,
}

/// A bake from scratch: an [`Engine`] on the scene stepped until converged.
pub struct Bake {
    pub engine: Engine,
    pub report: BakeReport,
}

impl Bake {
    /// Bakes `scene` from scratch through the engine. It records no contributions
    /// ([`crate::accumulate::contribution`]): a bake from scratch takes no light out.
    pub fn run(
        scene: Scene,
        settings: BakeSettings,
        backend: Backend,
        progress: Progress,
    ) -> Result<Bake, EngineError> {
        Bake::from_scratch(settings, progress, |s| Engine::new(scene, s, backend))
    }

    /// Bakes `scene` from scratch with a given layout ([`Engine::with_layout`]): the scene a
    /// server's edits led to, laid out as that server laid it out.
    pub fn run_with_layout(
        scene: Scene,
        layout: crate::engine::Layout,
        settings: BakeSettings,
        backend: Backend,
        progress: Progress,
    ) -> Result<Bake, EngineError> {
        Bake::from_scratch(settings, progress, |s| {
            Engine::with_layout(scene, layout, s, backend)
        })
    }

    /// Builds the engine without recording contributions and bakes it.
    fn from_scratch(
        mut settings: BakeSettings,
        progress: Progress,
        build: impl FnOnce(BakeSettings) -> Result<Engine, EngineError>,
    ) -> Result<Bake, EngineError> {
        settings.accumulate.contribution_cache_mib = 0;
        progress("setup", 0, 1);
        Bake::of(build(settings)?, progress)
    }

    /// Steps an engine with nothing baked to convergence.
    fn of(mut engine: Engine, progress: Progress) -> Result<Bake, EngineError> {
        let setup = engine.setup_times();
        let mut report = BakeReport {
            atlas_s: setup.atlas_s,
            paths_s: setup.paths_s,
            clusters_s: setup.clusters_s,
            texels: engine.tile_texels() as usize,
            paths: engine.store().path_count(),
            ..Default::default()
        };
        let t = Instant::now();
        // Large steps: a bake has no viewer waiting between updates.
        let budget = StepBudget {
            paths: 1 << 20,
            updates: 256,
        };
        let mut done = 0u64;
        loop {
            let r = engine.step(budget)?;
            report.accumulate.evaluations += r.texel_light_evaluations;
            report.accumulate.culled += r.texel_light_culled;
            report.accumulate.unoccluded += r.texel_light_unoccluded;
            done += r.updates;
            let pending = engine.estimate().pending_updates as u64;
            progress("updates", done, done + pending);
            if r.converged {
                break;
            }
        }
        report.accumulate_s = t.elapsed().as_secs_f64();
        report.vpls = engine.clusters().octree().node(0).aggregate.count;
        report.selected_nodes = engine.clusters().selected().len();
        report.virtual_lights = engine.baked_lights().len();
        Ok(Bake { engine, report })
    }
}

/// A line of a probe-point file that is not a point: its 1-based number and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {message}")]
pub struct ProbePointError {
    pub line: usize,
    pub message: String,
}

/// Parses probe points: one `x y z nx ny nz` per line (blank lines and `#` comments
/// skipped). Errors name the line.
pub fn parse_probe_points(text: &str) -> Result<Vec<(Vec3, Vec3)>, ProbePointError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let error = |message: String| ProbePointError {
            line: i + 1,
            message,
        };
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let values: Vec<f32> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<f32>()
                    .map_err(|_| error(format!("'{s}' is not a number")))
            })
            .collect::<Result<_, _>>()?;
        if values.len() != 6 {
            return Err(error(format!(
                "expected 6 numbers (x y z nx ny nz), found {}",
                values.len()
            )));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(error("non-finite value".into()));
        }
        let n = Vec3::new(values[3], values[4], values[5]);
        if n.length_squared() == 0.0 {
            return Err(error("the normal is zero".into()));
        }
        out.push((Vec3::new(values[0], values[1], values[2]), n.normalize()));
    }
    Ok(out)
}
