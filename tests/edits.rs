//! Edits: validation names the bad field and leaves the state untouched; accepted edits make
//! a new epoch that shares every part the edit did not touch.

use kiln::scene::{demo, Edit, EditError, LightChange, LightId, MaterialId, ObjectId, Transform};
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
            object: ObjectId(5),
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
            light: LightId(0),
            change,
        })
        .unwrap();
    assert!((e2.lights[&LightId(0)].luminous_flux().unwrap() - 6000.0).abs() < 1e-6);
    assert!(Arc::ptr_eq(&e1.objects, &e2.objects));

    let e3 = scene
        .apply(&Edit::RemoveObject {
            object: ObjectId(6),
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
