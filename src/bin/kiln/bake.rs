//! `kiln bake`: a bake from scratch, written as EXR (and PNG, GLB), with lux probes.

use crate::args::{SceneArgs, SettingsArgs};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use kiln::engine::Engine;
use std::path::{Path, PathBuf};

/// Bake a scene from scratch: atlas, paths, clusters, every virtual light accumulated;
/// write the lightmap as EXR (lux) and optionally probe illuminance at points.
#[derive(Args)]
pub struct BakeArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    settings: SettingsArgs,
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
    /// CSV of probe results (x,y,z,E_r,E_g,E_b in lux, status), one row per point in input
    /// order; a point inside geometry or on the back of a surface gets its reason, no lux.
    #[arg(long, requires = "probe")]
    probe_out: Option<PathBuf>,
    /// Where probe values come from.
    #[arg(long, value_enum, default_value_t = ProbeFrom::Lights)]
    probe_from: ProbeFrom,
    /// Bake, from scratch, the scene a server's journal ends in (`kiln serve --journal DIR`),
    /// laid out as that server laid it out: its atlas with the charts of objects added since,
    /// its fixed-point scale and path counts. A converged server's lightmap equals this bake
    /// bit for bit. The journal's origin.json fixes the scene and the settings.
    #[arg(long, conflicts_with = "demo")]
    journal: Option<PathBuf>,
    /// As --journal, for a journal in NATS (`kiln serve --nats URL --nats-log NAME`): the
    /// NATS server holding it.
    #[arg(long, requires = "nats_log", conflicts_with_all = ["demo", "journal"])]
    nats: Option<String>,
    /// The journal's name in NATS (the server's --nats-log).
    #[arg(long, requires = "nats")]
    nats_log: Option<String>,
}

/// What a bake starts from.
enum Source {
    Scene(kiln::scene::Scene),
    /// A journal's final scene with the layout its server held.
    Journal {
        scene: kiln::scene::Scene,
        layout: Box<kiln::engine::Layout>,
        settings: kiln::settings::BakeSettings,
        backend: kiln::accumulate::Backend,
    },
}

/// Where probe values come from.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ProbeFrom {
    /// The baked virtual lights evaluated at the points.
    Lights,
    /// The lightmap interpolated on the surface under them.
    Lightmap,
}

pub fn run(a: BakeArgs, matches: &clap::ArgMatches) -> Result<i32> {
    let journal = match (&a.journal, &a.nats, &a.nats_log) {
        (Some(dir), _, _) => Some((
            dir.display().to_string(),
            crate::replay::journal_start(dir, &a.scene, matches)?,
        )),
        (None, Some(url), Some(key)) => Some((
            format!("nats log {key}"),
            crate::replay::nats_start(url, key, &a.scene, matches)?,
        )),
        _ => None,
    };
    let source = match journal {
        Some((name, start)) => {
            let edits: Vec<_> = start.edits.into_iter().map(|(_, e)| e).collect();
            let backend = a.settings.device.open()?;
            let engine = Engine::new(start.scene, start.settings.clone(), backend.clone())?;
            let (scene, layout) = engine
                .layout_after(&edits)
                .map_err(|e| anyhow::anyhow!("{name}: an edit does not apply: {e}"))?;
            eprintln!("{} edits laid out", edits.len());
            Source::Journal {
                scene,
                layout: Box::new(layout),
                settings: start.settings,
                backend,
            }
        }
        None => {
            let loaded = a.scene.load()?;
            for w in &loaded.warnings {
                eprintln!("warning: {w}");
            }
            Source::Scene(loaded.scene)
        }
    };
    let probe_points = match &a.probe {
        Some(p) => Some(
            kiln::bake::parse_probe_points(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        ),
        None => None,
    };
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>8} [{bar:40}] {pos}/{len} {elapsed}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut progress = |stage: &str, done: u64, total: u64| {
        bar.set_message(stage.to_string());
        bar.set_length(total);
        bar.set_position(done);
    };
    let bake = match source {
        Source::Scene(scene) => kiln::bake::Bake::run(
            scene,
            a.settings.bake_settings(),
            a.settings.device.open()?,
            &mut progress,
        )?,
        Source::Journal {
            scene,
            layout,
            settings,
            backend,
        } => kiln::bake::Bake::run_with_layout(scene, *layout, settings, backend, &mut progress)?,
    };
    bar.finish_and_clear();
    let r = &bake.report;
    let engine = &bake.engine;
    eprintln!(
        "epoch {}: {} bytes of geometry for shading (BVH, instances, placements)",
        engine.epoch().0,
        engine.current_epoch().memory()
    );
    eprintln!(
        "baked {} texels: {} paths, {} VPLs, {} nodes, {} virtual lights; atlas {:.2} s, paths {:.2} s, clusters {:.2} s, lights {:.2} s ({} texel-light evaluations, {} of them without a shadow ray, {} culled)",
        r.texels, r.paths, r.vpls, r.selected_nodes, r.virtual_lights,
        r.atlas_s, r.paths_s, r.clusters_s, r.accumulate_s, r.accumulate.evaluations,
        r.accumulate.unoccluded, r.accumulate.culled
    );
    write_lightmap(engine, &a.out)?;
    if let Some(p) = &a.png {
        for f in kiln::lightmap::export::write_png(engine.lightmap(), engine.atlas(), p)? {
            eprintln!("wrote {}", f.display());
        }
    }
    if let Some(g) = &a.glb {
        let bytes = kiln::lightmap::glb::to_glb_with_lightmap(
            &engine.current_epoch().state,
            engine.atlas(),
            engine.lightmap(),
        )
        .map_err(anyhow::Error::msg)?;
        std::fs::write(g, bytes).with_context(|| format!("writing {}", g.display()))?;
        eprintln!("wrote {}", g.display());
    }
    if let Some(points) = probe_points {
        let csv = probe_csv(engine, &points, a.probe_from);
        match &a.probe_out {
            Some(f) => {
                std::fs::write(f, csv).with_context(|| format!("writing {}", f.display()))?;
                eprintln!("wrote {}", f.display());
            }
            None => print!("{csv}"),
        }
    }
    Ok(0)
}

/// Writes every page of the engine's lightmap as EXR (lux) and says which files.
pub fn write_lightmap(engine: &Engine, out: &Path) -> Result<()> {
    for f in kiln::lightmap::export::write_exr(engine.lightmap(), engine.atlas(), out)? {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}

/// `x,y,z,E_r,E_g,E_b,status` per point in input order: `ok` with the lux, or why the point
/// has none (`inside_geometry`, `back_of_surface`, `no_surface`) with the lux left empty.
fn probe_csv(engine: &Engine, points: &[(glam::Vec3, glam::Vec3)], from: ProbeFrom) -> String {
    let readings = engine.read_probes(points, from == ProbeFrom::Lightmap);
    let mut csv = String::from("x,y,z,E_r,E_g,E_b,status\n");
    for ((p, _), r) in points.iter().zip(&readings) {
        match r {
            Ok(e) => csv.push_str(&format!(
                "{},{},{},{},{},{},ok\n",
                p.x, p.y, p.z, e.x, e.y, e.z
            )),
            Err(why) => csv.push_str(&format!("{},{},{},,,,{}\n", p.x, p.y, p.z, why.as_str())),
        }
    }
    csv
}
