//! Convergence after an edit (after the paper's Figure 11): for each scenario the engine
//! starts converged, the edit is applied, and after every step the RMS error of the lightmap
//! against the state it converges to is recorded, by update count and by seconds. The time
//! to remove 90% and 99% of the initial error is compared with a full rebake from scratch of
//! the edited scene reaching 99% of its own final state. Writes
//! `target/bench/convergence.csv` (curves) and prints a summary table.
//! Run: `cargo bench --bench engine`.

use glam::{Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::bake::BakeSettings;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
use kiln::scene::{demo, Edit, LightChange, MaterialChange, Scene, SceneState, Transform};
use std::time::Instant;

/// Fixed-point sums of every page.
type Sums = Vec<Vec<[i64; 3]>>;

fn sums(e: &Engine) -> Sums {
    e.lightmap().pages.iter().map(|p| p.sums.clone()).collect()
}

fn rms(a: &[Vec<[i64; 3]>], b: &[Vec<[i64; 3]>], scale: f64) -> f64 {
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

/// Steps to convergence recording (updates so far, seconds, lightmap) after every step.
fn converge(engine: &mut Engine, budget: StepBudget) -> Vec<(u64, f64, Sums)> {
    let t = Instant::now();
    let mut updates = 0;
    let mut out = vec![(0, 0.0, sums(engine))];
    loop {
        let r = engine.step(budget).unwrap();
        updates += r.updates;
        out.push((updates, t.elapsed().as_secs_f64(), sums(engine)));
        if r.converged || out.len() > 100_000 {
            return out;
        }
    }
}

/// First (updates, seconds) at which the error is at most `fraction` of the initial one.
fn time_to(curve: &[(u64, f64, f64)], fraction: f64) -> (u64, f64) {
    let initial = curve[0].2;
    curve
        .iter()
        .find(|(_, _, e)| *e <= initial * fraction)
        .map(|&(u, s, _)| (u, s))
        .unwrap_or((u64::MAX, f64::NAN))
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
                object: *mover,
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
                light,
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
            Edit::RemoveObject { object: largest },
        ),
        (
            "change albedo",
            Edit::ChangeMaterial {
                material: *state.materials.keys().next().unwrap(),
                change: MaterialChange {
                    albedo: Some(Vec3::new(0.3, 0.5, 0.7)),
                    ..Default::default()
                },
            },
        ),
        (
            "change intensity",
            Edit::ModifyLight {
                light,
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
    let budget = StepBudget {
        paths: 4_096,
        balance_operations: 32,
        updates: 16,
    };
    let mut csv = String::from("scene,scenario,updates,seconds,rms_error_lux\n");
    println!(
        "{:>12} {:>20} {:>10} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "scene", "scenario", "init RMS", "updates", "90% s", "99% s", "done s", "rebake99", "ratio"
    );
    for (name, scene, density, paths) in scenes {
        let mut settings = BakeSettings::default();
        settings.atlas.texels_per_metre = density;
        settings.paths.paths = paths;
        settings.clusters.budget = 512;
        settings.accumulate.shadow_samples = 1;
        for (scenario, edit) in scenarios(scene.current()) {
            let mut engine = Engine::new(scene.clone(), settings.clone(), Backend::Cpu).unwrap();
            engine.run_to_convergence(budget, 1_000_000).unwrap();
            let scale = engine.lightmap().scale as f64;
            engine.apply(&edit).unwrap();
            let run = converge(&mut engine, budget);
            let last = &run.last().unwrap().2;
            let curve: Vec<(u64, f64, f64)> = run
                .iter()
                .map(|(u, s, m)| (*u, *s, rms(m, last, scale)))
                .collect();
            for (u, s, e) in &curve {
                csv.push_str(&format!("{name},{scenario},{u},{s:.5},{e:.6}\n"));
            }
            let (u90, s90) = time_to(&curve, 0.1);
            let (_, s99) = time_to(&curve, 0.01);
            let done = curve.last().unwrap().1;
            // A full rebake of the edited scene, to 99% of its own final state.
            let t = Instant::now();
            let mut fresh =
                Engine::new(engine.scene().clone(), settings.clone(), Backend::Cpu).unwrap();
            let setup = t.elapsed().as_secs_f64();
            let fresh_run = converge(&mut fresh, budget);
            let fresh_last = &fresh_run.last().unwrap().2;
            let fresh_curve: Vec<(u64, f64, f64)> = fresh_run
                .iter()
                .map(|(u, s, m)| (*u, setup + *s, rms(m, fresh_last, scale)))
                .collect();
            let (_, r99) = time_to(&fresh_curve, 0.01);
            println!(
                "{:>12} {:>20} {:>10.3} {:>8} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.1}",
                name,
                scenario,
                curve[0].2,
                u90,
                s90,
                s99,
                done,
                r99,
                r99 / s99.max(1e-9)
            );
        }
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("convergence.csv"), csv).unwrap();
}
