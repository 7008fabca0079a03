//! The `kiln` command line.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::scene::photometry::PhotometricTable;
use kiln::scene::{demo, gltf_export, gltf_import, Aperture, Scene, LUMINANCE_WEIGHTS};
use kiln::trace::gpu_layout::GpuSceneLayout;
use kiln::trace::SceneBvh;
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "kiln",
    version,
    about = "Headless incremental lightmap baker for diffuse global illumination"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print what a scene (.glb/.gltf) or photometric file (.ies, .ldt) holds.
    Inspect {
        /// A .glb/.gltf scene, an IES LM-63 .ies or a EULUMDAT .ldt file; omit with --demo.
        file: Option<PathBuf>,
        /// Inspect a built-in demo scene instead of a file.
        #[arg(long)]
        demo: Option<String>,
        /// Demo size parameter (warehouse bays per side; furnace radius in m).
        #[arg(long)]
        size: Option<f32>,
        /// Machine-readable JSON output.
        #[arg(long)]
        json: bool,
        /// Draw the atlas's first page to this PNG (one file per page: OUT, OUT.1.png, ...).
        #[arg(long)]
        atlas_png: Option<PathBuf>,
        /// Lightmap texel density in texels per metre.
        #[arg(long, default_value_t = AtlasSettings::default().texels_per_metre)]
        texels_per_metre: f32,
        /// Lightmap page size in texels.
        #[arg(long, default_value_t = AtlasSettings::default().page_size)]
        page_size: u32,
        /// Empty texels around every chart.
        #[arg(long, default_value_t = AtlasSettings::default().padding)]
        padding: u32,
        /// Most texels the atlas may allocate over all pages.
        #[arg(long, default_value_t = AtlasSettings::default().max_texels)]
        max_texels: u64,
    },
    /// Bake a scene from scratch: atlas, paths, clusters, every virtual light accumulated;
    /// write the lightmap as EXR (lux) and optionally probe illuminance at points.
    Bake {
        /// A .glb/.gltf scene; omit with --demo.
        scene: Option<PathBuf>,
        /// Bake a built-in demo scene instead.
        #[arg(long)]
        demo: Option<String>,
        /// Demo size parameter.
        #[arg(long)]
        size: Option<f32>,
        /// Lightmap output (.exr, linear lux; pages after the first as NAME-pageN.exr).
        #[arg(long)]
        out: PathBuf,
        /// Also write a tone-mapped PNG preview here.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Also write the scene as GLB with the lightmap embedded (MOZ_lightmap, TEXCOORD_1).
        #[arg(long)]
        glb: Option<PathBuf>,
        /// Probe points, one `x y z nx ny nz` per line.
        #[arg(long)]
        probe: Option<PathBuf>,
        /// CSV of probe results (x,y,z,E_r,E_g,E_b in lux), one row per point in input order.
        #[arg(long)]
        probe_out: Option<PathBuf>,
        /// Where probe values come from: the baked virtual lights evaluated at the points
        /// (`lights`), or the lightmap interpolated on the surface under them (`lightmap`).
        #[arg(long, default_value = "lights")]
        probe_from: String,
        /// Particle paths over all lights.
        #[arg(long, default_value_t = kiln::paths::PathSettings::default().paths)]
        paths: u32,
        /// Indirect bounces: a number (0 = direct light only) or `auto` (until a bounce
        /// carries less than 0.1% of the emitted energy).
        #[arg(long, default_value = "auto")]
        bounces: String,
        /// Selected cluster nodes (N).
        #[arg(long, default_value_t = kiln::cluster::ClusterSettings::default().budget)]
        budget: usize,
        /// Virtual lights per octree cell (K).
        #[arg(long, default_value_t = 4)]
        k: usize,
        /// Shadow rays per texel and area light (S).
        #[arg(long, default_value_t = kiln::accumulate::AccumulateSettings::default().shadow_samples)]
        shadow_samples: u32,
        /// Lightmap texels per metre.
        #[arg(long, default_value_t = AtlasSettings::default().texels_per_metre)]
        texel_density: f32,
        /// Backend: auto (a hardware GPU if there is one, else the CPU), cpu, or gpu (any
        /// adapter, software ones included).
        #[arg(long, default_value = "auto")]
        device: String,
    },
    /// Replay a recorded edit log (one JSON edit per line) through the incremental engine:
    /// bake the scene, apply each edit and step to convergence, write the final lightmap and
    /// a report with each edit's error curve.
    Replay {
        /// The edit log (JSON lines; blank lines and lines starting with # are skipped).
        log: PathBuf,
        /// The scene the log starts from (.glb/.gltf), or --demo NAME.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long)]
        demo: Option<String>,
        #[arg(long)]
        size: Option<f32>,
        /// Final lightmap (.exr).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Report (.json): per edit, the steps, seconds, and RMS error against the converged
        /// lightmap after every step, with the engine's own estimate beside it.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Particle paths.
        #[arg(long, default_value_t = 20_000)]
        paths: u32,
        /// Selected cluster nodes.
        #[arg(long, default_value_t = 256)]
        budget: usize,
        /// Lightmap texels per metre.
        #[arg(long, default_value_t = 8.0)]
        texel_density: f32,
        /// Backend: auto, cpu or gpu.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Paths validated per engine step (as `kiln serve`).
        #[arg(long, default_value_t = kiln::engine::StepBudget::default().paths as u32)]
        step_paths: u32,
        /// Node updates per engine step (as `kiln serve`): a smaller step resolves the curve
        /// of the first second finer.
        #[arg(long, default_value_t = kiln::engine::StepBudget::default().updates as u32)]
        step_updates: u32,
        /// Memory (MiB) for what each baked light put on the lightmap: a recorded light is
        /// taken out or re-powered after an edit without tracing a ray (0: record nothing).
        #[arg(long, default_value_t = kiln::accumulate::AccumulateSettings::default().contribution_cache_mib)]
        contribution_cache_mib: u32,
    },
    /// Run the bake server: the scene and its incremental GI state behind a websocket (edits
    /// in, lightmap tile deltas and error estimates out), with the web viewer at `/`.
    Serve {
        /// A .glb/.gltf scene; omit with --demo.
        scene: Option<PathBuf>,
        /// Serve a built-in demo scene instead (cornell, furnace, warehouse, office).
        #[arg(long)]
        demo: Option<String>,
        #[arg(long)]
        size: Option<f32>,
        /// Address to listen on (loopback by default; anything else exposes the server).
        #[arg(long, default_value = "127.0.0.1:7878")]
        listen: std::net::SocketAddr,
        /// Journal directory: every accepted edit is appended and fsynced before its ack; a
        /// server restarted on it restores the scene.
        #[arg(long)]
        journal: Option<PathBuf>,
        /// Directory that asset names (IES/LDT profiles) resolve in; nothing outside it is read.
        #[arg(long)]
        assets: Option<PathBuf>,
        /// File holding the editors' bearer token; without it one is generated and printed.
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// Particle paths.
        #[arg(long, default_value_t = 50_000)]
        paths: u32,
        /// Selected cluster nodes.
        #[arg(long, default_value_t = 512)]
        budget: usize,
        /// Shadow rays per texel and area light.
        #[arg(long, default_value_t = 1)]
        shadow_samples: u32,
        /// Lightmap texels per metre.
        #[arg(long, default_value_t = 8.0)]
        texel_density: f32,
        /// Backend: auto, cpu or gpu.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Largest websocket message (bytes).
        #[arg(long, default_value_t = kiln::server::protocol::Limits::default().max_message_bytes)]
        max_message_bytes: usize,
        /// Messages per second per connection (bursts of twice that).
        #[arg(long, default_value_t = kiln::server::protocol::Limits::default().messages_per_second)]
        rate: u32,
        /// Largest mesh an edit may add (triangles).
        #[arg(long, default_value_t = kiln::server::protocol::Limits::default().max_mesh_triangles)]
        max_mesh_triangles: usize,
        /// Paths validated per engine step.
        #[arg(long, default_value_t = 1 << 14)]
        step_paths: u32,
        /// Node updates per engine step.
        #[arg(long, default_value_t = 16)]
        step_updates: u32,
        /// Memory (MiB) for what each baked light put on the lightmap: a recorded light is
        /// taken out or re-powered after an edit without tracing a ray (0: record nothing).
        #[arg(long, default_value_t = kiln::accumulate::AccumulateSettings::default().contribution_cache_mib)]
        contribution_cache_mib: u32,
    },
    /// Benchmarks that need the whole pipeline: `accuracy` (error against the independent
    /// reference as a function of each setting, with its time; CSV + SVG with the Pareto front).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Scene utilities.
    Scene {
        #[command(subcommand)]
        command: SceneCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Error against the Monte Carlo reference for each setting that buys accuracy (paths,
    /// bounces, N, K, S, texel density) with the bake time it costs.
    Accuracy {
        /// Scenes: demo names (cornell, warehouse) or .glb files; default cornell, warehouse
        /// (size 2) and the GLBs in tests/data.
        #[arg(long = "scene")]
        scenes: Vec<String>,
        /// Probe points per scene (lightmap texels spread over the atlas).
        #[arg(long, default_value_t = 24)]
        probes: usize,
        /// Reference samples per probe.
        #[arg(long, default_value_t = 4000)]
        reference_samples: u32,
        /// A shorter sweep.
        #[arg(long)]
        quick: bool,
        /// Bake the default settings only (no sweep): the accuracy of what ships.
        #[arg(long)]
        defaults_only: bool,
        /// Skip a setting's costlier values once one of its bakes takes longer than this.
        #[arg(long)]
        max_bake_seconds: Option<f64>,
        /// Output folder (accuracy.csv, accuracy.svg).
        #[arg(long, default_value = "target/bench")]
        out: PathBuf,
    },
    /// Lightmap images (EXR, page 0: kiln's own, or another baker's with the same UVs, e.g.
    /// Cycles through scripts/cycles_bench.sh) against the Monte Carlo reference at probe
    /// texels: relative RMS and max, and the same after a least-squares scale.
    Lightmaps {
        /// The demo scene the lightmaps are of.
        #[arg(long)]
        demo: String,
        #[arg(long)]
        size: Option<f32>,
        /// Texel density the lightmaps were baked at (it fixes the atlas).
        #[arg(long, default_value_t = 8.0)]
        texel_density: f32,
        /// Probe texels.
        #[arg(long, default_value_t = 200)]
        probes: usize,
        /// Reference samples per probe.
        #[arg(long, default_value_t = 4000)]
        reference_samples: u32,
        /// NAME=PATH.exr[*SCALE][^]: a lightmap, the factor that turns its values into lux,
        /// and `^` where its rows run bottom-up (an image saved by Blender).
        #[arg(long = "lightmap", required = true)]
        lightmaps: Vec<String>,
        /// JSON report.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Cost of a bake and of an update (one moved object) against triangles, texels, lights
    /// and paths, with fitted log-log slopes.
    Scaling {
        /// Fewer, smaller sizes.
        #[arg(long)]
        quick: bool,
        /// Output folder (scaling.csv, scaling.svg).
        #[arg(long, default_value = "target/bench")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum SceneCommand {
    /// Write a demo scene as GLB.
    Export {
        /// One of: cornell, furnace, warehouse, office.
        #[arg(long)]
        demo: String,
        /// Size parameter (warehouse bays per side, 1..200; furnace radius in m; office rooms, 2..64).
        #[arg(long)]
        size: Option<f32>,
        /// Output .glb path.
        out: PathBuf,
    },
}

/// `kiln replay`: the engine driven by an edit log.
#[allow(clippy::too_many_arguments)]
fn replay(
    log: &Path,
    scene: Option<&Path>,
    demo_name: Option<&str>,
    size: Option<f32>,
    out: Option<&Path>,
    report: Option<&Path>,
    (paths, budget, texel_density): (u32, usize, f32),
    device: &str,
    (step_paths, step_updates): (u32, u32),
    contribution_cache_mib: u32,
) -> Result<()> {
    if !(1..=1 << 20).contains(&step_paths) || !(1..=4096).contains(&step_updates) {
        bail!("--step-paths must be 1..=1048576 and --step-updates 1..=4096");
    }
    let scene = match (scene, demo_name) {
        (Some(f), None) => {
            gltf_import::load_path(f)
                .with_context(|| format!("loading {}", f.display()))?
                .scene
        }
        (None, Some(d)) => demo::build(d, size).map_err(anyhow::Error::msg)?,
        _ => bail!("give either --scene FILE or --demo NAME"),
    };
    let parsed = kiln::journal::read_edits_file(log).map_err(anyhow::Error::msg)?;
    if parsed.records > 0 && parsed.unverified > 0 {
        eprintln!(
            "{}: {} edits without checksums (an older journal's); not verified",
            log.display(),
            parsed.unverified
        );
    }
    if let Some(line) = parsed.torn_tail {
        eprintln!(
            "{}:{line}: incomplete last append (line or batch) skipped",
            log.display()
        );
    }
    let edits: Vec<(usize, kiln::scene::Edit)> =
        parsed.edits.into_iter().map(|e| (e.line, e.edit)).collect();
    let mut settings = kiln::bake::BakeSettings::default();
    settings.paths.paths = paths.max(1);
    settings.clusters.budget = budget.max(1);
    settings.atlas.texels_per_metre = texel_density;
    settings.accumulate.contribution_cache_mib = contribution_cache_mib;
    let (backend, why) = kiln::accumulate::Backend::choose(device).map_err(anyhow::Error::msg)?;
    eprintln!("device: {why}");
    let mut engine =
        kiln::engine::Engine::new(scene, settings, backend).map_err(anyhow::Error::msg)?;
    let step_budget = kiln::engine::StepBudget {
        paths: step_paths as usize,
        updates: step_updates as usize,
    };
    let t = std::time::Instant::now();
    let steps = engine
        .run_to_convergence(step_budget, 1_000_000)
        .map_err(anyhow::Error::msg)?;
    eprintln!(
        "initial bake: {steps} steps, {:.2} s",
        t.elapsed().as_secs_f64()
    );
    let mut entries = Vec::new();
    for (line, edit) in &edits {
        let epoch = match engine.apply(edit) {
            Ok(e) => e,
            Err(e) => {
                eprintln!("line {line}: edit rejected: {e}");
                entries.push(json!({"line": line, "rejected": e.to_string()}));
                continue;
            }
        };
        let t = std::time::Instant::now();
        let snapshot = |engine: &kiln::engine::Engine| {
            (
                t.elapsed().as_secs_f64(),
                engine.estimate(),
                engine
                    .lightmap()
                    .pages
                    .iter()
                    .map(|p| p.sums.clone())
                    .collect::<Vec<_>>(),
            )
        };
        // Step 0: the error right after the edit is applied, before any update.
        let mut snapshots = vec![snapshot(&engine)];
        loop {
            let r = engine.step(step_budget).map_err(anyhow::Error::msg)?;
            snapshots.push(snapshot(&engine));
            if r.converged {
                break;
            }
            if snapshots.len() > 1_000_000 {
                bail!("line {line}: not converged");
            }
        }
        let last = snapshots.last().unwrap().2.clone();
        let scale = engine.lightmap().scale as f64;
        let rms = |s: &Vec<Vec<[i64; 3]>>| -> f64 {
            let (mut sq, mut n) = (0.0f64, 0usize);
            for (a, b) in s.iter().zip(&last) {
                for (x, y) in a.iter().zip(b) {
                    for c in 0..3 {
                        let d = (x[c].wrapping_sub(y[c])) as f64 / scale;
                        sq += d * d;
                    }
                    n += 3;
                }
            }
            (sq / n.max(1) as f64).sqrt()
        };
        let curve: Vec<_> = snapshots
            .iter()
            .enumerate()
            .map(|(k, (secs, est, s))| {
                json!({"step": k, "seconds": secs, "rms_error_lux": rms(s), "estimated_relative_invalid_flux": est.relative})
            })
            .collect();
        let steps = snapshots.len() - 1;
        eprintln!(
            "line {line}: epoch {}, {steps} steps, {:.3} s",
            epoch.0,
            snapshots.last().unwrap().0
        );
        entries.push(json!({"line": line, "epoch": epoch.0, "steps": steps, "seconds": snapshots.last().unwrap().0, "curve": curve}));
    }
    if let Some(o) = out {
        for f in kiln::lightmap::export::write_exr(engine.lightmap(), engine.atlas(), o)
            .map_err(anyhow::Error::msg)?
        {
            eprintln!("wrote {}", f.display());
        }
    }
    if let Some(r) = report {
        let doc = json!({"edits": entries, "final_epoch": engine.epoch().0});
        std::fs::write(r, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", r.display()))?;
        eprintln!("wrote {}", r.display());
    }
    Ok(())
}

/// `kiln bench accuracy`.
fn bench_accuracy(
    scenes: &[String],
    options: &kiln::accuracy::SweepOptions,
    out: &Path,
) -> Result<()> {
    if let Some(m) = options.max_bake_seconds {
        if !(m.is_finite() && m > 0.0) {
            bail!("--max-bake-seconds: {m} is not a positive number of seconds");
        }
    }
    let mut names: Vec<String> = scenes.to_vec();
    if names.is_empty() {
        names = vec!["cornell".into(), "warehouse".into()];
        if let Ok(dir) = std::fs::read_dir("tests/data") {
            let mut glbs: Vec<String> = dir
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "glb"))
                .map(|p| p.display().to_string())
                .collect();
            glbs.sort();
            names.extend(glbs);
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let base = kiln::bake::BakeSettings::default();
    let mut rows = Vec::new();
    println!(
        "{:<22} {:<15} {:>9} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "scene", "setting", "value", "seconds", "lights rms", "lights max", "lmap rms", "lmap max"
    );
    for name in &names {
        let scene = if name.ends_with(".glb") || name.ends_with(".gltf") {
            gltf_import::load_path(Path::new(name))
                .with_context(|| format!("loading {name}"))?
                .scene
        } else if name == "warehouse" {
            demo::warehouse(2)
        } else {
            demo::build(name, None).map_err(anyhow::Error::msg)?
        };
        let label = Path::new(name)
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| name.clone());
        let r = kiln::accuracy::run_scene(&label, &scene, &base, options, |r| {
            println!(
                "{:<22} {:<15} {:>9} {:>8.2} {:>9.2}% {:>9.2}% {:>9.2}% {:>9.2}%",
                r.scene,
                r.setting,
                r.value,
                r.seconds,
                100.0 * r.lights_rms,
                100.0 * r.lights_max,
                100.0 * r.lightmap_rms,
                100.0 * r.lightmap_max
            );
        })
        .map_err(anyhow::Error::msg)?;
        for (setting, value) in &r.skipped {
            println!("{label:<22} {setting:<15} {value:>9}  skipped (--max-bake-seconds)");
        }
        rows.extend(r.rows);
        // Written after every scene, so a long run that is stopped keeps what it measured.
        write_accuracy(&rows, out)?;
    }
    Ok(())
}

fn write_accuracy(rows: &[kiln::accuracy::Row], out: &Path) -> Result<()> {
    let csv = out.join("accuracy.csv");
    kiln::accuracy::write_csv(rows, &csv).map_err(anyhow::Error::msg)?;
    let svg = out.join("accuracy.svg");
    kiln::accuracy::plot(rows, &svg).map_err(anyhow::Error::msg)?;
    eprintln!("wrote {} and {}", csv.display(), svg.display());
    Ok(())
}

/// `kiln bench scaling`.
fn bench_scaling(quick: bool, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    println!(
        "{:<10} {:>12} {:>10} {:>10}",
        "axis", "size", "bake s", "update s"
    );
    let points = kiln::scaling::run(quick, |p| {
        println!(
            "{:<10} {:>12} {:>10.3} {:>10.3}",
            p.axis, p.size, p.bake_s, p.update_s
        );
    })
    .map_err(anyhow::Error::msg)?;
    for axis in kiln::scaling::AXES {
        let (b, u) = kiln::scaling::slopes(&points, axis);
        println!("{axis:<10} log-log slope: bake {b:.2}, update {u:.2}");
    }
    let csv = out.join("scaling.csv");
    kiln::scaling::write_csv(&points, &csv).map_err(anyhow::Error::msg)?;
    let svg = out.join("scaling.svg");
    kiln::scaling::plot(&points, &svg).map_err(anyhow::Error::msg)?;
    eprintln!("wrote {} and {}", csv.display(), svg.display());
    Ok(())
}

/// `kiln serve`.
#[allow(clippy::too_many_arguments)]
fn serve(
    scene: Option<&Path>,
    demo_name: Option<&str>,
    size: Option<f32>,
    listen: std::net::SocketAddr,
    journal: Option<PathBuf>,
    assets: Option<PathBuf>,
    token_file: Option<&Path>,
    (paths, budget, shadow_samples, texel_density): (u32, usize, u32, f32),
    device: &str,
    limits: kiln::server::protocol::Limits,
    (step_paths, step_updates): (u32, u32),
    contribution_cache_mib: u32,
) -> Result<()> {
    use kiln::server::{worker::Pacing, ServeOptions};
    let (scene, name, hash) = match (scene, demo_name) {
        (Some(f), None) => {
            let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
            let imported = gltf_import::load_slice(&bytes, f.parent())
                .with_context(|| format!("loading {}", f.display()))?;
            for w in &imported.warnings {
                eprintln!("warning: {w}");
            }
            let file = f
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            (
                imported.scene,
                format!("file:{file}"),
                kiln::journal::fnv1a_hex(&bytes),
            )
        }
        (None, Some(d)) => {
            let name = match size {
                Some(s) => format!("demo:{d}:{s}"),
                None => format!("demo:{d}"),
            };
            (
                demo::build(d, size).map_err(anyhow::Error::msg)?,
                name,
                String::new(),
            )
        }
        _ => bail!("give either a SCENE file or --demo NAME"),
    };
    if !(1..=4096).contains(&shadow_samples) {
        bail!("--shadow-samples: {shadow_samples} is outside 1..4096");
    }
    if !(texel_density.is_finite() && texel_density > 0.0) {
        bail!("--texel-density: {texel_density} must be a positive number");
    }
    if !(1..=1 << 20).contains(&step_paths) || !(1..=4096).contains(&step_updates) {
        bail!("--step-paths must be 1..=1048576 and --step-updates 1..=4096");
    }
    let mut settings = kiln::bake::BakeSettings::default();
    settings.paths.paths = paths.max(1);
    settings.clusters.budget = budget.max(1);
    settings.accumulate.shadow_samples = shadow_samples;
    settings.atlas.texels_per_metre = texel_density;
    settings.accumulate.contribution_cache_mib = contribution_cache_mib;
    let (backend, why) = kiln::accumulate::Backend::choose(device).map_err(anyhow::Error::msg)?;
    eprintln!("device: {why}");
    let mut options = ServeOptions::new(scene, &name, settings);
    options.scene_hash = hash;
    options.backend = backend;
    options.listen = listen;
    options.journal = journal;
    options.assets = assets;
    options.limits = limits;
    options.pacing = Pacing {
        paused: false,
        step_paths,
        step_updates,
    };
    if let Some(f) = token_file {
        let t = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        options.token = Some(t.trim().to_string());
    }
    let from_file = options.token.is_some();
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        eprintln!("baking {name} (the server listens once the engine is built)...");
        let running = kiln::server::start(options)
            .await
            .map_err(anyhow::Error::msg)?;
        if running.restored_edits > 0 {
            eprintln!("restored {} edits from the journal", running.restored_edits);
        }
        if !from_file {
            eprintln!("editor token: {}", running.token);
        }
        // Tests and scripts read this line for the port.
        println!("listening on http://{}", running.addr);
        eprintln!(
            "viewer: http://{}/  websocket: ws://{}/ws",
            running.addr, running.addr
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        // Interrupt or terminate (as docker stop sends) stop it; acked edits are already
        // on disk, so even a kill loses nothing acknowledged.
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = terminated()? => {}
        }
        eprintln!("stopping");
        running.stop().await;
        Ok::<_, anyhow::Error>(())
    })
}

/// Waits for SIGTERM (Unix); elsewhere only the interrupt stops the server.
#[cfg(unix)]
fn terminated() -> std::io::Result<impl std::future::Future<Output = ()>> {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    Ok(async move {
        term.recv().await;
    })
}

#[cfg(not(unix))]
fn terminated() -> std::io::Result<impl std::future::Future<Output = ()>> {
    Ok(std::future::pending::<()>())
}

/// Logs (`warn!`, `error!`: journal cut-offs, a paused engine) go to stderr at the level
/// `RUST_LOG` names (error, warn, info, debug, trace; warn when unset or not a level).
fn init_logging() {
    let level = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.trim().parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::WARN);
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .try_init();
}

fn main() {
    init_logging();
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Replay {
            log,
            scene,
            demo: demo_name,
            size,
            out,
            report,
            paths,
            budget,
            texel_density,
            device,
            step_paths,
            step_updates,
            contribution_cache_mib,
        } => replay(
            &log,
            scene.as_deref(),
            demo_name.as_deref(),
            size,
            out.as_deref(),
            report.as_deref(),
            (paths, budget, texel_density),
            &device,
            (step_paths, step_updates),
            contribution_cache_mib,
        ),
        Command::Bake {
            scene,
            demo: demo_name,
            size,
            out,
            png,
            glb,
            probe,
            probe_out,
            probe_from,
            paths,
            bounces,
            budget,
            k,
            shadow_samples,
            texel_density,
            device,
        } => {
            let scene = match (scene, demo_name) {
                (Some(f), None) => {
                    gltf_import::load_path(&f)
                        .with_context(|| format!("loading {}", f.display()))?
                        .scene
                }
                (None, Some(d)) => demo::build(&d, size).map_err(anyhow::Error::msg)?,
                _ => bail!("give either a SCENE file or --demo NAME"),
            };
            let bounces = match bounces.as_str() {
                "auto" => kiln::paths::Bounces::Auto { threshold: 1e-3 },
                n => kiln::paths::Bounces::Fixed(n.parse().map_err(|_| {
                    anyhow::anyhow!("--bounces: '{n}' is neither a number nor auto")
                })?),
            };
            if !["auto", "cpu", "gpu"].contains(&device.as_str()) {
                bail!("--device: '{device}' is not one of auto, cpu, gpu");
            }
            if !(1..=64).contains(&k) {
                bail!("--k: {k} is outside 1..64");
            }
            if !(1..=4096).contains(&shadow_samples) {
                bail!("--shadow-samples: {shadow_samples} is outside 1..4096");
            }
            if !(texel_density.is_finite() && texel_density > 0.0) {
                bail!("--texel-density: {texel_density} must be a positive number");
            }
            let probe_points = match &probe {
                Some(p) => Some(
                    kiln::bake::parse_probe_points(
                        &std::fs::read_to_string(p)
                            .with_context(|| format!("reading {}", p.display()))?,
                    )
                    .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
                ),
                None => None,
            };
            if probe_from != "lights" && probe_from != "lightmap" {
                bail!("--probe-from: '{probe_from}' is not one of lights, lightmap");
            }
            let mut settings = kiln::bake::BakeSettings::default();
            settings.atlas.texels_per_metre = texel_density;
            settings.paths.paths = paths.max(1);
            settings.paths.bounces = bounces;
            settings.clusters.budget = budget.max(1);
            settings.clusters.similarity.max_lights = k;
            settings.accumulate.shadow_samples = shadow_samples;
            let bar = indicatif::ProgressBar::new(1);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{msg:>8} [{bar:40}] {pos}/{len} {elapsed}",
                )
                .unwrap()
                .progress_chars("=> "),
            );
            let mut progress = |stage: &str, done: u64, total: u64| {
                bar.set_message(stage.to_string());
                bar.set_length(total);
                bar.set_position(done);
            };
            let (backend, why) =
                kiln::accumulate::Backend::choose(&device).map_err(anyhow::Error::msg)?;
            eprintln!("device: {why}");
            let bake = kiln::bake::Bake::run(scene, settings, backend, &mut progress)
                .map_err(anyhow::Error::msg)?;
            bar.finish_and_clear();
            let r = &bake.report;
            eprintln!(
                "epoch {}: {} bytes of geometry for shading (BVH, instances, placements)",
                bake.engine.epoch().0,
                bake.engine.current_epoch().memory()
            );
            eprintln!(
                "baked {} texels: {} paths, {} VPLs, {} nodes, {} virtual lights; atlas {:.2} s, paths {:.2} s, clusters {:.2} s, lights {:.2} s ({} texel-light evaluations, {} culled)",
                r.texels, r.paths, r.vpls, r.selected_nodes, r.virtual_lights,
                r.atlas_s, r.paths_s, r.clusters_s, r.accumulate_s, r.accumulate.evaluations, r.accumulate.culled
            );
            let files = kiln::lightmap::export::write_exr(
                bake.engine.lightmap(),
                bake.engine.atlas(),
                &out,
            )
            .map_err(anyhow::Error::msg)?;
            for f in &files {
                eprintln!("wrote {}", f.display());
            }
            if let Some(p) = png {
                for f in kiln::lightmap::export::write_png(
                    bake.engine.lightmap(),
                    bake.engine.atlas(),
                    &p,
                )
                .map_err(anyhow::Error::msg)?
                {
                    eprintln!("wrote {}", f.display());
                }
            }
            if let Some(g) = glb {
                let bytes = kiln::lightmap::glb::to_glb_with_lightmap(
                    &bake.engine.current_epoch().state,
                    bake.engine.atlas(),
                    bake.engine.lightmap(),
                )
                .map_err(anyhow::Error::msg)?;
                std::fs::write(&g, bytes).with_context(|| format!("writing {}", g.display()))?;
                eprintln!("wrote {}", g.display());
            }
            if let Some(points) = probe_points {
                let values: Vec<Option<glam::Vec3>> = if probe_from == "lightmap" {
                    bake.engine.probe_lightmap(&points)
                } else {
                    bake.engine
                        .probe_lights(&points)
                        .into_iter()
                        .map(Some)
                        .collect()
                };
                let mut csv = String::from("x,y,z,E_r,E_g,E_b\n");
                for ((p, _), v) in points.iter().zip(&values) {
                    match v {
                        Some(e) => csv.push_str(&format!(
                            "{},{},{},{},{},{}\n",
                            p.x, p.y, p.z, e.x, e.y, e.z
                        )),
                        None => csv.push_str(&format!("{},{},{},,,\n", p.x, p.y, p.z)),
                    }
                }
                match probe_out {
                    Some(f) => {
                        std::fs::write(&f, csv)
                            .with_context(|| format!("writing {}", f.display()))?;
                        eprintln!("wrote {}", f.display());
                    }
                    None => print!("{csv}"),
                }
            }
            Ok(())
        }
        Command::Inspect {
            file,
            demo: demo_name,
            size,
            json,
            atlas_png,
            texels_per_metre,
            page_size,
            padding,
            max_texels,
        } => {
            let settings = AtlasSettings {
                texels_per_metre,
                page_size,
                padding,
                max_texels,
                ..AtlasSettings::default()
            };
            match (file, demo_name) {
                (Some(f), None) if is_photometric(&f) => inspect_photometry(&f, json),
                (Some(f), None) => {
                    let imported = gltf_import::load_path(&f)
                        .with_context(|| format!("loading {}", f.display()))?;
                    inspect_scene(
                        &f.display().to_string(),
                        &imported.scene,
                        &imported.warnings,
                        &settings,
                        json,
                        atlas_png.as_deref(),
                    )
                }
                (None, Some(d)) => {
                    let scene = demo::build(&d, size).map_err(anyhow::Error::msg)?;
                    inspect_scene(
                        &format!("demo:{d}"),
                        &scene,
                        &[],
                        &settings,
                        json,
                        atlas_png.as_deref(),
                    )
                }
                _ => bail!("give either a FILE or --demo NAME"),
            }
        }
        Command::Serve {
            scene,
            demo,
            size,
            listen,
            journal,
            assets,
            token_file,
            paths,
            budget,
            shadow_samples,
            texel_density,
            device,
            max_message_bytes,
            rate,
            max_mesh_triangles,
            step_paths,
            step_updates,
            contribution_cache_mib,
        } => {
            let limits = kiln::server::protocol::Limits {
                max_message_bytes,
                messages_per_second: rate.max(1),
                max_mesh_triangles,
                ..Default::default()
            };
            serve(
                scene.as_deref(),
                demo.as_deref(),
                size,
                listen,
                journal,
                assets,
                token_file.as_deref(),
                (paths, budget, shadow_samples, texel_density),
                &device,
                limits,
                (step_paths, step_updates),
                contribution_cache_mib,
            )
        }
        Command::Bench {
            command:
                BenchCommand::Accuracy {
                    scenes,
                    probes,
                    reference_samples,
                    quick,
                    defaults_only,
                    max_bake_seconds,
                    out,
                },
        } => bench_accuracy(
            &scenes,
            &kiln::accuracy::SweepOptions {
                probes,
                reference_samples,
                quick,
                defaults_only,
                max_bake_seconds,
            },
            &out,
        ),
        Command::Bench {
            command: BenchCommand::Scaling { quick, out },
        } => bench_scaling(quick, &out),
        Command::Bench {
            command:
                BenchCommand::Lightmaps {
                    demo: d,
                    size,
                    texel_density,
                    probes,
                    reference_samples,
                    lightmaps,
                    out,
                },
        } => {
            let scene = demo::build(&d, size).map_err(anyhow::Error::msg)?;
            let mut settings = kiln::bake::BakeSettings::default();
            settings.atlas.texels_per_metre = texel_density;
            let mut maps = Vec::new();
            for spec in &lightmaps {
                let (name, rest) = spec.split_once('=').with_context(|| {
                    format!("--lightmap '{spec}': expected NAME=PATH[*SCALE][^]")
                })?;
                let (rest, bottom_up) = match rest.strip_suffix('^') {
                    Some(r) => (r, true),
                    None => (rest, false),
                };
                let (path, scale) = match rest.rsplit_once('*') {
                    Some((p, k)) => (
                        p,
                        k.parse::<f64>()
                            .ok()
                            .filter(|k| k.is_finite() && *k > 0.0)
                            .with_context(|| format!("--lightmap '{spec}': bad scale '{k}'"))?,
                    ),
                    None => (rest, 1.0),
                };
                let (w, h, mut values) = kiln::lightmap::export::read_exr(Path::new(path))
                    .map_err(anyhow::Error::msg)?;
                if bottom_up {
                    values = values.chunks(w.max(1)).rev().flatten().copied().collect();
                }
                maps.push(kiln::accuracy::LightmapImage {
                    name: name.to_string(),
                    width: w,
                    height: h,
                    values,
                    scale,
                });
            }
            let probes = kiln::accuracy::probe_texels(&scene, &settings, probes);
            let want = kiln::accuracy::reference_at(&scene, &probes, reference_samples);
            let rows = kiln::accuracy::compare_lightmaps(&probes, &want, &maps);
            println!(
                "| lightmap | scale to lux | relative RMS | max | best-fit scale | RMS after fit |"
            );
            println!("|---|---|---|---|---|---|");
            for r in &rows {
                println!(
                    "| {} | {:.4} | {:.4} | {:.3} | {:.4} | {:.4} |",
                    r.name, r.scale, r.rms, r.max, r.fitted_scale, r.fitted_rms
                );
            }
            if let Some(o) = out {
                std::fs::write(&o, serde_json::to_string_pretty(&rows)?)
                    .with_context(|| format!("writing {}", o.display()))?;
            }
            Ok(())
        }
        Command::Scene {
            command: SceneCommand::Export { demo: d, size, out },
        } => {
            let scene = demo::build(&d, size).map_err(anyhow::Error::msg)?;
            let bytes = gltf_export::to_glb(scene.current()).map_err(anyhow::Error::msg)?;
            std::fs::write(&out, bytes).with_context(|| format!("writing {}", out.display()))?;
            eprintln!(
                "wrote {} ({} triangles, {} lights)",
                out.display(),
                scene.current().triangle_count(),
                scene.current().lights.len()
            );
            Ok(())
        }
    }
}

/// Whether a file is an IES LM-63 (.ies) or EULUMDAT (.ldt) photometric file.
fn is_photometric(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ies") || e.eq_ignore_ascii_case("ldt"))
}

fn inspect_photometry(path: &Path, as_json: bool) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let eulumdat = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ldt"));
    let table = if eulumdat {
        PhotometricTable::parse_eulumdat(&text)
    } else {
        PhotometricTable::parse_ies(&text)
    }
    .with_context(|| format!("parsing {}", path.display()))?;
    let lumens = table.luminous_flux();
    let zonal = table.zonal_lumens(10.0);
    if as_json {
        let out = json!({
            "file": path.display().to_string(),
            "header": table.header,
            "photometric_type": table.photometric_type,
            "vertical_angles": table.vertical_angles,
            "horizontal_angles": table.horizontal_angles,
            "peak_candela": table.peak_candela,
            "total_lumens": lumens,
            "zonal_lumens_10deg": zonal,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let h = table.header.as_ref();
        println!("{}", path.display());
        println!(
            "  version        {}",
            h.map_or("EULUMDAT", |h| h.version.as_str())
        );
        for (k, v) in h.map(|h| h.keywords.as_slice()).unwrap_or(&[]) {
            println!("  [{k}] {v}");
        }
        println!("  type           {:?}", table.photometric_type);
        println!(
            "  vertical       {} angles, {}°..{}°",
            table.vertical_angles.len(),
            table.vertical_angles[0],
            table.vertical_angles.last().unwrap()
        );
        println!(
            "  horizontal     {} angles, {}°..{}°",
            table.horizontal_angles.len(),
            table.horizontal_angles[0],
            table.horizontal_angles.last().unwrap()
        );
        println!("  peak           {:.1} cd", table.peak_candela);
        println!("  total flux     {lumens:.2} lm (exact integral of the interpolated table)");
        println!("  zonal flux     {zonal:.2} lm (10° zonal-lumen method)");
    }
    Ok(())
}

fn inspect_scene(
    name: &str,
    scene: &Scene,
    warnings: &[String],
    settings: &AtlasSettings,
    as_json: bool,
    atlas_png: Option<&Path>,
) -> Result<()> {
    let state = scene.current();
    let bvh = SceneBvh::build(state, None);
    let atlas = Atlas::build(state, settings, Some(&bvh)).map_err(anyhow::Error::msg)?;
    let bounds = state.bounds();
    let scene_radius = 0.5 * bounds.diagonal().length();
    let lights: Vec<_> = state
        .lights
        .iter()
        .map(|(id, l)| {
            let kind = match (&l.aperture, &l.profile) {
                (Aperture::Directional { .. }, _) => "directional".to_string(),
                (a, p) => format!("{}/{}", aperture_name(a), profile_name(p)),
            };
            let flux = l.luminous_flux();
            json!({
                "id": id.0, "name": l.name, "kind": kind,
                "position": l.position.to_array(), "direction": l.direction().to_array(),
                "intensity": l.intensity, "color": l.color.to_array(),
                "aperture_area_m2": l.aperture.area(),
                "peak_candela": l.peak_candela(),
                "luminous_flux_lm": flux,
                // A sun's flux is its illuminance over the disk the scene presents to it.
                "flux_over_scene_lm": if let kiln::scene::Intensity::Lux(lx) = l.intensity { Some(lx as f64 * std::f64::consts::PI * (scene_radius as f64).powi(2)) } else { None },
            })
        })
        .collect();
    let emissive: Vec<_> = state
        .emissive_surfaces()
        .iter()
        .map(|e| json!({"object": e.object.0, "name": state.objects[&e.object].name, "area_m2": e.area, "luminous_flux_lm": e.flux_rgb.dot(LUMINANCE_WEIGHTS), "flux_rgb": e.flux_rgb.to_array()}))
        .collect();
    let objects: Vec<_> = state
        .objects
        .iter()
        .map(|(id, o)| json!({"id": id.0, "name": o.name, "mesh": o.mesh.0, "triangles": state.meshes[&o.mesh].triangles.len(), "receives_lightmap": o.receives_lightmap, "lightmap_uvs_from_asset": state.meshes[&o.mesh].lightmap_uvs.is_some()}))
        .collect();
    let report = json!({
        "scene": name,
        "epoch": state.epoch.0,
        "bounds": {"min": bounds.min.to_array(), "max": bounds.max.to_array()},
        "meshes": state.meshes.len(),
        "materials": state.materials.len(),
        "triangles": state.triangle_count(),
        "objects": objects,
        "lights": lights,
        "emissive_surfaces": emissive,
        "bvh": {
            "instances": bvh.instances.len(),
            "meshes": bvh.meshes.len(),
            "instanced_triangles": bvh.instanced_triangle_count(),
            "gpu_layout_bytes": GpuSceneLayout::from_scene(&bvh).byte_size(),
        },
        "atlas": atlas.stats,
        "atlas_pages": atlas.pages.iter().map(|p| [p.width, p.height]).collect::<Vec<_>>(),
        "atlas_settings": settings,
        "warnings": warnings,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{name}");
        println!(
            "  {} objects, {} meshes, {} materials, {} triangles",
            state.objects.len(),
            state.meshes.len(),
            state.materials.len(),
            state.triangle_count()
        );
        println!(
            "  bounds {:?} .. {:?}",
            bounds.min.to_array(),
            bounds.max.to_array()
        );
        for l in &lights {
            let flux = l["luminous_flux_lm"]
                .as_f64()
                .map_or("n/a (directional)".to_string(), |f| format!("{f:.1} lm"));
            println!(
                "  light {:>3} {:<24} {:<22} {}",
                l["id"],
                l["name"].as_str().unwrap_or(""),
                l["kind"].as_str().unwrap_or(""),
                flux
            );
        }
        for e in &emissive {
            println!(
                "  emissive surface {:<18} {:.3} m²  {:.1} lm",
                e["name"].as_str().unwrap_or(""),
                e["area_m2"].as_f64().unwrap_or(0.0),
                e["luminous_flux_lm"].as_f64().unwrap_or(0.0)
            );
        }
        let s = &atlas.stats;
        let dims: Vec<String> = atlas
            .pages
            .iter()
            .map(|p| format!("{}×{}", p.width, p.height))
            .collect();
        println!(
            "  atlas: {} page(s) [{}] at {} texels/m, {} texels used ({:.1}% utilization), {} charts, {} seam edges, {} invalid texels, {} conservative texels",
            s.pages, dims.join(", "), settings.texels_per_metre, s.used_texels, s.utilization * 100.0, s.charts, s.seam_edges, s.invalid_texels, s.conservative_texels
        );
        println!(
            "  bvh: {} instances of {} meshes, {} instanced triangles, {} bytes in the GPU layout",
            report["bvh"]["instances"],
            report["bvh"]["meshes"],
            report["bvh"]["instanced_triangles"],
            report["bvh"]["gpu_layout_bytes"]
        );
        for w in warnings {
            println!("  warning: {w}");
        }
    }
    if let Some(out) = atlas_png {
        for page in 0..atlas.pages.len() {
            let path = if page == 0 {
                out.to_path_buf()
            } else {
                out.with_extension(format!("{page}.png"))
            };
            atlas
                .page_image(page)
                .save(&path)
                .with_context(|| format!("writing {}", path.display()))?;
        }
    }
    Ok(())
}

fn aperture_name(a: &Aperture) -> &'static str {
    match a {
        Aperture::Point => "point",
        Aperture::Sphere { .. } => "sphere",
        Aperture::Rectangle { .. } => "rectangle",
        Aperture::Disk { .. } => "disk",
        Aperture::Polygon { .. } => "polygon",
        Aperture::Directional { .. } => "directional",
    }
}

fn profile_name(p: &kiln::scene::EmissionProfile) -> &'static str {
    use kiln::scene::EmissionProfile::*;
    match p {
        Isotropic => "isotropic",
        Lambertian => "lambertian",
        Spot { .. } => "spot",
        Photometric(_) => "photometric",
    }
}
