//! The update engine: after any edit sequence, stepping to convergence leaves the lightmap
//! exactly equal to the current selection's lights accumulated afresh in the current scene,
//! and an intensity-only edit traces nothing.

use glam::Vec3;
use kiln::accumulate::{accumulate, Backend, BatchEntry};
use kiln::engine::{Engine, StepBudget};
use kiln::lightmap::Lightmap;
use kiln::scene::{
    demo, Edit, Intensity, LightChange, LightId, MaterialChange, MaterialId, ObjectId, Transform,
};
use kiln::settings::BakeSettings;

fn settings() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = 4.0;
    s.paths.paths = 2_000;
    s.clusters.budget = 48;
    s.accumulate.shadow_samples = 1;
    s
}

/// The lightmap a fresh accumulation of the engine's current selection gives.
fn fresh(engine: &Engine) -> Lightmap {
    let mut lm = Lightmap::new(engine.atlas(), engine.lightmap().scale);
    let epoch =
        kiln::accumulate::Epoch::new(engine.store().state().clone(), engine.store().bvh().clone());
    let batch: Vec<BatchEntry> = engine
        .clusters()
        .selected()
        .iter()
        .flat_map(|&n| engine.clusters().lights(n, engine.store().state().as_ref()))
        .map(|l| BatchEntry {
            light: l.light,
            sign: 1,
            epoch: epoch.clone(),
        })
        .collect();
    accumulate(
        &mut lm,
        engine.atlas(),
        &batch,
        engine.accumulate_settings(),
    );
    lm
}

/// A bake from scratch of the engine's current scene with its layout (atlas, fixed-point
/// scale, path allocation), stepped to convergence.
fn fresh_bake(engine: &Engine) -> Engine {
    let mut bake = Engine::with_layout(
        engine.scene().clone(),
        engine.layout(),
        settings(),
        Backend::Cpu,
    )
    .unwrap();
    bake.run_to_convergence(StepBudget::default(), 100_000)
        .unwrap();
    bake
}

fn assert_equal(a: &Lightmap, b: &Lightmap, what: &str) {
    for (p, (x, y)) in a.pages.iter().zip(&b.pages).enumerate() {
        let bad = x.sums.iter().zip(&y.sums).filter(|(u, v)| u != v).count();
        assert_eq!(
            bad, 0,
            "{what}: page {p} has {bad} texels unlike a fresh accumulation"
        );
    }
}

#[test]
fn converged_lightmap_equals_a_fresh_accumulation_after_edits() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget {
        paths: 700,
        updates: 8,
    };
    engine.run_to_convergence(budget, 10_000).unwrap();
    assert!(!engine.lightmap().is_zero());
    assert_equal(engine.lightmap(), &fresh(&engine), "initial bake");
    let edits = [
        Edit::MoveObject {
            object: ObjectId(6).into(),
            transform: Transform {
                translation: [0.1, 0.3, 0.2],
                rotation: [0.0, 0.2, 0.0, 0.98],
                scale: [1.0, 1.0, 1.0],
            },
        },
        Edit::ChangeMaterial {
            material: MaterialId(1).into(),
            change: MaterialChange {
                albedo: Some(Vec3::new(0.2, 0.6, 0.2)),
                ..Default::default()
            },
        },
        Edit::ModifyLight {
            light: LightId(0).into(),
            change: LightChange {
                intensity: Some(Intensity::Lumens(5000.0)),
                ..Default::default()
            },
        },
        Edit::RemoveObject {
            object: ObjectId(5).into(),
        },
    ];
    for (k, e) in edits.iter().enumerate() {
        engine.apply(e).unwrap();
        // Edits may also arrive before the previous one converged.
        if k % 2 == 0 {
            engine.step(budget).unwrap();
            continue;
        }
        engine.run_to_convergence(budget, 10_000).unwrap();
        assert_equal(
            engine.lightmap(),
            &fresh(&engine),
            &format!("after edit {k}"),
        );
    }
    engine.run_to_convergence(budget, 10_000).unwrap();
    assert_equal(engine.lightmap(), &fresh(&engine), "after all edits");
}

#[test]
fn intensity_edit_traces_nothing() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget::default();
    engine.run_to_convergence(budget, 10_000).unwrap();
    let rays_before = engine.store().counters().rays();
    engine
        .apply(&Edit::ModifyLight {
            light: LightId(0).into(),
            change: LightChange {
                intensity: Some(Intensity::Lumens(1000.0)),
                ..Default::default()
            },
        })
        .unwrap();
    engine.run_to_convergence(budget, 10_000).unwrap();
    assert_eq!(
        engine.store().counters().rays(),
        rays_before,
        "an intensity edit traced rays"
    );
    assert_equal(
        engine.lightmap(),
        &fresh(&engine),
        "after the intensity edit",
    );
}

/// Edits that change no geometry leave every shadow as it was: after an albedo edit or a
/// light's intensity edit no node is re-evaluated for visibility (no differential update),
/// the edited light's direct lights go first, and the nodes re-baked are only those whose
/// lights changed.
#[test]
fn geometry_free_edits_reevaluate_no_visibility() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget::default();
    engine.run_to_convergence(budget, 10_000).unwrap();
    let edits = [
        Edit::ChangeMaterial {
            material: MaterialId(0).into(),
            change: MaterialChange {
                albedo: Some(Vec3::new(0.2, 0.6, 0.3)),
                ..Default::default()
            },
        },
        Edit::ModifyLight {
            light: LightId(0).into(),
            change: LightChange {
                intensity: Some(Intensity::Lumens(2500.0)),
                ..Default::default()
            },
        },
    ];
    for edit in edits {
        let selected = engine.clusters().selected().len() as u64;
        engine.apply(&edit).unwrap();
        let first = engine.step(budget).unwrap();
        let mut total = first;
        while !total.converged {
            let r = engine.step(budget).unwrap();
            total.updates += r.updates;
            total.differential_updates += r.differential_updates;
            total.rays += r.rays;
            total.converged = r.converged;
        }
        assert_eq!(
            total.differential_updates, 0,
            "{edit:?}: shadows re-evaluated"
        );
        assert!(
            total.updates <= selected,
            "{edit:?}: {} updates for {selected} nodes",
            total.updates
        );
        if matches!(edit, Edit::ModifyLight { .. }) {
            assert_eq!(total.rays, 0, "an intensity edit traced rays");
            assert!(
                first.emitter_updates > 0,
                "the light's direct lights did not go first"
            );
        }
        assert_equal(
            engine.lightmap(),
            &fresh(&engine),
            &format!("after {edit:?}"),
        );
    }
}

/// Between any two steps — converged or not, with selection changes and stale epochs in
/// flight — the lightmap is exactly the accumulation of the lights the engine says are in it,
/// each under the epoch it was added with: no update is ever half applied.
#[test]
fn every_intermediate_state_is_whole_updates() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget {
        paths: 400,
        updates: 3,
    };
    let check = |engine: &Engine, what: &str| {
        let mut lm = Lightmap::new(engine.atlas(), engine.lightmap().scale);
        accumulate(
            &mut lm,
            engine.atlas(),
            &engine.baked_lights(),
            engine.accumulate_settings(),
        );
        // And what the preview shows ahead on moved objects' texels.
        let previewed: Vec<_> = engine.previewed().copied().collect();
        lm.add_texel_changes(&previewed, 1);
        assert_equal(engine.lightmap(), &lm, what);
    };
    for k in 0..40 {
        engine.step(budget).unwrap();
        check(&engine, &format!("initial step {k}"));
    }
    engine
        .apply(&Edit::MoveObject {
            object: ObjectId(5).into(),
            transform: Transform {
                translation: [-0.2, 0.6, 0.1],
                rotation: [0.0, 0.3, 0.0, 0.954],
                scale: [1.0, 1.0, 1.0],
            },
        })
        .unwrap();
    let mut differential = 0;
    let mut avoided = 0;
    for k in 0..200 {
        let r = engine.step(budget).unwrap();
        differential += r.differential_updates;
        avoided += r.evaluations_avoided;
        check(&engine, &format!("step {k} after the move"));
        if r.converged {
            break;
        }
    }
    assert!(engine.converged());
    // Nodes whose lights the move did not change (the ceiling light's own, at least) were
    // moved to the new epoch differentially.
    assert!(
        differential > 0 && avoided > 0,
        "{differential} differential updates"
    );
}

/// An edit nobody's paths or shadow rays touch — a box moved behind the room's back wall —
/// re-traces nothing, evaluates no texel and leaves the lightmap as it was.
#[test]
fn an_edit_behind_a_closed_wall_changes_nothing() {
    let mut scene = demo::cornell();
    let mesh = scene.current().objects[&ObjectId(6)].mesh;
    let hidden = Transform {
        translation: [0.0, 1.0, -4.0],
        rotation: [0.0, 0.0, 0.0, 1.0],
        scale: [0.5, 0.5, 0.5],
    };
    scene
        .apply(&Edit::AddObject {
            name: "behind".into(),
            mesh: mesh.into(),
            transform: hidden,
            materials: vec![MaterialId(0).into()],
            receives_lightmap: false,
        })
        .unwrap();
    let id = *scene.current().objects.keys().last().unwrap();
    let mut engine = Engine::new(scene, settings(), Backend::Cpu).unwrap();
    let budget = StepBudget::default();
    engine.run_to_convergence(budget, 10_000).unwrap();
    let before = engine.lightmap().clone();
    let rays = engine.store().counters().rays();
    engine
        .apply(&Edit::MoveObject {
            object: id.into(),
            transform: Transform {
                translation: [0.6, 1.2, -4.5],
                ..hidden
            },
        })
        .unwrap();
    let mut evaluations = 0;
    loop {
        let r = engine.step(budget).unwrap();
        evaluations += r.texel_light_evaluations;
        assert_eq!(
            r.lights_added + r.lights_subtracted,
            0,
            "lights were re-baked: {r:?}"
        );
        if r.converged {
            break;
        }
    }
    assert_eq!(
        engine.store().counters().rays(),
        rays,
        "paths were re-traced"
    );
    assert_eq!(evaluations, 0, "texels were evaluated");
    assert_equal(engine.lightmap(), &before, "the hidden move");
}

/// Random edit sessions (moves, materials, lights, removed and added objects), with edits
/// arriving after a random number of steps: once converged,
/// the lightmap is exactly a fresh accumulation of the current selection in the final scene,
/// and bit for bit a fresh bake of the final scene with the same layout (atlas, fixed-point
/// scale, path allocation).
#[test]
fn random_edit_sessions_converge_to_a_fresh_accumulation() {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestRunner};
    let cases = std::env::var("KILN_ENGINE_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Default::default()
    });
    let edit = (0u8..6, 0u32..8, -1.0f32..1.0, 0.0f32..1.0, 0usize..6);
    runner
        .run(&prop::collection::vec(edit, 1..5), |edits| {
            let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
            let budget = StepBudget {
                paths: 500,
                updates: 6,
            };
            engine.run_to_convergence(budget, 10_000).unwrap();
            for (kind, pick, a, c, steps) in edits {
                let s = engine.scene().current().clone();
                let object = *s
                    .objects
                    .keys()
                    .nth(pick as usize % s.objects.len())
                    .unwrap();
                let e = match kind {
                    0 => Edit::MoveObject {
                        object: object.into(),
                        transform: Transform {
                            translation: [a * 0.5, 0.3 + c, a * 0.3],
                            rotation: [0.0, a * 0.3, 0.0, 1.0],
                            scale: [0.5, 0.5, 0.5],
                        },
                    },
                    1 => Edit::ChangeMaterial {
                        material: MaterialId(pick % 3).into(),
                        change: MaterialChange {
                            albedo: Some(Vec3::new(c, 0.5, 1.0 - c)),
                            ..Default::default()
                        },
                    },
                    2 => Edit::ModifyLight {
                        light: LightId(0).into(),
                        change: LightChange {
                            intensity: Some(Intensity::Lumens(500.0 + 4000.0 * c)),
                            ..Default::default()
                        },
                    },
                    3 => Edit::RemoveObject {
                        object: object.into(),
                    },
                    // A lightmapped object added after the bake gets texels (issue 16).
                    5 => Edit::AddObject {
                        name: format!("added {pick}"),
                        mesh: s.objects[&object].mesh.into(),
                        transform: Transform {
                            translation: [a * 0.5, 0.2 + c, a * 0.3],
                            rotation: [0.0, 0.0, 0.0, 1.0],
                            scale: [0.25, 0.25, 0.25],
                        },
                        materials: vec![MaterialId(pick % 3).into()],
                        receives_lightmap: true,
                    },
                    _ => Edit::ModifyLight {
                        light: LightId(0).into(),
                        change: LightChange {
                            position: Some(Vec3::new(a * 0.5, 1.99, c - 0.5)),
                            ..Default::default()
                        },
                    },
                };
                let _ = engine.apply(&e);
                for _ in 0..steps {
                    engine.step(budget).unwrap();
                }
            }
            engine.run_to_convergence(budget, 100_000).unwrap();
            let f = fresh(&engine);
            for (x, y) in engine.lightmap().pages.iter().zip(&f.pages) {
                prop_assert!(
                    x.sums == y.sums,
                    "converged lightmap differs from a fresh accumulation"
                );
            }
            // A fresh bake of the final scene (same settings, same atlas) from scratch.
            let bake = fresh_bake(&engine);
            // Balancing restarts from the roots after an edit, so the cut is the one a fresh
            // bake reaches (octree node ids differ with allocation order; the regions and
            // the lights do not): the lightmaps agree bit for bit.
            for (x, y) in engine.lightmap().pages.iter().zip(&bake.lightmap().pages) {
                prop_assert!(
                    x.sums == y.sums,
                    "converged lightmap differs from a fresh bake"
                );
            }
            prop_assert_eq!(
                engine.clusters().selected().len(),
                bake.clusters().selected().len()
            );
            Ok(())
        })
        .unwrap();
}

/// The first bake fills the lightmap in whole updates, the most visible first: a publication
/// after any step shows part of the final light (never more, never a half-added node), and
/// the first quarter of the updates brings most of it. It converges to the one-batch
/// accumulation of the cut bit for bit.
#[test]
fn the_first_bake_fills_in_brightest_first() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget {
        paths: 1 << 16,
        updates: 4,
    };
    let total = |lm: &Lightmap| -> f64 {
        lm.pages
            .iter()
            .flat_map(|p| p.sums.iter())
            .map(|s| (s[0] + s[1] + s[2]) as f64)
            .sum()
    };
    let mut curve = Vec::new();
    let mut updates = 0;
    for _ in 0..1000 {
        let r = engine.step(budget).unwrap();
        assert!(r.updates <= 4, "a step applies at most its budget");
        updates += r.updates;
        curve.push((updates, total(engine.lightmap())));
        if r.converged {
            break;
        }
    }
    assert!(engine.converged());
    assert_equal(engine.lightmap(), &fresh(&engine), "first bake");
    let last = curve.last().unwrap().1;
    let (first_updates, first) = curve[0];
    println!(
        "first bake: {} updates in {} steps; after the first step {:.1}% of the light",
        updates,
        curve.len(),
        100.0 * first / last
    );
    assert!(
        curve.len() > 4,
        "the first bake came in {} steps",
        curve.len()
    );
    assert!(first > 0.0 && first < last, "first step {first} of {last}");
    assert!(
        curve.windows(2).all(|w| w[0].1 <= w[1].1) && curve.iter().all(|c| c.1 <= last),
        "a first bake only adds light: {curve:?}"
    );
    let quarter = curve
        .iter()
        .find(|(u, _)| *u >= updates / 4)
        .map(|c| c.1)
        .unwrap();
    println!(
        "after a quarter of the updates: {:.1}% ({first_updates} updates: {:.1}%)",
        100.0 * quarter / last,
        100.0 * first / last
    );
    assert!(
        quarter > 0.5 * last,
        "a quarter of the updates gave {:.1}% of the light",
        100.0 * quarter / last
    );
}

/// Objects added after the bake get lightmap texels (issue 16) and are lit exactly: after
/// adding, moving mid-update, removing (the freed space taken again by the next object) and
/// stepping to convergence, the lightmap is every time a fresh accumulation and a fresh bake
/// with the engine's layout, bit for bit, and the added object's texels hold light.
#[test]
fn added_objects_get_texels_and_converge_exactly() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let budget = StepBudget::default();
    engine.run_to_convergence(budget, 10_000).unwrap();
    let mesh = engine.scene().current().objects[&ObjectId(6)].mesh;
    let add = |name: &str, x: f32| Edit::AddObject {
        name: name.into(),
        mesh: mesh.into(),
        transform: Transform {
            translation: [x, 0.15, 0.1],
            rotation: [0.0, 0.0, 0.0, 1.0],
            scale: [0.3, 0.3, 0.3],
        },
        materials: vec![MaterialId(0).into()],
        receives_lightmap: true,
    };
    let texels_of = |engine: &Engine, id: ObjectId| -> (usize, i64) {
        let mut n = 0;
        let mut light = 0;
        for (page, acc) in engine.atlas().pages.iter().zip(&engine.lightmap().pages) {
            for (t, s) in page.texels.iter().zip(&acc.sums) {
                if t.is_some_and(|t| t.object == id && !t.invalid) {
                    n += 1;
                    light += s[1];
                }
            }
        }
        (n, light)
    };
    let check = |engine: &Engine, what: &str| {
        assert_equal(engine.lightmap(), &fresh(engine), what);
        assert_equal(engine.lightmap(), fresh_bake(engine).lightmap(), what);
    };
    let version = engine.atlas_version();
    engine.apply(&add("first", -0.4)).unwrap();
    let first = *engine.scene().current().objects.keys().last().unwrap();
    assert!(engine.atlas().holds(first));
    assert!(engine.atlas_version() > version);
    for _ in 0..3 {
        engine.step(budget).unwrap();
    }
    engine
        .apply(&Edit::MoveObject {
            object: first.into(),
            transform: Transform {
                translation: [-0.3, 0.15, 0.2],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [0.3, 0.3, 0.3],
            },
        })
        .unwrap();
    engine.run_to_convergence(budget, 100_000).unwrap();
    let (n, light) = texels_of(&engine, first);
    assert!(
        n > 0 && light > 0,
        "the added box: {n} texels, light {light}"
    );
    check(&engine, "after adding and moving");
    let pages = engine.atlas().pages.len();
    let used = engine.atlas().stats.used_texels;
    for _ in 0..2 {
        engine.step(budget).unwrap();
    }
    engine
        .apply(&Edit::RemoveObject {
            object: first.into(),
        })
        .unwrap();
    assert!(!engine.atlas().holds(first));
    assert!(engine.atlas().stats.used_texels < used);
    engine.step(budget).unwrap();
    engine.apply(&add("second", 0.2)).unwrap();
    let second = *engine.scene().current().objects.keys().last().unwrap();
    assert_eq!(
        engine.atlas().pages.len(),
        pages,
        "the freed space is taken again"
    );
    engine.run_to_convergence(budget, 100_000).unwrap();
    assert!(texels_of(&engine, second).1 > 0);
    check(&engine, "after removing and adding again");
}
