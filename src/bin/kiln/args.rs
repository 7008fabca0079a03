//! The arguments the commands share, as clap `Args` that each command flattens: where the
//! scene comes from, the settings that decide a bake's result, and the engine's pacing. One
//! set of defaults (the library's) and one validation for `bake`, `replay` and `serve`;
//! usage errors exit 2, as clap's own do.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use kiln::accumulate::AccumulateSettings;
use kiln::atlas::AtlasSettings;
use kiln::cluster::ClusterSettings;
use kiln::paths::{Bounces, PathSettings};
use kiln::scene::{demo, gltf_import, Scene};
use kiln::settings::BakeSettings;
use std::path::{Path, PathBuf};

/// Exit code of a usage error (clap's own, and ours found after parsing).
pub const EXIT_USAGE: i32 = 2;

/// A usage error found after parsing (flags that cannot go together): `main` exits 2 on it.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// Where the scene comes from: a file or a built-in demo.
#[derive(Args, Clone, Debug)]
pub struct SceneArgs {
    /// A .glb/.gltf scene; omit with --demo.
    #[arg(value_name = "SCENE", conflicts_with = "demo")]
    pub scene: Option<PathBuf>,
    /// A built-in demo scene instead of a file.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(demo::DEMO_NAMES))]
    pub demo: Option<String>,
    /// Demo size (warehouse bays per side, 1..200; furnace radius in m; office rooms, 2..64).
    #[arg(long, requires = "demo", value_parser = positive_f32)]
    pub size: Option<f32>,
}

/// A loaded scene and what names it in a journal's origin.
pub struct LoadedScene {
    pub scene: Scene,
    /// `demo:NAME[:SIZE]` or `file:NAME`.
    pub origin_name: String,
    /// FNV-1a of the file's bytes (empty for a demo).
    pub hash: String,
    /// The file's bytes (empty for a demo), for a journal to keep beside its edits.
    pub bytes: Vec<u8>,
    pub warnings: Vec<String>,
}

impl SceneArgs {
    /// Whether a scene was named at all (a file or `--demo`).
    pub fn given(&self) -> bool {
        self.scene.is_some() || self.demo.is_some()
    }

    /// Loads the file or builds the demo.
    pub fn load(&self) -> Result<LoadedScene> {
        match (&self.scene, &self.demo) {
            (Some(f), None) => load_file(f),
            (None, Some(d)) => Ok(LoadedScene {
                scene: demo::build(d, self.size)?,
                origin_name: demo_origin(d, self.size),
                hash: String::new(),
                bytes: Vec::new(),
                warnings: Vec::new(),
            }),
            _ => Err(UsageError("give either a SCENE file or --demo NAME".into()).into()),
        }
    }
}

/// A demo's name in a journal's origin.
pub fn demo_origin(name: &str, size: Option<f32>) -> String {
    match size {
        Some(s) => format!("demo:{name}:{s}"),
        None => format!("demo:{name}"),
    }
}

/// Loads a .glb/.gltf file.
pub fn load_file(f: &Path) -> Result<LoadedScene> {
    let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
    let imported = gltf_import::load_slice(&bytes, f.parent())
        .with_context(|| format!("loading {}", f.display()))?;
    let file = f
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    Ok(LoadedScene {
        scene: imported.scene,
        origin_name: format!("file:{file}"),
        hash: kiln::journal::fnv1a_hex(&bytes),
        bytes,
        warnings: imported.warnings,
    })
}

/// Which device accumulates.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    /// A hardware GPU if there is one, else the CPU.
    Auto,
    /// The CPU twin of the kernel (bit-identical to the GPU's).
    Cpu,
    /// Any adapter, software ones included: Vulkan first, then GL.
    Gpu,
}

impl Device {
    pub fn name(self) -> &'static str {
        match self {
            Device::Auto => "auto",
            Device::Cpu => "cpu",
            Device::Gpu => "gpu",
        }
    }

    /// Opens the backend and says on stderr which one and why.
    pub fn open(self) -> Result<kiln::accumulate::Backend> {
        let (backend, why) = kiln::accumulate::Backend::choose(self.name())?;
        eprintln!("device: {why}");
        Ok(backend)
    }
}

/// The settings that decide a bake's result, with the library's defaults.
#[derive(Args, Clone, Debug)]
pub struct SettingsArgs {
    /// Particle paths over all lights.
    #[arg(long, default_value_t = PathSettings::default().paths,
          value_parser = clap::value_parser!(u32).range(1..=1 << 26))]
    pub paths: u32,
    /// Indirect bounces: a number (0 = direct light only) or `auto` (until a bounce
    /// carries less than 0.1% of the emitted energy).
    #[arg(long, default_value = "auto", value_parser = parse_bounces)]
    pub bounces: Bounces,
    /// Selected cluster nodes (N).
    #[arg(long, default_value_t = ClusterSettings::default().budget as u32,
          value_parser = clap::value_parser!(u32).range(1..=1 << 20))]
    pub budget: u32,
    /// Virtual lights per octree cell (K).
    #[arg(long, default_value_t = ClusterSettings::default().similarity.max_lights as u32,
          value_parser = clap::value_parser!(u32).range(1..=64))]
    pub k: u32,
    /// Shadow samples per texel and area light in a penumbra (S: its aperture is cut into a
    /// 2×2 grid from 4, 4×4 from 16, 8×8 from 64, 16×16 from 256).
    #[arg(long, default_value_t = AccumulateSettings::default().shadow_samples,
          value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub shadow_samples: u32,
    /// Lightmap texels per metre.
    #[arg(long, default_value_t = AtlasSettings::default().texels_per_metre,
          value_parser = positive_f32)]
    pub texel_density: f32,
    /// Backend.
    #[arg(long, value_enum, default_value_t = Device::Auto)]
    pub device: Device,
    /// Probes of the baked lights (calculation points) refine their shadows (S × 4 at a
    /// time, up to 256) until two readings differ by at most this share; 1 or more reads at
    /// the bake's own S, as the lightmap holds it.
    #[arg(long, default_value_t = kiln::engine::ProbeSettings::default().tolerance,
          value_parser = probe_tolerance)]
    pub probe_tolerance: f32,
}

fn probe_tolerance(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{s} is not a positive tolerance (0.002 is 0.2%)"))
    }
}

/// The flags of [`SettingsArgs`] that decide the result (a journal's origin fixes them).
pub const RESULT_FLAGS: [&str; 6] = [
    "paths",
    "bounces",
    "budget",
    "k",
    "shadow_samples",
    "texel_density",
];

impl SettingsArgs {
    pub fn bake_settings(&self) -> BakeSettings {
        let mut s = BakeSettings::default();
        s.paths.paths = self.paths;
        s.paths.bounces = self.bounces;
        s.clusters.budget = self.budget as usize;
        s.clusters.similarity.max_lights = self.k as usize;
        s.accumulate.shadow_samples = self.shadow_samples;
        s.atlas.texels_per_metre = self.texel_density;
        s.probes.tolerance = self.probe_tolerance;
        s
    }
}

/// How an incremental engine steps (`serve`, `replay`): the server's pacing by default, so
/// that a replay's curves are the ones a server shows.
#[derive(Args, Clone, Debug)]
pub struct StepArgs {
    /// Paths validated per engine step.
    #[arg(long, default_value_t = kiln::server::worker::Pacing::default().step_paths,
          value_parser = clap::value_parser!(u32).range(1..=1 << 20))]
    pub step_paths: u32,
    /// Node updates per engine step: a smaller step resolves the first second finer.
    #[arg(long, default_value_t = kiln::server::worker::Pacing::default().step_updates,
          value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub step_updates: u32,
    /// Memory (MiB) for what each baked light put on the lightmap: a recorded light is
    /// taken out or re-powered after an edit without tracing a ray (0: record nothing).
    #[arg(long, default_value_t = AccumulateSettings::default().contribution_cache_mib)]
    pub contribution_cache_mib: u32,
    /// Apply updates in order of visible error alone, without keeping each whole state
    /// between the old and the new lightmap: 90% of an edit's error goes sooner in most of
    /// `cargo bench --bench engine`'s scenarios (docs/benchmarks.md), with holes and
    /// doubled light on the way. The converged lightmap is the same bit for bit.
    #[arg(long)]
    pub direct_transitions: bool,
}

impl StepArgs {
    pub fn budget(&self) -> kiln::engine::StepBudget {
        kiln::engine::StepBudget {
            paths: self.step_paths as usize,
            updates: self.step_updates as usize,
        }
    }
}

/// `auto` or a count of bounces.
fn parse_bounces(s: &str) -> Result<Bounces, String> {
    match s {
        "auto" => Ok(Bounces::Auto { threshold: 1e-3 }),
        n => n
            .parse::<u32>()
            .map(Bounces::Fixed)
            .map_err(|_| format!("'{n}' is neither a number of bounces nor auto")),
    }
}

/// A finite number above zero.
pub fn positive_f32(s: &str) -> Result<f32, String> {
    s.parse::<f32>()
        .ok()
        .filter(|v| v.is_finite() && *v > 0.0)
        .ok_or_else(|| format!("'{s}' is not a positive number"))
}
