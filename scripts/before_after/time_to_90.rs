//! Time to 90% after an edit, one scenario per run, for `scripts/before_after.sh`: the same
//! scenes, settings, step budget and edits as `benches/engine.rs`, written against the
//! library calls both the code before issue 21 and today's have, so that one harness times
//! both builds. The engine starts converged; the edit is applied; each step is timed with
//! the estimate a server publishes with it; the lightmap snapshots taken after each step
//! are not timed. Prints one line: seconds to the first whole state with at most 10% of the
//! initial RMS error left, seconds to convergence, texel-light evaluations to 90%.
//! Args: `cornell|w2|w4 SCENARIO(0-5) MODE` (MODE: before, seamless or direct).
use glam::{Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::lightmap::{rms_luminance_difference, Sums};
use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
use kiln::scene::{demo, Edit, LightChange, MaterialChange, SceneState, Transform};
use kiln::settings::BakeSettings; // BAKE_SETTINGS
use std::time::{Duration, Instant};

fn scenarios(state: &SceneState) -> Vec<(&'static str, Edit)> {
    let largest = state
        .objects
        .iter()
        .filter(|(_, o)| o.name != "hall" && o.name != "floor")
        .max_by(|a, b| {
            let v = |id| state.object_bounds(id).map_or(0.0, |b| b.diagonal().length());
            v(*a.0).total_cmp(&v(*b.0))
        })
        .map(|(&id, _)| id)
        .unwrap();
    let (mover, movable) = state.objects.iter().rfind(|(id, _)| **id != largest).unwrap();
    let (scale, rotation, translation) = movable.transform.to_scale_rotation_translation();
    let light = *state.lights.keys().next().unwrap();
    let b = state.bounds();
    let centre = (b.min + b.max) * 0.5;
    let modify = |change| Edit::ModifyLight {
        light: light.into(),
        change,
    };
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
            modify(LightChange {
                rotation: Some(state.lights[&light].rotation * Quat::from_rotation_x(0.3)),
                ..Default::default()
            }),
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
            modify(LightChange {
                intensity: Some(Intensity::Lumens(1500.0)),
                ..Default::default()
            }),
        ),
    ]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (scene, density, paths) = match args[0].as_str() {
        "cornell" => (demo::cornell(), 16.0, 20_000),
        "w2" => (demo::warehouse(2), 4.0, 20_000),
        _ => (demo::warehouse(4), 2.0, 40_000),
    };
    let which: usize = args[1].parse().unwrap();
    let mode = args[2].as_str();
    let budget = StepBudget {
        paths: 1 << 16,
        updates: 16,
    };
    let mut settings = BakeSettings::default();
    settings.atlas.texels_per_metre = density;
    settings.paths.paths = paths;
    settings.clusters.budget = 512;
    settings.accumulate.shadow_samples = 1;
    let (name, edit) = scenarios(scene.current()).swap_remove(which);
    let mut engine = Engine::new(scene.clone(), settings, Backend::Cpu).unwrap();
    engine.set_seamless(mode == "seamless"); // SET_SEAMLESS
    engine.run_to_convergence(budget, 1_000_000).unwrap();
    let scale = engine.lightmap().scale;
    let old: Sums = engine.lightmap().sums();
    engine.apply(&edit).unwrap();
    let t = Instant::now();
    let mut untimed = Duration::ZERO;
    // (seconds, evaluations so far, lightmap) after each step.
    let mut states: Vec<(f64, u64, Sums)> = vec![(0.0, 0, old)];
    let mut evaluations = 0;
    loop {
        let r = engine.step(budget).unwrap();
        std::hint::black_box(engine.estimate_with_tiles());
        evaluations += r.texel_light_evaluations;
        let m = Instant::now();
        let sums = engine.lightmap().sums();
        untimed += m.elapsed();
        states.push(((t.elapsed() - untimed).as_secs_f64(), evaluations, sums));
        if r.converged {
            break;
        }
    }
    let last = states.last().unwrap().2.clone();
    let error = |s: &Sums| rms_luminance_difference(engine.atlas(), scale, s, &last);
    let target = error(&states[0].2) * 0.1;
    let at90 = states.iter().find(|s| error(&s.2) <= target).unwrap();
    println!(
        "{},{},{},{},{:.4},{:.4},{}",
        args[0],
        which,
        name,
        mode,
        at90.0,
        states.last().unwrap().0,
        at90.1
    );
}
