//! Edits: validation names the bad field and leaves the state untouched; accepted edits make
//! a new epoch that shares every part the edit did not touch.

use kiln::scene::{demo, Edit, EditError, LightChange, LightId, MaterialId, ObjectId, Transform};
use serde_json::json;
use std::sync::Arc;

fn reject(scene: &mut kiln::scene::Scene, json: &str) -> EditError {
    let before = scene.current().clone();
    let edit: Edit = serde_json::from_str(json).expect("parses");
    let e = scene.apply(&edit).unwrap_err();
    assert!(
        Arc::ptr_eq(&before, scene.current()),
        "rejected edit changed the scene"
    );
    e
}

#[test]
fn bad_values_are_rejected_with_the_field_named() {
    let mut scene = demo::cornell();
    let cases = [
        (
            r#"{"edit":"move_object","object":99,"transform":{"translation":[0,0,0]}}"#,
            "object",
        ),
        (
            r#"{"edit":"move_object","object":0,"transform":{"translation":[0,1e39,0]}}"#,
            "transform.translation.y",
        ),
        (
            r#"{"edit":"move_object","object":0,"transform":{"translation":[0,0,0],"rotation":[0,0,0,2]}}"#,
            "transform.rotation",
        ),
        (
            r#"{"edit":"move_object","object":0,"transform":{"translation":[0,0,0],"scale":[1,0,1]}}"#,
            "transform.scale",
        ),
        (
            r#"{"edit":"change_material","material":0,"change":{"albedo":[0.5,1.5,0.5]}}"#,
            "change.albedo.y",
        ),
        (
            r#"{"edit":"modify_light","light":0,"change":{"intensity":{"lumens":-1}}}"#,
            "change.intensity",
        ),
        (
            r#"{"edit":"modify_light","light":0,"change":{"intensity":{"lux":10}}}"#,
            "change.intensity",
        ),
        (r#"{"edit":"modify_light","light":7,"change":{}}"#, "light"),
        (
            r#"{"edit":"modify_light","light":0,"change":{"profile":{"kind":"spot","inner_cone":1.0,"outer_cone":0.5}}}"#,
            "change.profile.inner_cone",
        ),
        (
            r#"{"edit":"add_mesh","name":"m","positions":[[0,0,0],[1,0,0],[0,1,0]],"indices":[0,1,3]}"#,
            "indices[2]",
        ),
        (
            r#"{"edit":"add_mesh","name":"m","positions":[[0,0,0]],"indices":[0,0]}"#,
            "indices",
        ),
        (
            r#"{"edit":"add_object","name":"o","mesh":0,"transform":{"translation":[0,0,0]},"materials":[42]}"#,
            "materials[0]",
        ),
        (
            r#"{"edit":"set_object_material","object":0,"slot":3,"material":0}"#,
            "slot",
        ),
    ];
    for (json, field) in cases {
        let e = reject(&mut scene, json);
        assert_eq!(e.field, field, "{json}: {e}");
        assert!(!e.message.is_empty());
    }
    assert_eq!(scene.current().epoch.0, 0);
}

#[test]
fn malformed_json_is_a_parse_error() {
    for bad in [
        r#"{"edit":"move_object","object":0}"#,
        r#"{"edit":"teleport"}"#,
        r#"{"edit":"remove_light","light":0,"extra":1}"#,
        "[1,2",
        r#"{"edit":"remove_light","light":-1}"#,
    ] {
        assert!(serde_json::from_str::<Edit>(bad).is_err(), "{bad}");
    }
}

#[test]
fn accepted_edits_make_epochs_that_share_untouched_parts() {
    let mut scene = demo::cornell();
    let e0 = scene.current().clone();
    let e1 = scene
        .apply(&Edit::MoveObject {
            object: ObjectId(5).into(),
            transform: Transform {
                translation: [0.1, 0.6, 0.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [1.0; 3],
            },
        })
        .unwrap();
    assert_eq!(e1.epoch.0, 1);
    assert!(
        Arc::ptr_eq(&e0.lights, &e1.lights)
            && Arc::ptr_eq(&e0.meshes, &e1.meshes)
            && Arc::ptr_eq(&e0.materials, &e1.materials)
    );
    assert!(!Arc::ptr_eq(&e0.objects, &e1.objects));
    // Untouched objects are the same allocations in both epochs.
    assert!(Arc::ptr_eq(
        &e0.objects[&ObjectId(0)],
        &e1.objects[&ObjectId(0)]
    ));
    // The old epoch still describes the old placement.
    assert_ne!(
        e0.objects[&ObjectId(5)].transform,
        e1.objects[&ObjectId(5)].transform
    );

    let change = LightChange {
        intensity: Some(kiln::scene::Intensity::Lumens(6000.0)),
        ..LightChange::default()
    };
    assert!(change.is_intensity_only());
    let e2 = scene
        .apply(&Edit::ModifyLight {
            light: LightId(0).into(),
            change,
        })
        .unwrap();
    assert!((e2.lights[&LightId(0)].luminous_flux().unwrap() - 6000.0).abs() < 1e-6);
    assert!(Arc::ptr_eq(&e1.objects, &e2.objects));

    let e3 = scene
        .apply(&Edit::RemoveObject {
            object: ObjectId(6).into(),
        })
        .unwrap();
    assert_eq!(e3.objects.len(), e2.objects.len() - 1);
    let e4 = scene
        .apply(
            &serde_json::from_str(
                r#"{"edit":"change_material","material":1,"change":{"albedo":[0.2,0.1,0.1]}}"#,
            )
            .unwrap(),
        )
        .unwrap();
    assert_eq!(e4.materials[&MaterialId(1)].albedo.x, 0.2);
    assert_eq!(
        e0.materials[&MaterialId(1)].albedo.x,
        0.63,
        "epoch 0 keeps its material"
    );
}

#[test]
fn added_meshes_objects_and_lights_get_fresh_ids() {
    let mut scene = demo::cornell();
    let n_obj = scene.current().objects.len();
    let s = scene.apply(&serde_json::from_str(r#"{"edit":"add_mesh","name":"tri","positions":[[0,0,0],[1,0,0],[0,1,0]],"indices":[0,1,2]}"#).unwrap()).unwrap();
    let mesh = *s.meshes.keys().last().unwrap();
    let add = format!(
        r#"{{"edit":"add_object","name":"t","mesh":{},"transform":{{"translation":[0,1,0]}},"materials":[0]}}"#,
        mesh.0
    );
    let s = scene.apply(&serde_json::from_str(&add).unwrap()).unwrap();
    assert_eq!(s.objects.len(), n_obj + 1);
    let light = r#"{"edit":"add_light","light":{"name":"disk","position":[0,1.5,0],"rotation":[0,0,0,1],"aperture":{"shape":"disk","radius":0.2},"profile":{"kind":"lambertian"},"intensity":{"lumens":500},"color":[1,1,1]}}"#;
    let s = scene.apply(&serde_json::from_str(light).unwrap()).unwrap();
    assert_eq!(s.lights.len(), 2);
    assert!(s.lights.contains_key(&LightId(1)));
}

/// Long random edit sessions: every edit is either applied (a new epoch) or rejected with
/// the state untouched, never a panic; ids that edits refer to may or may not exist.
#[test]
fn random_edit_sessions_keep_the_state_consistent() {
    use proptest::prelude::*;
    let float = prop_oneof![
        -3.0f64..3.0,
        Just(f64::MAX),
        Just(-1e300),
        Just(0.0),
        1e-6f64..1e-3
    ];
    let id = 0u32..12;
    let edit = (0u8..9, id.clone(), id, prop::collection::vec(float, 16)).prop_map(|(kind, a, b, f)| {
        let v3 = |i: usize| json!([f[i], f[i + 1], f[i + 2]]);
        let t = json!({"translation": v3(0), "rotation": [0, 0, 0, 1], "scale": [1.0 + f[3].abs(), 1, 1]});
        match kind {
            0 => json!({"edit": "move_object", "object": a, "transform": t}),
            1 => json!({"edit": "remove_object", "object": a}),
            2 => json!({"edit": "change_material", "material": a, "change": {"albedo": [f[4].abs().min(1.0), 0.5, f[5]]}}),
            3 => json!({"edit": "modify_light", "light": a, "change": {"intensity": {"lumens": f[6]}, "color": v3(7)}}),
            4 => json!({"edit": "modify_light", "light": a, "change": {"aperture": {"shape": "disk", "radius": f[10]}, "position": v3(11)}}),
            5 => json!({"edit": "remove_light", "light": a}),
            6 => json!({"edit": "add_object", "name": "x", "mesh": a, "transform": t, "materials": [b]}),
            7 => json!({"edit": "set_object_material", "object": a, "slot": b % 3, "material": b}),
            _ => json!({"edit": "add_light", "light": {"name": "p", "position": v3(12), "rotation": [0, 0, 0, 1], "aperture": {"shape": "point"}, "profile": {"kind": "spot", "inner_cone": f[13].abs(), "outer_cone": f[14].abs()}, "intensity": {"candela": f[15]}, "color": [1, 1, 1]}}),
        }
    });
    let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
        cases: 64,
        ..Default::default()
    });
    runner
        .run(&prop::collection::vec(edit, 1..200), |edits| {
            let mut scene = demo::cornell();
            for e in edits {
                let Ok(edit) = serde_json::from_value::<Edit>(e) else {
                    continue;
                };
                let before = scene.current().clone();
                match scene.apply(&edit) {
                    Ok(after) => prop_assert_eq!(after.epoch.0, before.epoch.0 + 1),
                    Err(err) => {
                        prop_assert!(Arc::ptr_eq(&before, scene.current()));
                        prop_assert!(!err.field.is_empty());
                    }
                }
                let s = scene.current();
                // Every object refers to a mesh and materials that exist, every light is finite.
                for o in s.objects.values() {
                    prop_assert!(s.meshes.contains_key(&o.mesh));
                    prop_assert!(o.materials.iter().all(|m| s.materials.contains_key(m)));
                    prop_assert!(o.transform.is_finite());
                }
                for l in s.lights.values() {
                    prop_assert!(
                        l.position.is_finite()
                            && l.intensity.value().is_finite()
                            && l.luminous_flux().is_none_or(f64::is_finite)
                    );
                }
            }
            Ok(())
        })
        .unwrap();
}

/// A light's KHR_lights_punctual range: set with the light or later, taken away with
/// `"none"`, refused where it is not a positive number or the light is not a point or
/// sphere, and written back to the journal as it was given.
#[test]
fn light_ranges_are_set_changed_and_taken_away() {
    let mut scene = demo::cornell();
    let lamp = r#"{"edit":"add_light","light":{"name":"lamp","position":[0.0,1.2,0.0],"rotation":[0,0,0,1],"aperture":{"shape":"point"},"profile":{"kind":"isotropic"},"intensity":{"candela":40.0},"color":[1.0,1.0,1.0],"range":3.0}}"#;
    let state = scene.apply(&serde_json::from_str(lamp).unwrap()).unwrap();
    let (&id, light) = state.lights.iter().find(|(_, l)| l.name == "lamp").unwrap();
    assert_eq!(light.range, Some(3.0));
    let range = |scene: &kiln::scene::Scene| scene.current().lights[&id].range;
    let modify = |change: &str| -> Edit {
        serde_json::from_str(&format!(
            r#"{{"edit":"modify_light","light":{},"change":{change}}}"#,
            id.0
        ))
        .unwrap()
    };
    scene.apply(&modify(r#"{"range":5.5}"#)).unwrap();
    assert_eq!(range(&scene), Some(5.5));
    let clear = modify(r#"{"range":"none"}"#);
    // The journal writes the edit as it was given.
    let line = serde_json::to_string(&clear).unwrap();
    assert!(line.contains(r#""range":"none""#), "{line}");
    assert_eq!(serde_json::from_str::<Edit>(&line).unwrap(), clear);
    scene.apply(&clear).unwrap();
    assert_eq!(range(&scene), None);
    // Other changes leave it as it is.
    scene.apply(&modify(r#"{"range":2.0}"#)).unwrap();
    scene
        .apply(&modify(r#"{"intensity":{"candela":10.0}}"#))
        .unwrap();
    assert_eq!(range(&scene), Some(2.0));
    for (change, field) in [
        (r#"{"range":-2.0}"#, "change.range"),
        (r#"{"range":0}"#, "change.range"),
    ] {
        let e = reject(
            &mut scene,
            &format!(
                r#"{{"edit":"modify_light","light":{},"change":{change}}}"#,
                id.0
            ),
        );
        assert!(format!("{e}").contains(field), "{change}: {e}");
    }
    // The Cornell box's ceiling panel is a rectangle: a range means nothing there.
    let e = reject(
        &mut scene,
        r#"{"edit":"modify_light","light":0,"change":{"range":2.0}}"#,
    );
    assert!(format!("{e}").contains("change.range"), "{e}");
    assert!(
        serde_json::from_str::<Edit>(
            r#"{"edit":"modify_light","light":0,"change":{"range":"far"}}"#
        )
        .is_err(),
        "a word other than none parses"
    );
    let _: LightChange = serde_json::from_str(r#"{"range":null}"#).unwrap();
}

/// Objects, lights and materials may be named instead of numbered: a name resolves to the
/// one thing it names in the state the edit applies to; an unknown name is an unknown id, a
/// name several things share is refused with their ids; a name and its id give the same
/// epoch, bit for bit.
#[test]
fn edits_address_by_name() {
    let mut by_name = demo::cornell();
    let mut by_id = demo::cornell();
    let pairs = [
        (
            r#"{"edit":"move_object","object":"short_box","transform":{"translation":[0.1,0.3,0.2]}}"#,
            r#"{"edit":"move_object","object":6,"transform":{"translation":[0.1,0.3,0.2]}}"#,
        ),
        (
            r#"{"edit":"modify_light","light":"ceiling_light","change":{"intensity":{"lumens":1500}}}"#,
            r#"{"edit":"modify_light","light":0,"change":{"intensity":{"lumens":1500}}}"#,
        ),
    ];
    for (named, numbered) in pairs {
        let a: Edit = serde_json::from_str(named).unwrap();
        let b: Edit = serde_json::from_str(numbered).unwrap();
        by_name.apply(&a).unwrap();
        by_id.apply(&b).unwrap();
    }
    let (a, b) = (by_name.current(), by_id.current());
    assert_eq!(
        a.objects[&ObjectId(6)].transform,
        b.objects[&ObjectId(6)].transform
    );
    assert_eq!(
        a.lights[&LightId(0)].intensity,
        b.lights[&LightId(0)].intensity
    );
    // A material by name: the one the short box uses.
    let material = a.objects[&ObjectId(6)].materials[0];
    let name = a.materials[&material].name.clone();
    let e: Edit = serde_json::from_value(json!({"edit": "change_material", "material": name,
        "change": {"albedo": [0.2, 0.2, 0.2]}}))
    .unwrap();
    by_name.apply(&e).unwrap();
    assert_eq!(
        by_name.current().materials[&material].albedo,
        glam::Vec3::splat(0.2)
    );

    let e = reject(
        &mut by_name,
        r#"{"edit":"remove_object","object":"no_such_box"}"#,
    );
    assert!(e.unknown_id && e.field == "object", "{e}");
    assert!(e.message.contains("no_such_box"), "{e}");
    // Two objects with one name: neither is guessed.
    let twin: Edit = serde_json::from_value(json!({"edit": "add_object", "name": "short_box",
        "mesh": 6, "transform": {"translation": [0.5, 0.0, -0.5]}, "materials": [material.0]}))
    .unwrap();
    by_name.apply(&twin).unwrap();
    let e = reject(
        &mut by_name,
        r#"{"edit":"remove_object","object":"short_box"}"#,
    );
    assert!(!e.unknown_id && e.field == "object", "{e}");
    assert!(
        e.message.contains("2 objects are named 'short_box'") && e.message.contains("6, 7"),
        "{e}"
    );
    // A mesh and materials by name in one added object.
    let mesh_name = by_name.current().meshes[&kiln::scene::MeshId(5)]
        .name
        .clone();
    let add: Edit = serde_json::from_value(json!({"edit": "add_object", "name": "third",
        "mesh": mesh_name, "transform": {"translation": [0.0, 0.0, 0.0]}, "materials": [name]}))
    .unwrap();
    by_name.apply(&add).unwrap();
    let third = by_name
        .current()
        .objects
        .values()
        .find(|o| o.name == "third")
        .unwrap();
    assert_eq!(third.mesh, kiln::scene::MeshId(5));
    assert_eq!(third.materials, vec![material]);
}
