//! Convergence after an edit (after the paper's Figure 11): for each scenario the engine
//! starts converged, the edit is applied, and after every step the RMS error of the lightmap
//! against the state it converges to is recorded, by update count and by seconds. The time
//! to remove 90% and 99% of the initial error is compared with the time a full rebake from
//! scratch of the edited scene needs to reach the same error.
//! The engine's own RMS estimate is recorded beside the measured error. Every scenario runs
//! twice, with whole states kept between old and new (the default) and without
//! (`Engine::set_seamless(false)`, "direct"): the time and the texel-light evaluations to
//! 90% of both, and their worst excursions, say what seamlessness costs; `evals90~` reads
//! the evaluations to 90% off the curve between the two states around the crossing, so
//! that a large atomic step that crosses late is told apart from a slower way there. Each
//! step's time includes the estimate a server publishes with it. Writes
//! `target/bench/convergence.csv` (curves), one SVG plot per scene (also copied to
//! `docs/plots/`) and prints a summary table.
//! Run: `cargo bench --bench engine`.

use glam::{Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
use kiln::scene::{demo, Edit, LightChange, MaterialChange, Scene, SceneState, Transform};
use kiln::settings::BakeSettings;
use std::time::Instant;

use kiln::lightmap::transition::Transition;
use kiln::lightmap::{rms_luminance_difference, Sums};

fn sums(e: &Engine) -> Sums {
    e.lightmap().sums()
}

/// One recorded step: updates so far, seconds, lightmap, the engine's RMS estimate (lx),
/// texel-light pairs evaluated so far.
type Point = (u64, f64, Sums, f64, u64);

/// Steps to convergence recording after every step.
fn converge(engine: &mut Engine, budget: StepBudget) -> Vec<Point> {
    let t = Instant::now();
    let (mut updates, mut evaluations) = (0, 0);
    let mut out = vec![(0, 0.0, sums(engine), engine.estimate().rms_lux, 0)];
    let mut measuring = std::time::Duration::ZERO;
    loop {
        let r = engine.step(budget).unwrap();
        updates += r.updates;
        evaluations += r.texel_light_evaluations;
        // A server publishes the estimate with every step's tiles, and the footprints it
        // reads are those a step may read too: whichever comes first pays for them, so the
        // estimate is counted. The snapshot is the benchmark's own work: not counted.
        let estimate = engine.estimate_with_tiles().0.rms_lux;
        let seconds = (t.elapsed() - measuring).as_secs_f64();
        let m = Instant::now();
        let point = (updates, seconds, sums(engine), estimate, evaluations);
        measuring += m.elapsed();
        out.push(point);
        if r.converged || out.len() > 100_000 {
            return out;
        }
    }
}

/// First (updates, seconds) at which the error is at most `level`.
fn time_to(curve: &[(u64, f64, f64, f64)], level: f64) -> (u64, f64) {
    curve
        .iter()
        .find(|(_, _, e, _)| *e <= level)
        .map(|&(u, s, _, _)| (u, s))
        .unwrap_or((u64::MAX, f64::NAN))
}

/// How the estimate follows the measured error: the median of estimate/measured over steps
/// with error above 1% of the initial, and the rank correlation (Spearman) of the two.
fn estimate_quality(curve: &[(u64, f64, f64, f64)]) -> (f64, f64) {
    let floor = curve[0].2 * 0.01;
    let pts: Vec<(f64, f64)> = curve
        .iter()
        .filter(|p| p.2 > floor)
        .map(|p| (p.2, p.3))
        .collect();
    if pts.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let mut ratios: Vec<f64> = pts.iter().map(|(m, e)| e / m).collect();
    ratios.sort_by(f64::total_cmp);
    let median = ratios[ratios.len() / 2];
    let rank = |v: Vec<f64>| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        for (k, &i) in idx.iter().enumerate() {
            r[i] = k as f64;
        }
        r
    };
    let (a, b) = (
        rank(pts.iter().map(|p| p.0).collect()),
        rank(pts.iter().map(|p| p.1).collect()),
    );
    let n = a.len() as f64;
    let mean = (n - 1.0) / 2.0;
    let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - mean) * (y - mean)).sum();
    let var: f64 = a.iter().map(|x| (x - mean).powi(2)).sum();
    (median, if var > 0.0 { cov / var } else { f64::NAN })
}

/// Curves of one scene: (scenario, incremental (s, measured, estimate), rebake (s, error)).
type SceneCurves = Vec<(String, Vec<(f64, f64, f64)>, Vec<(f64, f64)>)>;

/// Error against seconds, log scale, one panel per scenario.
fn plot(path: &std::path::Path, scene: &str, curves: &SceneCurves) {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let root = root
        .titled(
            &format!("{scene}: RMS error after an edit (lx, log) against seconds"),
            ("sans-serif", 20),
        )
        .unwrap();
    let panels = root.split_evenly((2, 3));
    for (panel, (scenario, inc, fresh)) in panels.iter().zip(curves) {
        let values = inc
            .iter()
            .flat_map(|p| [p.1, p.2])
            .chain(fresh.iter().map(|p| p.1))
            .filter(|v| *v > 0.0);
        let max = values.clone().fold(1e-9f64, f64::max);
        let min = values.fold(max, f64::min).max(max * 1e-4);
        let t_max = inc
            .iter()
            .map(|p| p.0)
            .chain(fresh.iter().map(|p| p.0))
            .fold(1e-3f64, f64::max);
        let mut chart = ChartBuilder::on(panel)
            .caption(scenario, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(48)
            .build_cartesian_2d(0.0..t_max, (min..max * 1.5).log_scale())
            .unwrap();
        chart.configure_mesh().x_desc("s").draw().unwrap();
        let clamp = |v: f64| v.max(min);
        chart
            .draw_series(LineSeries::new(
                inc.iter().map(|p| (p.0, clamp(p.1))),
                &BLUE,
            ))
            .unwrap()
            .label("incremental (measured)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
        chart
            .draw_series(LineSeries::new(
                inc.iter().map(|p| (p.0, clamp(p.2))),
                &GREEN,
            ))
            .unwrap()
            .label("incremental (estimate)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], GREEN));
        chart
            .draw_series(LineSeries::new(
                fresh.iter().map(|p| (p.0, clamp(p.1))),
                &RED,
            ))
            .unwrap()
            .label("rebake from scratch")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 11))
            .draw()
            .unwrap();
    }
    root.present().unwrap();
}

/// Worst excursion against seconds of one scenario: (name, seamless, direct).
type ExcursionCurves = (String, Vec<(f64, f64)>, Vec<(f64, f64)>);

/// Worst excursion outside [old, new] against seconds, per scenario seamless (solid) and
/// direct (faint), log.
fn plot_transitions(path: &std::path::Path, scene: &str, curves: &[ExcursionCurves]) {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let t_max = curves
        .iter()
        .flat_map(|c| c.1.iter().chain(&c.2).map(|p| p.0))
        .fold(1e-3f64, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{scene}: worst texel outside [old, new] (fraction of the brighter end, log) against seconds"),
            ("sans-serif", 16),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max, (1e-4..10.0).log_scale())
        .unwrap();
    chart.configure_mesh().x_desc("s").draw().unwrap();
    for (k, (scenario, seamless, direct)) in curves.iter().enumerate() {
        let colour = Palette99::pick(k).to_rgba();
        chart
            .draw_series(LineSeries::new(
                seamless.iter().map(|p| (p.0, p.1.max(1e-4))),
                colour.stroke_width(2),
            ))
            .unwrap()
            .label(scenario.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
        let faint = colour.mix(0.35);
        chart
            .draw_series(LineSeries::new(
                direct.iter().map(|p| (p.0, p.1.max(1e-4))),
                faint,
            ))
            .unwrap()
            .label(format!("{scenario} (direct)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], faint));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .unwrap();
    root.present().unwrap();
}

/// One incremental run: the converged engine, its curve (updates, seconds, RMS error
/// against the converged state, estimate) and each whole state's excursion outside [old,
/// new] with its time.
struct Incremental {
    engine: Engine,
    curve: Vec<(u64, f64, f64, f64)>,
    excursions: Vec<(f64, kiln::lightmap::transition::Excursion)>,
    /// Texel-light pairs evaluated until 90% of the initial error was gone: the work to
    /// 90%, free of the machine's noise.
    evaluations_to_90: u64,
    /// The same read off the curve between the two whole states around 10% of the error
    /// (log error against evaluations): the work on the way, without the size of the step
    /// that crosses.
    evaluations_to_90_between_states: f64,
}

/// Converges on `scene`, applies `edit` and steps to convergence again, with states kept
/// between old and new or not ([`Engine::set_seamless`]).
fn incremental(
    scene: &Scene,
    settings: &BakeSettings,
    edit: &Edit,
    budget: StepBudget,
    seamless: bool,
) -> Incremental {
    let mut engine = Engine::new(scene.clone(), settings.clone(), Backend::Cpu).unwrap();
    engine.set_seamless(seamless);
    engine.run_to_convergence(budget, 1_000_000).unwrap();
    let scale = engine.lightmap().scale;
    engine.apply(edit).unwrap();
    let run = converge(&mut engine, budget);
    let last = &run.last().unwrap().2;
    let curve: Vec<(u64, f64, f64, f64)> = run
        .iter()
        .map(|(u, s, m, est, _)| {
            (
                *u,
                *s,
                rms_luminance_difference(engine.atlas(), scale, m, last),
                *est,
            )
        })
        .collect();
    // How seamless: each whole state against [old, new] per texel.
    let transition = Transition::new(engine.atlas(), scale, &run[0].2, last);
    let excursions = run
        .iter()
        .map(|(_, s, m, ..)| (*s, transition.measure(engine.atlas(), m)))
        .collect();
    let target = curve[0].2 * 0.1;
    let crossing = curve.iter().position(|c| c.2 <= target);
    let evaluations_to_90 = crossing.map_or(u64::MAX, |k| run[k].4);
    let evaluations_to_90_between_states = crossing.map_or(f64::NAN, |k| {
        if k == 0 {
            return 0.0;
        }
        let (e0, e1) = (run[k - 1].4 as f64, run[k].4 as f64);
        let log = |e: f64| e.max(1e-12).ln();
        let (l0, l1) = (log(curve[k - 1].2), log(curve[k].2));
        e0 + ((l0 - log(target)) / (l0 - l1)).clamp(0.0, 1.0) * (e1 - e0)
    });
    Incremental {
        engine,
        curve,
        excursions,
        evaluations_to_90,
        evaluations_to_90_between_states,
    }
}

fn scenarios(state: &SceneState) -> Vec<(&'static str, Edit)> {
    let largest = state
        .objects
        .iter()
        .filter(|(_, o)| o.name != "hall" && o.name != "floor")
        .max_by(|a, b| {
            let v = |id| {
                state
                    .object_bounds(id)
                    .map_or(0.0, |b| b.diagonal().length())
            };
            v(*a.0).total_cmp(&v(*b.0))
        })
        .map(|(&id, _)| id)
        .unwrap();
    let (mover, movable) = state
        .objects
        .iter()
        .rfind(|(id, _)| **id != largest)
        .unwrap();
    let (scale, rotation, translation) = movable.transform.to_scale_rotation_translation();
    let light = *state.lights.keys().next().unwrap();
    let b = state.bounds();
    let centre = (b.min + b.max) * 0.5;
    vec![
        (
            "move object",
            Edit::MoveObject {
                object: (*mover).into(),
                transform: Transform {
                    translation: (translation + Vec3::new(0.25, 0.0, 0.15)).to_array(),
                    rotation: rotation.to_array(),
                    scale: scale.to_array(),
                },
            },
        ),
        (
            "rotate light",
            Edit::ModifyLight {
                light: light.into(),
                change: LightChange {
                    rotation: Some(state.lights[&light].rotation * Quat::from_rotation_x(0.3)),
                    ..Default::default()
                },
            },
        ),
        (
            "add light",
            Edit::AddLight {
                light: Light {
                    range: None,
                    name: "added".into(),
                    position: centre + Vec3::new(0.2, 0.3, 0.1),
                    rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
                    aperture: Aperture::Point,
                    profile: EmissionProfile::Spot {
                        inner_cone: 0.3,
                        outer_cone: 0.6,
                    },
                    intensity: Intensity::Candela(300.0),
                    color: Vec3::ONE,
                },
            },
        ),
        (
            "delete large object",
            Edit::RemoveObject {
                object: largest.into(),
            },
        ),
        (
            "change albedo",
            Edit::ChangeMaterial {
                material: (*state.materials.keys().next().unwrap()).into(),
                change: MaterialChange {
                    albedo: Some(Vec3::new(0.3, 0.5, 0.7)),
                    ..Default::default()
                },
            },
        ),
        (
            "change intensity",
            Edit::ModifyLight {
                light: light.into(),
                change: LightChange {
                    intensity: Some(Intensity::Lumens(1500.0)),
                    ..Default::default()
                },
            },
        ),
    ]
}

fn main() {
    let benchmarking = std::env::args().any(|a| a == "--bench");
    let scenes: Vec<(String, Scene, f32, u32)> = if benchmarking {
        vec![
            ("cornell".into(), demo::cornell(), 16.0, 20_000),
            ("warehouse 2".into(), demo::warehouse(2), 4.0, 20_000),
            ("warehouse 4".into(), demo::warehouse(4), 2.0, 40_000),
        ]
    } else {
        vec![("cornell".into(), demo::cornell(), 4.0, 2_000)]
    };
    // Optional scene filter: `cargo bench --bench engine -- cornell`.
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let scenes: Vec<_> = scenes
        .into_iter()
        .filter(|(n, ..)| filter.is_empty() || filter.iter().any(|f| n.contains(f.as_str())))
        .collect();
    let budget = StepBudget {
        paths: 1 << 16,
        updates: 16,
    };
    let mut csv =
        String::from("scene,scenario,run,updates,seconds,rms_error_lux,estimated_rms_lux\n");
    println!(
        "{:>12} {:>20} {:>9} {:>7} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7} {:>7} {:>6} {:>6} {:>7} {:>6} {:>6} {:>7} {:>8} {:>7} {:>7} {:>7} {:>8}",
        "scene",
        "scenario",
        "init lx",
        "upd90",
        "90% s",
        "99% s",
        "done s",
        "rebake90",
        "rebake99",
        "ratio90",
        "ratio99",
        "est/m",
        "rho",
        "worst",
        ">2%",
        ">10%",
        ">10% s",
        "direct90",
        "90%/dir",
        "dworst",
        "evals90",
        "evals90~"
    );
    let mut transitions_csv = String::from(
        "scene,scenario,run,seconds,worst_excursion,share_beyond_2,share_beyond_10,share_beyond_30\n",
    );
    let plots = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&plots).unwrap();
    for (name, scene, density, paths) in scenes {
        let mut settings = BakeSettings::default();
        settings.atlas.texels_per_metre = density;
        settings.paths.paths = paths;
        settings.clusters.budget = 512;
        settings.accumulate.shadow_samples = 1;
        let mut scene_curves: SceneCurves = Vec::new();
        let mut excursion_curves: Vec<ExcursionCurves> = Vec::new();
        for (scenario, edit) in scenarios(scene.current()) {
            let on = incremental(&scene, &settings, &edit, budget, true);
            // The same edit with steps that do not keep states between old and new: what
            // seamlessness costs, in the same run.
            let off = incremental(&scene, &settings, &edit, budget, false);
            let (curve, excursions, engine) = (&on.curve, &on.excursions, &on.engine);
            let initial = curve[0].2;
            let (u90, s90) = time_to(curve, initial * 0.1);
            let (_, s99) = time_to(curve, initial * 0.01);
            let done = curve.last().unwrap().1;
            let (est_ratio, rho) = estimate_quality(curve);
            let (_, direct90) = time_to(&off.curve, off.curve[0].2 * 0.1);
            let worst_of =
                |run: &Incremental| run.excursions.iter().map(|e| e.1.worst).fold(0.0, f64::max);
            for (run, xs) in [("seamless", excursions), ("direct", &off.excursions)] {
                for (s, x) in xs {
                    transitions_csv.push_str(&format!(
                        "{name},{scenario},{run},{s:.5},{:.6},{:.6},{:.6},{:.6}\n",
                        x.worst, x.beyond_2, x.beyond_10, x.beyond_30
                    ));
                }
            }
            let (worst, direct_worst) = (worst_of(&on), worst_of(&off));
            let beyond_2 = excursions.iter().map(|e| e.1.beyond_2).fold(0.0, f64::max);
            let beyond_10 = excursions.iter().map(|e| e.1.beyond_10).fold(0.0, f64::max);
            let last_beyond_10 = excursions
                .iter()
                .filter(|e| e.1.beyond_10 > 0.0)
                .map(|e| e.0)
                .fold(0.0, f64::max);
            excursion_curves.push((
                scenario.to_string(),
                excursions.iter().map(|(s, x)| (*s, x.worst)).collect(),
                off.excursions.iter().map(|(s, x)| (*s, x.worst)).collect(),
            ));
            // A full rebake of the edited scene from scratch, until it is as close to its
            // final state as the incremental run was after removing 90% / 99%.
            let scale = engine.lightmap().scale;
            let t = Instant::now();
            let mut fresh =
                Engine::new(engine.scene().clone(), settings.clone(), Backend::Cpu).unwrap();
            let setup = t.elapsed().as_secs_f64();
            let fresh_run = converge(&mut fresh, budget);
            let fresh_last = &fresh_run.last().unwrap().2;
            let fresh_curve: Vec<(u64, f64, f64, f64)> = fresh_run
                .iter()
                .map(|(u, s, m, est, _)| {
                    (
                        *u,
                        setup + *s,
                        rms_luminance_difference(fresh.atlas(), scale, m, fresh_last),
                        *est,
                    )
                })
                .collect();
            let (_, r90) = time_to(&fresh_curve, initial * 0.1);
            let (_, r99) = time_to(&fresh_curve, initial * 0.01);
            for (run, c) in [
                ("incremental", curve),
                ("direct", &off.curve),
                ("rebake", &fresh_curve),
            ] {
                for (u, s, e, est) in c.iter() {
                    csv.push_str(&format!(
                        "{name},{scenario},{run},{u},{s:.5},{e:.6},{est:.6}\n"
                    ));
                }
            }
            println!(
                "{:>12} {:>20} {:>9.3} {:>7} {:>8.3} {:>8.3} {:>8.3} {:>9.3} {:>9.3} {:>7.1} {:>7.1} {:>6.2} {:>6.2} {:>7.3} {:>6.3} {:>6.3} {:>7.3} {:>8.3} {:>7.2} {:>7.3} {:>7.2} {:>8.2}",
                name,
                scenario,
                initial,
                u90,
                s90,
                s99,
                done,
                r90,
                r99,
                r90 / s90.max(1e-9),
                r99 / s99.max(1e-9),
                est_ratio,
                rho,
                worst,
                beyond_2,
                beyond_10,
                last_beyond_10,
                direct90,
                s90 / direct90.max(1e-9),
                direct_worst,
                // No texel evaluated on either way (a power change re-powers from memory).
                if off.evaluations_to_90 == 0 {
                    f64::NAN
                } else {
                    on.evaluations_to_90 as f64 / off.evaluations_to_90 as f64
                },
                on.evaluations_to_90_between_states / off.evaluations_to_90_between_states
            );
            scene_curves.push((
                scenario.to_string(),
                curve.iter().map(|p| (p.1, p.2, p.3)).collect(),
                fresh_curve.iter().map(|p| (p.1, p.2)).collect(),
            ));
        }
        let file = format!("convergence-{}.svg", name.replace(' ', "-"));
        plot(&plots.join(&file), &name, &scene_curves);
        let transitions = format!("transitions-{}.svg", name.replace(' ', "-"));
        plot_transitions(&plots.join(&transitions), &name, &excursion_curves);
        if benchmarking {
            let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/plots");
            std::fs::create_dir_all(&docs).unwrap();
            for f in [&file, &transitions] {
                std::fs::copy(plots.join(f), docs.join(f)).unwrap();
            }
        }
    }
    std::fs::write(plots.join("convergence.csv"), csv).unwrap();
    std::fs::write(plots.join("transitions.csv"), transitions_csv).unwrap();
}
