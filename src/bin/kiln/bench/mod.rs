//! `kiln bench`: benchmarks that need the whole pipeline, with their tables and plots.

mod accuracy;
mod plot;
mod scaling;

use anyhow::{bail, Context, Result};
use clap::Subcommand;
use kiln::scene::{demo, gltf_import};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Error against the Monte Carlo reference for each setting that buys accuracy (paths,
    /// bounces, N, K, S, texel density) with the bake time it costs.
    Accuracy {
        /// Scenes: demo names (cornell, warehouse, penumbra: its truth exact) or .glb files;
        /// default cornell, warehouse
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

pub fn run(command: BenchCommand) -> Result<i32> {
    match command {
        BenchCommand::Accuracy {
            scenes,
            probes,
            reference_samples,
            quick,
            defaults_only,
            max_bake_seconds,
            out,
        } => bench_accuracy(
            &scenes,
            &accuracy::SweepOptions {
                probes,
                reference_samples,
                quick,
                defaults_only,
                max_bake_seconds,
            },
            &out,
        )?,
        BenchCommand::Scaling { quick, out } => bench_scaling(quick, &out)?,
        BenchCommand::Lightmaps {
            demo: d,
            size,
            texel_density,
            probes,
            reference_samples,
            lightmaps,
            out,
        } => bench_lightmaps(
            &d,
            size,
            texel_density,
            probes,
            reference_samples,
            &lightmaps,
            out.as_deref(),
        )?,
    }
    Ok(0)
}

/// `kiln bench accuracy`.
fn bench_accuracy(scenes: &[String], options: &accuracy::SweepOptions, out: &Path) -> Result<()> {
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
    let base = kiln::settings::BakeSettings::default();
    let mut rows = Vec::new();
    println!(
        "{:<22} {:<15} {:>9} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "scene", "setting", "value", "seconds", "lights rms", "lights max", "lmap rms", "lmap max"
    );
    for name in &names {
        let mut truth = None;
        let scene = if name.ends_with(".glb") || name.ends_with(".gltf") {
            gltf_import::load_path(Path::new(name))
                .with_context(|| format!("loading {name}"))?
                .scene
        } else if name == "warehouse" {
            demo::warehouse(2)
        } else if name == "penumbra" {
            // Exact truth: the source clipped past the plate's edge at each floor point.
            use kiln::scene::penumbra;
            let points = penumbra::penumbra_points();
            let want = points
                .iter()
                .map(|&(p, n)| penumbra::exact(penumbra::Occluder::Plate, p, n).0)
                .collect();
            truth = Some((points, want));
            demo::build(name, None)?
        } else {
            demo::build(name, None)?
        };
        let label = Path::new(name)
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| name.clone());
        let r = accuracy::run_scene(&label, &scene, truth, &base, options, |r| {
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

fn write_accuracy(rows: &[accuracy::Row], out: &Path) -> Result<()> {
    let csv = out.join("accuracy.csv");
    accuracy::write_csv(rows, &csv).map_err(anyhow::Error::msg)?;
    let svg = out.join("accuracy.svg");
    accuracy::plot(rows, &svg).map_err(anyhow::Error::msg)?;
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
    let points = scaling::run(quick, |p| {
        println!(
            "{:<10} {:>12} {:>10.3} {:>10.3}",
            p.axis, p.size, p.bake_s, p.update_s
        );
    })
    .map_err(anyhow::Error::msg)?;
    for axis in scaling::AXES {
        let (b, u) = scaling::slopes(&points, axis);
        println!("{axis:<10} log-log slope: bake {b:.2}, update {u:.2}");
    }
    let csv = out.join("scaling.csv");
    scaling::write_csv(&points, &csv).map_err(anyhow::Error::msg)?;
    let svg = out.join("scaling.svg");
    scaling::plot(&points, &svg).map_err(anyhow::Error::msg)?;
    eprintln!("wrote {} and {}", csv.display(), svg.display());
    Ok(())
}

/// `kiln bench lightmaps`.
fn bench_lightmaps(
    d: &str,
    size: Option<f32>,
    texel_density: f32,
    probes: usize,
    reference_samples: u32,
    lightmaps: &[String],
    out: Option<&Path>,
) -> Result<()> {
    let scene = demo::build(d, size)?;
    let mut settings = kiln::settings::BakeSettings::default();
    settings.atlas.texels_per_metre = texel_density;
    let mut maps = Vec::new();
    for spec in lightmaps {
        let (name, rest) = spec
            .split_once('=')
            .with_context(|| format!("--lightmap '{spec}': expected NAME=PATH[*SCALE][^]"))?;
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
        let (w, h, mut values) = kiln::lightmap::export::read_exr(Path::new(path))?;
        if bottom_up {
            values = values.chunks(w.max(1)).rev().flatten().copied().collect();
        }
        maps.push(accuracy::LightmapImage {
            name: name.to_string(),
            width: w,
            height: h,
            values,
            scale,
        });
    }
    let probes = accuracy::probe_texels(&scene, &settings, probes);
    let want = accuracy::reference_at(&scene, &probes, reference_samples);
    let rows = accuracy::compare_lightmaps(&probes, &want, &maps);
    println!("| lightmap | scale to lux | relative RMS | max | best-fit scale | RMS after fit |");
    println!("|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.4} | {:.4} | {:.3} | {:.4} | {:.4} |",
            r.name, r.scale, r.rms, r.max, r.fitted_scale, r.fitted_rms
        );
    }
    if let Some(o) = out {
        std::fs::write(o, serde_json::to_string_pretty(&rows)?)
            .with_context(|| format!("writing {}", o.display()))?;
    }
    Ok(())
}
