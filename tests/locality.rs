//! Edits cost what they change, and culling changes no bit: occlusion culling of (texel
//! block, light) pairs gives exactly the lightmap of evaluating every pair; incremental runs
//! with culling, per-light re-bakes, re-powering and taking out from recorded terms or in
//! one evaluation, and block-wise differential re-evaluation converge bit for bit to a fresh
//! bake; an edit inside a closed room
//! evaluates no texel of another room.

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::demo::{box_mesh, SceneBuilder};
use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
use kiln::scene::{demo, Edit, Material, ObjectId, Scene};
use kiln::settings::BakeSettings;

fn settings() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = 2.5;
    s.paths.paths = 4_000;
    s.clusters.budget = 96;
    s.accumulate.shadow_samples = 2;
    s
}

const BUDGET: StepBudget = StepBudget {
    paths: 1 << 14,
    updates: 32,
};

fn sums(e: &Engine) -> Vec<Vec<[i64; 3]>> {
    e.lightmap().pages.iter().map(|p| p.sums.clone()).collect()
}

fn differing(a: &Engine, b: &Engine) -> usize {
    sums(a)
        .iter()
        .zip(&sums(b))
        .map(|(x, y)| x.iter().zip(y).filter(|(u, v)| u != v).count())
        .sum()
}

fn object_named(scene: &Scene, name: &str) -> ObjectId {
    *scene
        .current()
        .objects
        .iter()
        .find(|(_, o)| o.name == name)
        .map(|(id, _)| id)
        .unwrap()
}

fn move_to(object: ObjectId, at: Vec3) -> Edit {
    serde_json::from_str(&format!(
        r#"{{"edit":"move_object","object":{},"transform":{{"translation":[{},{},{}]}}}}"#,
        object.0, at.x, at.y, at.z
    ))
    .unwrap()
}

/// A bake from scratch of `engine`'s scene with its layout, run to convergence: what every
/// incremental run must end on, bit for bit.
fn fresh_bake(engine: &Engine, settings: BakeSettings) -> Engine {
    let mut fresh = Engine::with_layout(
        engine.scene().clone(),
        engine.layout(),
        settings,
        Backend::Cpu,
    )
    .unwrap();
    fresh.run_to_convergence(BUDGET, 10_000).unwrap();
    fresh
}

/// Bakes `scene` to convergence, counting the pairs evaluated and proven in shadow.
fn bake(scene: Scene, settings: BakeSettings) -> (Engine, u64, u64) {
    let (engine, evaluated, culled, _) = bake_counting(scene, settings);
    (engine, evaluated, culled)
}

/// As [`bake`], also counting the pairs evaluated without a shadow ray (nothing between).
fn bake_counting(scene: Scene, settings: BakeSettings) -> (Engine, u64, u64, u64) {
    let mut engine = Engine::new(scene, settings, Backend::Cpu).unwrap();
    let (mut evaluated, mut culled, mut unoccluded) = (0, 0, 0);
    for _ in 0..10_000 {
        let r = engine.step(BUDGET).unwrap();
        evaluated += r.texel_light_evaluations;
        culled += r.texel_light_culled;
        unoccluded += r.texel_light_unoccluded;
        if r.converged {
            return (engine, evaluated, culled, unoccluded);
        }
    }
    panic!("no convergence");
}

#[test]
fn culling_changes_no_bit_and_skips_the_other_rooms() {
    let scene = demo::office(4);
    let (with_culling, evaluated, culled, unoccluded) = bake_counting(scene.clone(), settings());
    let mut all = settings();
    all.accumulate.culling = false;
    let (plain, plain_evaluated, plain_culled, plain_unoccluded) = bake_counting(scene, all);
    // Pairs nothing stands between trace no shadow ray, and their light is the same bits.
    assert_eq!(plain_unoccluded, 0);
    let free = unoccluded as f64 / evaluated as f64;
    println!("office(4): {unoccluded} of {evaluated} evaluated pairs traced no ray ({free:.3})");
    assert!(
        free > 0.05,
        "only {free:.3} of the evaluated pairs without a ray"
    );
    assert_eq!(
        differing(&with_culling, &plain),
        0,
        "culling changed texels"
    );
    assert_eq!(plain_culled, 0);
    assert_eq!(evaluated + culled, plain_evaluated);
    let share = culled as f64 / plain_evaluated as f64;
    println!("office(4): {culled} of {plain_evaluated} texel-light pairs culled ({share:.3})");
    // Four rooms and a corridor: most lights are behind a wall or face away from most
    // texels.
    assert!(share > 0.4, "only {share:.3} of the pairs culled");
}

#[test]
fn edits_in_the_office_converge_to_a_fresh_bake() {
    let scene = demo::office(4);
    // With room to record every light's contribution, and with a record budget of 1 MiB
    // that holds only some: lights taken out or re-powered from their terms and lights
    // evaluated again mix in one run, and both end on the fresh bake's bits.
    let (roomy, _, _) = bake(scene.clone(), settings());
    let mut tight_settings = settings();
    tight_settings.accumulate.contribution_cache_mib = 1;
    let (tight, _, _) = bake(scene.clone(), tight_settings);
    let mut engines = [roomy, tight];
    let desk = object_named(&scene, "desk_1");
    let at = scene.current().objects[&desk].transform.translation;
    let lamp = r#"{"edit":"add_light","light":{"name":"lamp","position":[7.0,1.2,3.0],"rotation":[0,0,0,1],"aperture":{"shape":"point"},"profile":{"kind":"isotropic"},"intensity":{"candela":40.0},"color":[1.0,0.9,0.7]}}"#;
    let edits = [
        move_to(desk, Vec3::from(at) + Vec3::new(-0.6, 0.0, 0.3)),
        serde_json::from_str(lamp).unwrap(),
        serde_json::from_str(
            r#"{"edit":"modify_light","light":1,"change":{"intensity":{"candela":60.0}}}"#,
        )
        .unwrap(),
        // Through the doorway into the corridor.
        move_to(desk, Vec3::new(6.5, 0.375, 0.0)),
    ];
    let mut differential = 0;
    let mut relit = [0; 2];
    let mut from_terms = [0; 2];
    let mut relit_by_moves = 0;
    let mut carried = 0;
    for (k, e) in edits.iter().enumerate() {
        for (j, engine) in engines.iter_mut().enumerate() {
            engine.apply(e).unwrap();
            for _ in 0..10_000 {
                let r = engine.step(BUDGET).unwrap();
                differential += r.differential_updates;
                relit[j] += r.relit_lights;
                from_terms[j] += r.terms_applied;
                if j == 0 {
                    carried += r.records_carried;
                }
                if j == 0 && (k == 0 || k == 3) {
                    relit_by_moves += r.relit_lights;
                }
                if r.converged {
                    break;
                }
            }
            assert!(engine.converged());
        }
        let fresh = fresh_bake(&engines[0], settings());
        for (j, engine) in engines.iter().enumerate() {
            assert_eq!(
                differing(engine, &fresh),
                0,
                "after edit {k} the lightmap of engine {j} differs from a fresh bake"
            );
        }
    }
    assert!(differential > 0, "no node was moved differentially");
    // The intensity edit re-powers lights of unchanged shape, without evaluating them
    // where their terms are recorded.
    assert!(relit[0] > 0 && relit[1] > 0, "no light was re-powered");
    // A desk move re-routes paths over surfaces it leaves as they were: lights of those
    // surfaces keep their shape, are re-powered from their terms under the old geometry and
    // moved to the new one by differential.
    assert!(relit_by_moves > 0, "the desk moves re-powered nothing");
    // Lights moved by differential keep a record, carried through it: the intensity edit
    // after the first move re-powers them from it.
    assert!(carried > 0, "no record was carried through a differential");
    assert!(
        from_terms[0] > from_terms[1] && from_terms[1] > 0,
        "terms applied: {from_terms:?} (all recorded, some recorded)"
    );
}

/// Two closed rooms 6 m apart, each a box seen from inside with a ceiling light and a
/// crate on 2 cm feet (a face lying exactly in the floor's plane, facing into it, is a
/// knife's edge no culling can prove dark: the kernel gets its zero from a rounding of 5 nm).
fn two_closed_rooms() -> Scene {
    let mut b = SceneBuilder::default();
    let white = b.material(Material::diffuse("white", Vec3::splat(0.7)));
    let wood = b.material(Material::diffuse("wood", Vec3::new(0.6, 0.4, 0.2)));
    let room = b.mesh(box_mesh("room", Vec3::new(4.0, 3.0, 4.0), true));
    let crate_mesh = b.mesh(box_mesh("crate", Vec3::new(0.8, 0.6, 0.8), false));
    for (k, x) in [(0, -5.0f32), (1, 5.0)] {
        b.object(
            format!("room_{k}"),
            room,
            Affine3A::from_translation(Vec3::new(x, 1.5, 0.0)),
            vec![white],
        );
        b.object(
            format!("crate_{k}"),
            crate_mesh,
            Affine3A::from_translation(Vec3::new(x + 0.7, 0.32, 0.4)),
            vec![wood],
        );
        b.light(Light {
            range: None,
            name: format!("light_{k}"),
            position: Vec3::new(x, 2.7, 0.0),
            rotation: Quat::IDENTITY,
            aperture: Aperture::Point,
            profile: EmissionProfile::Isotropic,
            intensity: Intensity::Candela(100.0),
            color: Vec3::ONE,
        });
    }
    b.finish()
}

#[test]
fn an_edit_in_a_closed_room_evaluates_no_texel_of_the_other() {
    let scene = two_closed_rooms();
    let mut s = settings();
    s.atlas.texels_per_metre = 4.0;
    // A budget above the octree's leaf count: the cut is every leaf, so no balancing
    // decision couples the rooms and the edit's work can only be where its light is.
    s.clusters.budget = 100_000;
    let (mut engine, _, _) = bake(scene.clone(), s.clone());
    let before = engine.evaluations_by_object().to_vec();
    let at = |name: &str| object_named(&scene, name);
    let crate_0 = at("crate_0");
    let count = |e: &Engine, id: ObjectId| {
        e.evaluations_by_object()
            .get(id.0 as usize)
            .copied()
            .unwrap_or(0)
            - before.get(id.0 as usize).copied().unwrap_or(0)
    };
    engine
        .apply(&move_to(crate_0, Vec3::new(-5.9, 0.32, -0.8)))
        .unwrap();
    let mut refreshed = 0;
    for _ in 0..10_000 {
        let r = engine.step(BUDGET).unwrap();
        refreshed += r.direct_stats_refreshed;
        if r.converged {
            break;
        }
    }
    assert!(engine.converged());
    // Only the first room's light has paths the crate changed: its statistics alone are
    // recomputed.
    assert_eq!(
        refreshed, 1,
        "direct statistics refreshed for {refreshed} emitters"
    );
    for name in ["room_1", "crate_1"] {
        assert_eq!(
            count(&engine, at(name)),
            0,
            "{name} (the other room) was evaluated"
        );
    }
    for name in ["room_0", "crate_0"] {
        assert!(count(&engine, at(name)) > 0, "{name} was not re-evaluated");
    }
    let fresh = fresh_bake(&engine, s);
    assert_eq!(differing(&engine, &fresh), 0);
}

#[test]
fn a_removed_object_leaves_the_records_of_the_lights_that_lit_it() {
    // The tall box of the cornell demo removed: its charts are freed at the edit, and every
    // light that lit it keeps its record on the texels that stay. The updates that move the
    // lights to the new geometry read them, as after any other geometry edit, instead of
    // evaluating the lights again.
    let scene = demo::cornell();
    let tall = object_named(&scene, "tall_box");
    let remove = Edit::RemoveObject {
        object: tall.into(),
    };
    let mut evaluated = [0u64; 2];
    let mut engines = Vec::new();
    for (k, cache_mib) in [(0, settings().accumulate.contribution_cache_mib), (1, 0)] {
        let mut s = settings();
        s.accumulate.contribution_cache_mib = cache_mib;
        let (mut engine, _, _) = bake(scene.clone(), s);
        engine.apply(&remove).unwrap();
        for _ in 0..10_000 {
            let r = engine.step(BUDGET).unwrap();
            evaluated[k] += r.texel_light_evaluations;
            if r.converged {
                break;
            }
        }
        assert!(engine.converged());
        engines.push(engine);
    }
    let [recorded, unrecorded] = evaluated;
    println!("tall box removed: {recorded} pairs evaluated with records, {unrecorded} without");
    assert!(
        recorded * 2 < unrecorded,
        "with records {recorded} pairs evaluated, without {unrecorded}"
    );
    let fresh = fresh_bake(&engines[0], settings());
    for (k, engine) in engines.iter().enumerate() {
        assert_eq!(
            differing(engine, &fresh),
            0,
            "engine {k} differs from a fresh bake"
        );
    }
}
