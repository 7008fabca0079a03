//! glTF import on Blender-exported files (copied into tests/data) and on broken files
//! written with gltf-json; export round trips; `kiln inspect --json` on real files.

mod common;

use glam::Vec3;
use kiln::scene::gltf_import::{load_path, load_slice, ImportError};
use kiln::scene::{demo, gltf_export, Aperture, EmissionProfile, Intensity, Light};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

#[test]
fn blender_cornell_point() {
    let imported = load_path(&data("cornell_point.glb")).unwrap();
    let s = imported.scene.current();
    assert_eq!(s.triangle_count(), 36);
    assert_eq!(s.lights.len(), 1);
    let light = s.lights.values().next().unwrap();
    assert!(matches!(light.aperture, Aperture::Point));
    assert!(matches!(light.profile, EmissionProfile::Isotropic));
    assert!(matches!(light.intensity, Intensity::Candela(cd) if (cd - 3261.08).abs() < 0.01));
    // The walls are three primitives of one mesh: one object, three material slots.
    let room = s
        .objects
        .values()
        .find(|o| o.materials.len() == 3)
        .expect("room object with 3 slots");
    assert!(
        s.meshes[&room.mesh].lightmap_uvs.is_some(),
        "TEXCOORD_1 kept"
    );
    // Non-uniform node scale is part of the tall box's transform.
    let scales: Vec<_> = s
        .objects
        .values()
        .map(|o| o.transform.to_scale_rotation_translation().0)
        .collect();
    assert!(
        scales
            .iter()
            .any(|sc| (sc.x - sc.y).abs() > 1e-3 || (sc.y - sc.z).abs() > 1e-3),
        "{scales:?}"
    );
    let b = s.bounds();
    assert!((b.max.x - b.min.x - 2.4).abs() < 1e-3 && (b.max.y - b.min.y - 2.2).abs() < 1e-3);
}

#[test]
fn blender_room_spots() {
    let imported = load_path(&data("room_spots.glb")).unwrap();
    let s = imported.scene.current();
    assert_eq!(s.triangle_count(), 5042);
    let mut cd: Vec<f32> = s
        .lights
        .values()
        .map(|l| match (&l.profile, l.intensity) {
            (
                EmissionProfile::Spot {
                    inner_cone,
                    outer_cone,
                },
                Intensity::Candela(cd),
            ) => {
                assert!(inner_cone < outer_cone);
                cd
            }
            other => panic!("expected spot lights, got {other:?}"),
        })
        .collect();
    cd.sort_by(f32::total_cmp);
    assert_eq!(cd.len(), 3);
    for (got, want) in cd.iter().zip([1087.0, 1902.0, 2718.0]) {
        assert!((got - want).abs() / want < 1e-3, "{got} vs {want}");
    }
    // The emissive ceiling panel: emissiveFactor 1 × strength 10 = 10 nits, one-sided.
    let panel = s.emissive_surfaces();
    assert_eq!(panel.len(), 1);
    let m = s.materials.values().find(|m| m.is_emissive()).unwrap();
    assert!((m.emission.max_element() - 10.0).abs() < 1e-4 && !m.double_sided);
    assert!(
        s.meshes.values().all(|m| m.lightmap_uvs.is_none()),
        "TEXCOORD_0 only"
    );
}

#[test]
fn blender_courtyard_sun() {
    let s = load_path(&data("courtyard_sun.glb")).unwrap().scene;
    let s = s.current();
    assert_eq!(s.triangle_count(), 350);
    let sun = s
        .lights
        .values()
        .find(|l| matches!(l.aperture, Aperture::Directional { .. }))
        .unwrap();
    assert!(matches!(sun.intensity, Intensity::Lux(lx) if (lx - 2732.0).abs() < 1.0));
    assert!(sun.direction().y < 0.0, "the sun shines downwards");
}

#[test]
fn inspect_json_on_real_files() {
    for f in ["cornell_point.glb", "room_spots.glb", "courtyard_sun.glb"] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
            .args(["inspect", "--json", "--texel-density", "8"])
            .arg(data(f))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(v["atlas"]["used_texels"].as_u64().unwrap() > 0);
        assert!(v["atlas"]["charts"].as_u64().unwrap() >= 1);
        for l in v["lights"].as_array().unwrap() {
            let lux = matches!(l["intensity"], Value::Object(ref m) if m.contains_key("lux"));
            assert!(lux || l["luminous_flux_lm"].as_f64().unwrap() > 0.0, "{l}");
        }
    }
    // cornell_point's point light: Φ = 4π · 3261.08 cd.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .args(["inspect", "--json", "--texel-density", "8"])
        .arg(data("cornell_point.glb"))
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let lm = v["lights"][0]["luminous_flux_lm"].as_f64().unwrap();
    assert!(
        (lm - 4.0 * std::f64::consts::PI * 3261.08).abs() < 1.0,
        "{lm}"
    );
}

/// A one-triangle document with its buffer embedded as a GLB chunk, written via gltf-json.
fn glb(doc: Value, bin: &[u8]) -> Vec<u8> {
    let root: gltf::json::Root =
        serde_json::from_value(doc).expect("gltf-json accepts the document");
    let json = root.to_vec().unwrap();
    let mut bin = bin.to_vec();
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    gltf::binary::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: 0,
        },
        json: json.into(),
        bin: Some(bin.into()),
    }
    .to_vec()
    .unwrap()
}

fn triangle_doc(mode: u32, index_count: usize, buffer_len: usize) -> Value {
    json!({
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": mode}]}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0,0,0], "max": [1,1,0]},
            {"bufferView": 1, "componentType": 5125, "count": index_count, "type": "SCALAR"}
        ],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 12}],
        "buffers": [{"byteLength": buffer_len}]
    })
}

fn triangle_bin(indices: [u32; 3]) -> Vec<u8> {
    let p: [f32; 9] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let mut b = bytemuck::cast_slice(&p).to_vec();
    b.extend_from_slice(bytemuck::cast_slice(&indices));
    b
}

#[test]
fn well_formed_triangle_loads() {
    let s = load_slice(&glb(triangle_doc(4, 3, 48), &triangle_bin([0, 1, 2])), None).unwrap();
    assert_eq!(s.scene.current().triangle_count(), 1);
}

#[test]
fn out_of_range_index_is_an_error() {
    let e = load_slice(&glb(triangle_doc(4, 3, 48), &triangle_bin([0, 1, 7])), None)
        .err()
        .unwrap();
    assert!(e.to_string().contains("index 7 is out of range"), "{e}");
}

/// gltf-json's validator indexes the accessor list with the POSITION reference unchecked;
/// kiln checks references first (found by `corrupted_glb_never_panics`).
#[test]
fn dangling_accessor_reference_is_an_error() {
    let mut doc = triangle_doc(4, 3, 48);
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = json!(5);
    let text = serde_json::to_vec(&doc).unwrap();
    let e = load_slice(&text, None).err().unwrap();
    assert!(e.to_string().contains("accessor 5"), "{e}");
}

#[test]
fn non_triangle_primitive_is_a_warning() {
    let s = load_slice(&glb(triangle_doc(1, 3, 48), &triangle_bin([0, 1, 2])), None).unwrap();
    assert_eq!(s.scene.current().triangle_count(), 0);
    assert!(
        s.warnings.iter().any(|w| w.contains("not triangles")),
        "{:?}",
        s.warnings
    );
}

#[test]
fn absurd_accessor_count_is_an_error() {
    let e = load_slice(
        &glb(triangle_doc(4, 3_000_000_000, 48), &triangle_bin([0, 1, 2])),
        None,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("needs"), "{e}");
}

#[test]
fn truncated_buffer_is_an_error() {
    // The document declares 48 bytes but the GLB chunk holds 24.
    let bytes = glb(triangle_doc(4, 3, 48), &triangle_bin([0, 1, 2])[..24]);
    let e = load_slice(&bytes, None).err().unwrap();
    assert!(
        matches!(e, ImportError::Gltf(_) | ImportError::Content(_)),
        "{e}"
    );
}

#[test]
fn missing_external_buffer_is_an_error() {
    let mut doc = triangle_doc(4, 3, 48);
    doc["buffers"][0]["uri"] = json!("missing.bin");
    let text = serde_json::to_vec(&doc).unwrap();
    let dir = std::env::temp_dir();
    let e = load_slice(&text, Some(&dir)).err().unwrap();
    assert!(
        e.to_string().contains("missing.bin")
            || e.to_string().to_lowercase().contains("no such file"),
        "{e}"
    );
}

#[test]
fn traversal_uri_is_refused() {
    let mut doc = triangle_doc(4, 3, 48);
    doc["buffers"][0]["uri"] = json!("../../etc/passwd");
    let e = load_slice(&serde_json::to_vec(&doc).unwrap(), Some(Path::new("/tmp")))
        .err()
        .unwrap();
    assert!(e.to_string().contains("leaves the asset's folder"), "{e}");
}

#[test]
fn garbage_is_an_error_not_a_panic() {
    for bytes in [
        &b"glTF\x02\x00\x00\x00garbage"[..],
        b"{not json",
        b"",
        b"{\"asset\":{\"version\":\"2.0\"},\"nodes\":[{\"mesh\":5}]}",
    ] {
        assert!(load_slice(bytes, None).is_err());
    }
}

#[test]
fn area_lights_and_ies_from_extras_and_extensions() {
    let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 -1 1 2 1 1 2 0 0 0\n1 1 10\n0 180\n0\n80 80\n";
    let mut bin = triangle_bin([0, 1, 2]);
    let ies_offset = bin.len();
    bin.extend_from_slice(ies.as_bytes());
    let mut doc = triangle_doc(4, 3, bin.len().div_ceil(4) * 4);
    doc["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(json!({"buffer": 0, "byteOffset": ies_offset, "byteLength": ies.len()}));
    doc["extensionsUsed"] = json!(["EXT_lights_ies"]);
    doc["extensionsRequired"] = json!(["EXT_lights_ies"]);
    doc["extensions"] = json!({"EXT_lights_ies": {"lights": [{"bufferView": 2, "mimeType": "application/x-ies-lm-63"}]}});
    let nodes = doc["nodes"].as_array_mut().unwrap();
    nodes.push(json!({"name": "panel", "translation": [0, 2, 0], "extras": {"kiln_area_light": {"shape": "rectangle", "width": 1.0, "height": 0.5, "lumens": 1200.0}}}));
    nodes.push(json!({"name": "downlight", "translation": [1, 2, 0], "extensions": {"EXT_lights_ies": {"light": 0, "multiplier": 2.0}}}));
    nodes.push(
        json!({"name": "bad", "extras": {"kiln_area_light": {"shape": "hexagon", "lumens": 1.0}}}),
    );
    doc["scenes"][0]["nodes"] = json!([0, 1, 2, 3]);
    let s = load_slice(&glb(doc, &bin), None).unwrap();
    let st = s.scene.current();
    assert_eq!(st.lights.len(), 2, "{:?}", s.warnings);
    assert!(s.warnings.iter().any(|w| w.contains("hexagon")));
    let panel = st.lights.values().find(|l| l.name == "panel").unwrap();
    assert!((panel.luminous_flux().unwrap() - 1200.0).abs() < 1e-3);
    let down = st.lights.values().find(|l| l.name == "downlight").unwrap();
    // 80 cd isotropic table × multiplier 2: 4π·160 lm.
    assert!((down.luminous_flux().unwrap() - 4.0 * std::f64::consts::PI * 160.0).abs() < 1e-2);
}

#[test]
fn demo_scenes_round_trip_through_glb() {
    for name in ["cornell", "furnace", "warehouse"] {
        let scene = demo::build(name, if name == "warehouse" { Some(2.0) } else { None }).unwrap();
        let a = scene.current();
        let bytes = gltf_export::to_glb(a).unwrap();
        let back = load_slice(&bytes, None).unwrap();
        assert!(back.warnings.is_empty(), "{name}: {:?}", back.warnings);
        let b = back.scene.current();
        assert_eq!(a.triangle_count(), b.triangle_count(), "{name}");
        assert_eq!(a.objects.len(), b.objects.len(), "{name}");
        assert_eq!(a.lights.len(), b.lights.len(), "{name}");
        let flux = |s: &kiln::scene::SceneState| {
            s.lights
                .values()
                .filter_map(|l| l.luminous_flux())
                .sum::<f64>()
        };
        assert!(
            (flux(a) - flux(b)).abs() < 1e-3 * flux(a).max(1.0),
            "{name}"
        );
        // Shared meshes stay shared.
        assert_eq!(a.meshes.len(), b.meshes.len(), "{name}");
        let (ba, bb) = (a.bounds(), b.bounds());
        assert!(
            (ba.min - bb.min).abs().max_element() < 1e-4
                && (ba.max - bb.max).abs().max_element() < 1e-4
        );
    }
}

#[test]
fn scene_export_cli_writes_a_loadable_file() {
    let out = std::env::temp_dir().join(format!("kiln-export-{}.glb", std::process::id()));
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .args(["scene", "export", "--demo", "cornell"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success());
    let s = load_path(&out).unwrap();
    assert_eq!(
        s.scene.current().triangle_count(),
        demo::cornell().current().triangle_count()
    );
    std::fs::remove_file(out).ok();
}

/// Loads `bytes` and reports whether anything panicked on the way, including panics the
/// importer's own backstop catches (those would still be bugs to fix).
fn loads_without_panicking(bytes: &[u8]) -> bool {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static PANICS: AtomicUsize = AtomicUsize::new(0);
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            PANICS.fetch_add(1, Ordering::SeqCst);
            previous(info);
        }));
    });
    let before = PANICS.load(Ordering::SeqCst);
    let outcome = std::panic::catch_unwind(|| {
        load_slice(bytes, None).map(|s| s.scene.current().triangle_count())
    });
    outcome.is_ok() && PANICS.load(Ordering::SeqCst) == before
}

/// Corrupting bytes of a real GLB anywhere gives an error or a scene, never a panic.
#[test]
fn corrupted_glb_never_panics() {
    use proptest::prelude::*;
    let original = std::fs::read(data("cornell_point.glb")).unwrap();
    let mut runner = common::mutation_runner(300);
    let strategy = prop::collection::vec((0..original.len(), any::<u8>()), 1..8);
    runner
        .run(&strategy, |edits| {
            let mut bytes = original.clone();
            for (i, b) in edits {
                bytes[i] = b;
            }
            prop_assert!(loads_without_panicking(&bytes), "panicked");
            Ok(())
        })
        .unwrap();
}

/// Replacing numbers in a real file's JSON (indices, counts, offsets, strides) gives an
/// error or a scene, never a panic: this reaches the accessor and reader code that byte
/// corruption mostly stops short of.
#[test]
fn corrupted_json_numbers_never_panic() {
    use proptest::prelude::*;
    let original = std::fs::read(data("room_spots.glb")).unwrap();
    let glb_in = gltf::binary::Glb::from_slice(&original).unwrap();
    let doc: Value = serde_json::from_slice(&glb_in.json).unwrap();
    let bin = glb_in.bin.unwrap().into_owned();
    fn numbers(v: &Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        match v {
            Value::Number(_) => out.push(path.clone()),
            Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| {
                path.push(i.to_string());
                numbers(x, path, out);
                path.pop();
            }),
            Value::Object(o) => o.iter().for_each(|(k, x)| {
                path.push(k.clone());
                numbers(x, path, out);
                path.pop();
            }),
            _ => {}
        }
    }
    let mut paths = Vec::new();
    numbers(&doc, &mut Vec::new(), &mut paths);
    let mut runner = common::mutation_runner(200);
    let values = prop_oneof![
        0i64..64,
        Just(-1i64),
        Just(u32::MAX as i64),
        Just(i64::MAX),
        0i64..200_000
    ];
    runner
        .run(
            &prop::collection::vec((0..paths.len(), values), 1..4),
            |edits| {
                let mut d = doc.clone();
                for (p, v) in edits {
                    let mut slot = &mut d;
                    for key in &paths[p] {
                        slot = match slot {
                            Value::Array(a) => &mut a[key.parse::<usize>().unwrap()],
                            Value::Object(o) => o.get_mut(key).unwrap(),
                            _ => unreachable!(),
                        };
                    }
                    *slot = json!(v);
                }
                let mut bytes = Vec::new();
                let json = serde_json::to_vec(&d).unwrap();
                let glb = gltf::binary::Glb {
                    header: gltf::binary::Header {
                        magic: *b"glTF",
                        version: 2,
                        length: 0,
                    },
                    json: json.into(),
                    bin: Some(bin.clone().into()),
                };
                if glb.to_writer(&mut bytes).is_err() {
                    return Ok(());
                }
                prop_assert!(loads_without_panicking(&bytes), "panicked");
                Ok(())
            },
        )
        .unwrap();
}

/// Every GLB in the shared scene folder (when present, as on CI) loads and inspects: new
/// Blender exports dropped there are covered without a code change.
#[test]
fn every_shared_scene_inspects() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/scenes");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        eprintln!("../shared/scenes not present: skipped");
        return;
    };
    for entry in entries {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("glb") {
            continue;
        }
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
            .args(["inspect", "--json", "--texel-density", "4"])
            .arg(&path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(v["triangles"].as_u64().unwrap() > 0, "{}", path.display());
        assert!(
            v["atlas"]["used_texels"].as_u64().unwrap() > 0,
            "{}",
            path.display()
        );
    }
}

/// KHR_lights_punctual `range` is read (a bad one is a warning, and the light stays
/// unbounded), and every light kind that can have a range keeps it through export and
/// import: point and spot in KHR_lights_punctual, a sphere in kiln_area_light, an IES light
/// in the node's kiln_light_range.
#[test]
fn light_ranges_are_read_and_round_trip() {
    let bin = triangle_bin([0, 1, 2]);
    let mut doc = triangle_doc(4, 3, bin.len());
    doc["extensionsUsed"] = json!(["KHR_lights_punctual"]);
    doc["extensions"] = json!({"KHR_lights_punctual": {"lights": [
        {"type": "point", "intensity": 50.0, "range": 3.5},
        {"type": "spot", "intensity": 80.0, "range": 6.0, "spot": {"outerConeAngle": 0.6}},
        {"type": "point", "intensity": 20.0, "range": -1.0},
    ]}});
    let nodes = doc["nodes"].as_array_mut().unwrap();
    for (k, name) in ["bulb", "spot", "bad"].iter().enumerate() {
        nodes.push(json!({"name": name, "translation": [k as f32, 2, 0],
            "extensions": {"KHR_lights_punctual": {"light": k}}}));
    }
    nodes.push(
        json!({"name": "globe", "translation": [0, 1, 1], "extras": {"kiln_area_light":
        {"shape": "sphere", "radius": 0.1, "lumens": 500.0, "range": 2.5}}}),
    );
    doc["scenes"][0]["nodes"] = json!([0, 1, 2, 3, 4]);
    let s = load_slice(&glb(doc, &bin), None).unwrap();
    assert!(
        s.warnings.iter().any(|w| w.contains("range -1")),
        "{:?}",
        s.warnings
    );
    let mut state = s.scene.current().as_ref().clone();
    let range_of = |st: &kiln::scene::SceneState, name: &str| {
        st.lights.values().find(|l| l.name == name).unwrap().range
    };
    assert_eq!(range_of(&state, "bulb"), Some(3.5));
    assert_eq!(range_of(&state, "spot"), Some(6.0));
    assert_eq!(range_of(&state, "bad"), None);
    assert_eq!(range_of(&state, "globe"), Some(2.5));
    // An IES light with a range, added as a client would.
    let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 -1 1 2 1 1 2 0 0 0\n1 1 10\n0 180\n0\n80 80\n";
    let table = kiln::scene::photometry::PhotometricTable::parse_ies(ies).unwrap();
    let mut lights = (*state.lights).clone();
    lights.insert(
        kiln::scene::LightId(99),
        std::sync::Arc::new(Light {
            range: Some(4.25),
            name: "downlight".into(),
            position: Vec3::new(1.0, 2.5, 0.0),
            rotation: glam::Quat::IDENTITY,
            aperture: Aperture::Point,
            profile: EmissionProfile::Photometric(std::sync::Arc::new(table)),
            intensity: Intensity::Candela(80.0),
            color: Vec3::ONE,
        }),
    );
    state.lights = std::sync::Arc::new(lights);
    let back = load_slice(&gltf_export::to_glb(&state).unwrap(), None).unwrap();
    assert!(back.warnings.is_empty(), "{:?}", back.warnings);
    let b = back.scene.current();
    for name in ["bulb", "spot", "bad", "globe", "downlight"] {
        assert_eq!(range_of(b, name), range_of(&state, name), "{name}");
    }
}

/// A GLB whose header or chunk lengths lie (an upload cut short, a header of another
/// format after `glTF`) is an error naming the problem, never a panic: every cut of a
/// valid GLB, and every header length and JSON chunk length from 0 to past the file.
#[test]
fn glb_headers_that_lie_are_errors() {
    let bytes = glb(triangle_doc(4, 3, 48), &triangle_bin([0, 1, 2]));
    assert!(load_slice(&bytes, None).is_ok());
    for cut in 0..bytes.len() {
        assert!(load_slice(&bytes[..cut], None).is_err(), "cut at {cut}");
    }
    for length in (0..bytes.len() as u32 + 8).chain([u32::MAX]) {
        let mut b = bytes.clone();
        b[8..12].copy_from_slice(&length.to_le_bytes());
        let _ = load_slice(&b, None);
        b[8..12].copy_from_slice(&(bytes.len() as u32).to_le_bytes());
        b[12..16].copy_from_slice(&length.to_le_bytes());
        let _ = load_slice(&b, None);
    }
    let mut b = bytes.clone();
    b[4] = 1;
    let e = load_slice(&b, None).err().unwrap();
    assert!(e.to_string().contains("version 1"), "{e}");
    let e = load_slice(b"glTF\x02\x00\x00\x00\x05\x00\x00\x00", None)
        .err()
        .unwrap();
    assert!(e.to_string().contains("header says 5 bytes"), "{e}");
}
