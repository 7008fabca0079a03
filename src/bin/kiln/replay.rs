//! `kiln replay`: a recorded edit log (or a server's journal) through the incremental
//! engine, as a CI step. It bakes the origin, applies each edit and steps it to
//! convergence (or for `--until SECONDS`), and can fail the build on a rejected edit
//! (`--strict`) or on a final lightmap that differs from a golden one (`--expect`).
//!
//! Exit codes: 0 all checks passed; 1 an error (a file that cannot be read, a damaged log, an
//! engine failure); 2 a usage error; 3 `--strict` and an edit was rejected; 4 the lightmap
//! differs from `--expect` beyond `--max-rms` / `--max-abs`; 5 both 3 and 4.
//!
//! Memory is bounded by the engine and its lightmap, not by the log's length: without
//! `--report` nothing is kept per step; with it, each edit's states are kept only until that
//! edit converges, to measure its error curve against where it ended.

use crate::args::{demo_origin, load_file, SceneArgs, SettingsArgs, StepArgs, UsageError};
use anyhow::{bail, Context, Result};
use clap::{parser::ValueSource, ArgMatches, Args, ValueEnum};
use kiln::engine::Engine;
use kiln::journal::{Origin, EDITS_FILE, SCENE_FILE};
use kiln::lightmap::export::{page_path, page_view, read_exr};
use kiln::scene::{demo, Edit, Scene};
use kiln::settings::BakeSettings;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Exit code: `--strict` and an edit was rejected.
pub const EXIT_REJECTED: i32 = 3;
/// Exit code: the final lightmap differs from `--expect`.
pub const EXIT_MISMATCH: i32 = 4;
/// Exit code: both.
pub const EXIT_REJECTED_AND_MISMATCH: i32 = 5;

/// Replay a server's journal directory, or an edit log (one JSON edit per line), through
/// the incremental engine: bake the origin, apply each edit and step it to convergence,
/// write the final lightmap, compare it with a golden one and report each edit's error
/// curve. Exit codes: 0 passed, 1 error, 2 usage, 3 rejected edit (--strict), 4 lightmap
/// mismatch (--expect), 5 both.
#[derive(Args)]
pub struct ReplayArgs {
    /// A journal directory (`kiln serve --journal DIR`), whose origin.json names the scene
    /// and the settings; or an edit log (JSON lines; blank lines and # comments skipped),
    /// which takes SCENE or --demo and the settings flags.
    log: PathBuf,
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    settings: SettingsArgs,
    #[command(flatten)]
    steps: StepArgs,
    /// Final lightmap (.exr, lux; pages after the first as NAME-pageN.exr).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Report (.json): per edit, the steps, seconds, and RMS error against the state the
    /// edit converged to after every step, with the engine's own estimate beside it.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Exit 3 when any edit is rejected.
    #[arg(long)]
    strict: bool,
    /// A golden lightmap (.exr as `--out` writes it, every page) the final one must match:
    /// exactly, unless --max-rms or --max-abs allow a difference. Exit 4 when it does not.
    #[arg(long)]
    expect: Option<PathBuf>,
    /// Largest RMS difference from --expect (lux, over every texel and channel).
    #[arg(long, requires = "expect", value_parser = non_negative_f64)]
    max_rms: Option<f64>,
    /// Largest difference from --expect at any texel and channel (lux).
    #[arg(long, requires = "expect", value_parser = non_negative_f64)]
    max_abs: Option<f64>,
    /// How long each edit is stepped: `converged` (the end is exactly a fresh bake of the
    /// final scene), or a number of seconds after which the next edit is applied.
    #[arg(long, default_value = "converged", value_parser = parse_until)]
    until: Until,
    /// Progress: an indicatif bar on a terminal (`bar`), one JSON line per engine step on
    /// stdout for CI logs (`json`), or nothing.
    #[arg(long, value_enum, default_value_t = Progress::Bar)]
    progress: Progress,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Until {
    Converged,
    Seconds(f64),
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Progress {
    Bar,
    Json,
    None,
}

/// What the replay starts from.
pub struct Start {
    pub scene: Scene,
    pub settings: BakeSettings,
    /// With their line numbers.
    pub edits: Vec<(usize, Edit)>,
}

pub fn run(a: ReplayArgs, matches: &ArgMatches) -> Result<i32> {
    let start = if a.log.is_dir() {
        from_journal(&a, matches)?
    } else {
        from_log(&a)?
    };
    let mut settings = start.settings;
    settings.accumulate.contribution_cache_mib = a.steps.contribution_cache_mib;
    let backend = a.settings.device.open()?;
    let mut engine = Engine::new(start.scene, settings, backend)?;
    engine.set_seamless(!a.steps.direct_transitions);
    let t = Instant::now();
    let steps = engine.run_to_convergence(a.steps.budget(), 1_000_000)?;
    eprintln!(
        "origin baked: {steps} steps, {:.2} s",
        t.elapsed().as_secs_f64()
    );
    let replayed = replay_edits(&mut engine, &a, &start.edits)?;
    if let Some(o) = &a.out {
        crate::bake::write_lightmap(&engine, o)?;
    }
    let comparison = match &a.expect {
        Some(reference) => Some(compare(&engine, reference)?),
        None => None,
    };
    if let Some(r) = &a.report {
        let doc = json!({"edits": replayed.entries, "final_epoch": engine.epoch().0});
        std::fs::write(r, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", r.display()))?;
        eprintln!("wrote {}", r.display());
    }
    Ok(verdict(&a, &engine, &replayed, comparison.as_ref()))
}

/// What replaying the edits did.
struct Replayed {
    edits: usize,
    rejected: usize,
    /// Every accepted edit converged before the next (always, unless `--until SECONDS`).
    converged: bool,
    /// Per edit, for `--report`.
    entries: Vec<serde_json::Value>,
}

/// Applies each edit and steps it ([`step_edit`]); a rejected edit is said and counted.
fn replay_edits(engine: &mut Engine, a: &ReplayArgs, edits: &[(usize, Edit)]) -> Result<Replayed> {
    let bar = match a.progress {
        Progress::Bar => indicatif::ProgressBar::new(edits.len() as u64),
        _ => indicatif::ProgressBar::hidden(),
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("edits [{bar:40}] {pos}/{len} {elapsed} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut out = Replayed {
        edits: edits.len(),
        rejected: 0,
        converged: true,
        entries: Vec::new(),
    };
    let record = a.report.is_some();
    for (index, (line, edit)) in edits.iter().enumerate() {
        bar.inc(1);
        let epoch = match engine.apply(edit) {
            Ok(e) => e,
            Err(e) => {
                out.rejected += 1;
                bar.suspend(|| eprintln!("line {line}: edit rejected: {e}"));
                if record {
                    out.entries
                        .push(json!({"line": line, "rejected": e.to_string()}));
                }
                continue;
            }
        };
        let run = step_edit(engine, a, (index, *line), record)?;
        out.converged &= run.converged;
        bar.set_message(format!("line {line}: {} steps", run.steps));
        if record {
            out.entries
                .push(json!({"line": line, "epoch": epoch.0, "steps": run.steps,
                "seconds": run.seconds, "converged": run.converged, "curve": run.curve}));
        }
    }
    bar.finish_and_clear();
    Ok(out)
}

/// Says how the checks went (the summary line with `--progress json`) and gives the exit
/// code.
fn verdict(
    a: &ReplayArgs,
    engine: &Engine,
    replayed: &Replayed,
    comparison: Option<&Comparison>,
) -> i32 {
    // No tolerance given: the lightmap must match exactly. One given: the other is free.
    let free = if a.max_rms.is_some() || a.max_abs.is_some() {
        f64::INFINITY
    } else {
        0.0
    };
    let mismatch =
        comparison.and_then(|c| c.failure(a.max_rms.unwrap_or(free), a.max_abs.unwrap_or(free)));
    let rejected = replayed.rejected;
    if a.progress == Progress::Json {
        let summary = json!({
            "summary": true,
            "edits": replayed.edits,
            "rejected": rejected,
            "final_epoch": engine.epoch().0,
            "converged": replayed.converged && engine.converged(),
            "expect": comparison.map(|c| json!({"rms_lux": c.rms, "max_abs_lux": c.max_abs, "passed": mismatch.is_none()})),
            "peak_rss_bytes": peak_rss_bytes(),
        });
        println!("{summary}");
    }
    eprintln!(
        "replayed {} edits ({rejected} rejected) to epoch {}",
        replayed.edits,
        engine.epoch().0
    );
    if let (Some(c), Some(reference)) = (comparison, &a.expect) {
        eprintln!(
            "against {}: RMS {:.6} lx, max {:.6} lx",
            reference.display(),
            c.rms,
            c.max_abs
        );
    }
    let rejected_fails = a.strict && rejected > 0;
    if rejected_fails {
        eprintln!("error: {rejected} edits were rejected (--strict)");
    }
    if let Some(why) = &mismatch {
        eprintln!("error: the lightmap differs from --expect: {why}");
    }
    match (rejected_fails, mismatch.is_some()) {
        (false, false) => 0,
        (true, false) => EXIT_REJECTED,
        (false, true) => EXIT_MISMATCH,
        (true, true) => EXIT_REJECTED_AND_MISMATCH,
    }
}

/// A journal directory: scene and settings from its origin.
fn from_journal(a: &ReplayArgs, matches: &ArgMatches) -> Result<Start> {
    journal_start(&a.log, &a.scene, matches)
}

/// A journal directory's origin scene, settings and edits; the command-line flags that would
/// change the scene or the settings (fixed by origin.json) are usage errors. SCENE may name
/// the file the journal starts from where the journal keeps no copy.
pub fn journal_start(dir: &Path, scene: &SceneArgs, matches: &ArgMatches) -> Result<Start> {
    fixed_by_origin(&dir.display().to_string(), scene, matches)?;
    let origin = Origin::read(dir)?;
    let settings = BakeSettings::from_origin_text(&origin.settings)?;
    let scene = journal_scene(&origin, scene.scene.as_deref(), dir)?;
    let edits = dir.join(EDITS_FILE);
    let edits = if edits.exists() {
        read_log(&edits)?
    } else {
        Vec::new()
    };
    eprintln!(
        "journal {}: {} with {}",
        dir.display(),
        origin.scene,
        origin.settings
    );
    Ok(Start {
        scene,
        settings,
        edits,
    })
}

/// Usage errors for the command-line flags that would change what a journal's origin
/// fixes: the settings and the scene (`journal` names the journal).
fn fixed_by_origin(journal: &str, scene: &SceneArgs, matches: &ArgMatches) -> Result<()> {
    for flag in crate::args::RESULT_FLAGS {
        if matches.value_source(flag) == Some(ValueSource::CommandLine) {
            return Err(UsageError(format!(
                "--{}: {journal} is a journal, whose origin fixes the settings",
                flag.replace('_', "-"),
            ))
            .into());
        }
    }
    if scene.demo.is_some() {
        return Err(UsageError(format!(
            "--demo: {journal} is a journal, whose origin names the scene"
        ))
        .into());
    }
    Ok(())
}

/// A journal in NATS (`kiln serve --nats URL --nats-log NAME`): its origin's scene (a demo, or
/// the scene file the log keeps), settings and edits; flags as [`journal_start`].
pub fn nats_start(url: &str, key: &str, scene: &SceneArgs, matches: &ArgMatches) -> Result<Start> {
    let name = format!("nats log {key} at {url}");
    fixed_by_origin(&name, scene, matches)?;
    if scene.scene.is_some() {
        return Err(UsageError(format!("SCENE: {name} keeps the scene it starts from")).into());
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (origin, bytes, log) = runtime
        .block_on(kiln::journal::nats::read(url, key))?
        .ok_or_else(|| anyhow::anyhow!("{name}: there is no such log"))?;
    let settings = BakeSettings::from_origin_text(&origin.settings)?;
    let scene = origin
        .scene(bytes.as_deref())
        .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
    eprintln!("{name}: {} with {}", origin.scene, origin.settings);
    Ok(Start {
        scene,
        settings,
        edits: log.edits.into_iter().map(|e| (e.line, e.edit)).collect(),
    })
}

/// The scene a journal's origin names: a demo, or a file (SCENE, else the journal's own
/// copy) whose bytes hash as the origin says.
fn journal_scene(origin: &Origin, scene_file: Option<&Path>, dir: &Path) -> Result<Scene> {
    if let Some(rest) = origin.scene.strip_prefix("demo:") {
        let (name, size) = match rest.split_once(':') {
            Some((n, s)) => (
                n,
                Some(s.parse::<f32>().with_context(|| {
                    format!("origin.json: scene '{}' has a bad size", origin.scene)
                })?),
            ),
            None => (rest, None),
        };
        if demo_origin(name, size) != origin.scene {
            bail!("origin.json: scene '{}' is not a demo name", origin.scene);
        }
        if scene_file.is_some() {
            return Err(UsageError(format!(
                "SCENE: the journal starts from {}, a built-in scene",
                origin.scene
            ))
            .into());
        }
        Ok(demo::build(name, size)?)
    } else if origin.scene.starts_with("file:")
        || origin.scene.starts_with(kiln::journal::UPLOAD_PREFIX)
    {
        let file = scene_file.map_or_else(|| dir.join(SCENE_FILE), Path::to_path_buf);
        if !file.exists() {
            bail!(
                "the journal starts from {} but holds no {SCENE_FILE}: give the scene file as SCENE",
                origin.scene
            );
        }
        let loaded = load_file(&file)?;
        if loaded.hash != origin.scene_hash {
            bail!(
                "{} is not the scene the journal starts from ({}: its bytes differ)",
                file.display(),
                origin.scene
            );
        }
        Ok(loaded.scene)
    } else {
        bail!(
            "origin.json: scene '{}' is neither demo:, file: nor upload:",
            origin.scene
        );
    }
}

/// A bare edit log: scene and settings from the command line.
fn from_log(a: &ReplayArgs) -> Result<Start> {
    if !a.scene.given() {
        return Err(UsageError(format!(
            "{} is an edit log: give the scene it starts from (SCENE or --demo NAME), or replay a journal directory",
            a.log.display()
        ))
        .into());
    }
    let loaded = a.scene.load()?;
    for w in &loaded.warnings {
        eprintln!("warning: {w}");
    }
    Ok(Start {
        scene: loaded.scene,
        settings: a.settings.bake_settings(),
        edits: read_log(&a.log)?,
    })
}

/// The edits of a log, with their line numbers; what verification found goes to stderr.
fn read_log(log: &Path) -> Result<Vec<(usize, Edit)>> {
    let parsed = kiln::journal::read_edits_file(log)?;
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
    Ok(parsed.edits.into_iter().map(|e| (e.line, e.edit)).collect())
}

/// Every page's fixed-point sums.
type PageSums = Vec<Vec<[i64; 3]>>;

/// How one edit's steps went.
struct EditRun {
    steps: usize,
    seconds: f64,
    converged: bool,
    /// Per state (0: right after the edit), for `--report`.
    curve: Vec<serde_json::Value>,
}

/// Steps the engine after an edit until converged or `--until`'s seconds have passed;
/// prints a progress line per step with `--progress json`.
fn step_edit(
    engine: &mut Engine,
    a: &ReplayArgs,
    (index, line): (usize, usize),
    record: bool,
) -> Result<EditRun> {
    let t = Instant::now();
    // (seconds, estimated relative invalid flux, every page's sums) per state.
    let mut states: Vec<(f64, f64, PageSums)> = Vec::new();
    let mut snapshot = |engine: &Engine, step: usize| {
        let seconds = t.elapsed().as_secs_f64();
        if a.progress == Progress::Json || record {
            let e = engine.estimate();
            if a.progress == Progress::Json {
                println!(
                    "{}",
                    json!({"edit": index, "line": line, "step": step, "seconds": seconds,
                        "epoch": engine.epoch().0, "estimated_rms_lux": e.rms_lux,
                        "estimated_relative_invalid_flux": e.relative,
                        "pending_updates": e.pending_updates, "converged": e.converged})
                );
            }
            if record {
                let sums = engine
                    .lightmap()
                    .pages
                    .iter()
                    .map(|p| p.sums.clone())
                    .collect();
                states.push((seconds, e.relative, sums));
            }
        }
    };
    snapshot(engine, 0);
    let mut steps = 0;
    let converged = loop {
        if engine.converged() {
            break true;
        }
        if let Until::Seconds(s) = a.until {
            if t.elapsed().as_secs_f64() >= s {
                break false;
            }
        }
        engine.step(a.steps.budget())?;
        steps += 1;
        snapshot(engine, steps);
        if steps > 1_000_000 {
            bail!("line {line}: not converged after {steps} steps");
        }
    };
    let seconds = t.elapsed().as_secs_f64();
    // The error of every state against where the edit ended: a fresh bake of its scene
    // when it converged.
    let scale = engine.lightmap().scale as f64;
    let last: PageSums = engine
        .lightmap()
        .pages
        .iter()
        .map(|p| p.sums.clone())
        .collect();
    let curve = states
        .iter()
        .enumerate()
        .map(|(k, (secs, relative, sums))| {
            json!({"step": k, "seconds": secs, "rms_error_lux": rms_lux(sums, &last, scale),
                "estimated_relative_invalid_flux": relative})
        })
        .collect();
    Ok(EditRun {
        steps,
        seconds,
        converged,
        curve,
    })
}

/// RMS difference (lux) of two lightmaps' fixed-point sums, over every texel and channel.
fn rms_lux(a: &[Vec<[i64; 3]>], b: &[Vec<[i64; 3]>], scale: f64) -> f64 {
    let (mut sq, mut n) = (0.0f64, 0usize);
    for (pa, pb) in a.iter().zip(b) {
        for (x, y) in pa.iter().zip(pb) {
            for c in 0..3 {
                let d = x[c].wrapping_sub(y[c]) as f64 / scale;
                sq += d * d;
            }
            n += 3;
        }
    }
    (sq / n.max(1) as f64).sqrt()
}

/// The final lightmap against a golden one.
struct Comparison {
    rms: f64,
    max_abs: f64,
    /// Pages or sizes that differ: no tolerance passes it.
    shape: Option<String>,
}

impl Comparison {
    /// Why it fails the tolerances, if it does.
    fn failure(&self, max_rms: f64, max_abs: f64) -> Option<String> {
        if let Some(s) = &self.shape {
            return Some(s.clone());
        }
        if self.rms > max_rms {
            return Some(format!("RMS {} lx > {max_rms} lx", self.rms));
        }
        if self.max_abs > max_abs {
            return Some(format!("max {} lx > {max_abs} lx", self.max_abs));
        }
        None
    }
}

/// Compares every page of the engine's lightmap, as `--out` writes it, with `reference`
/// (page N in `stem-pageN.exr` beside it).
fn compare(engine: &Engine, reference: &Path) -> Result<Comparison> {
    let atlas = engine.atlas();
    let pages = atlas.pages.len();
    let extra = page_path(reference, pages);
    let mut shape = extra.exists().then(|| {
        format!(
            "{} exists: the golden lightmap has more than {pages} pages",
            extra.display()
        )
    });
    let (mut sq, mut n, mut max_abs) = (0.0f64, 0usize, 0.0f64);
    for page in 0..pages {
        let path = page_path(reference, page);
        let (w, h, want) = read_exr(&path)?;
        let p = &atlas.pages[page];
        if (w, h) != (p.width as usize, p.height as usize) {
            shape.get_or_insert(format!(
                "{}: {w}×{h}, the lightmap's page {page} is {}×{}",
                path.display(),
                p.width,
                p.height
            ));
            continue;
        }
        for (got, want) in page_view(engine.lightmap(), atlas, page).iter().zip(&want) {
            for c in 0..3 {
                let d = (got[c] as f64 - want[c] as f64).abs();
                let d = if d.is_nan() { f64::INFINITY } else { d };
                max_abs = max_abs.max(d);
                sq += d * d;
            }
            n += 3;
        }
    }
    Ok(Comparison {
        rms: (sq / n.max(1) as f64).sqrt(),
        max_abs,
        shape,
    })
}

/// Peak resident memory of this process (Linux: VmHWM), for the summary CI logs read.
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn parse_until(s: &str) -> Result<Until, String> {
    if s == "converged" {
        return Ok(Until::Converged);
    }
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v >= 0.0)
        .map(Until::Seconds)
        .ok_or_else(|| format!("'{s}' is neither `converged` nor a number of seconds"))
}

fn non_negative_f64(s: &str) -> Result<f64, String> {
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v >= 0.0)
        .ok_or_else(|| format!("'{s}' is not a non-negative number"))
}
