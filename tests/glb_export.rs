//! The lit GLB (`kiln bake --glb`, `/scene.glb`): the Khronos glTF-Validator finds no error
//! in it, and it round-trips — kiln reads its lightmap UVs back as the meshes' TEXCOORD_1.
//!
//! Needs Node and the npm package `gltf-validator` (`scripts/test.sh` installs it into
//! `target/node`); without them the validation says so and passes, except under CI (`CI`
//! set), where they must be there.

use kiln::accumulate::Backend;
use kiln::scene::demo;
use std::path::Path;
use std::process::Command;

fn lit_glb() -> Vec<u8> {
    lit_glb_of(demo::cornell())
}

fn blender_file() -> kiln::scene::Scene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/cornell_point.glb");
    kiln::scene::gltf_import::load_path(&path).unwrap().scene
}

/// A floor with a checker image texture, a cube and a point light, made by Blender's glTF
/// exporter (`tests/data/textured_floor.py` in `bpy`).
fn textured_file() -> kiln::scene::Scene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/textured_floor.glb");
    kiln::scene::gltf_import::load_path(&path).unwrap().scene
}

fn lit_glb_of(scene: kiln::scene::Scene) -> Vec<u8> {
    let mut s = kiln::settings::BakeSettings::default();
    s.atlas.texels_per_metre = 4.0;
    s.paths.paths = 2_000;
    s.clusters.budget = 48;
    let bake = kiln::bake::Bake::run(scene, s, Backend::Cpu, &mut |_, _, _| {}).unwrap();
    kiln::lightmap::glb::to_glb_with_lightmap(
        &bake.engine.current_epoch().state,
        bake.engine.atlas(),
        bake.engine.lightmap(),
    )
    .unwrap()
}

#[test]
fn the_khronos_validator_finds_no_error_in_the_lit_glb() {
    let modules = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/node/node_modules");
    let node = Command::new("node").arg("--version").output();
    if !modules.join("gltf-validator").exists() || node.is_err() {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have node and target/node/node_modules/gltf-validator (scripts/test.sh installs them)"
        );
        eprintln!(
            "skipped: no node or gltf-validator (npm install --prefix target/node gltf-validator)"
        );
        return;
    }
    for (name, glb) in [
        ("cornell", lit_glb()),
        ("blender", lit_glb_of(blender_file())),
        ("textured", lit_glb_of(textured_file())),
    ] {
        validate(&modules, name, &glb);
    }
}

fn validate(modules: &Path, name: &str, glb: &[u8]) {
    let file = std::env::temp_dir().join(format!("kiln-lit-{name}-{}.glb", std::process::id()));
    std::fs::write(&file, glb).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support/validate_gltf.js");
    let o = Command::new("node")
        .arg(script)
        .arg(modules)
        .arg(&file)
        .output()
        .unwrap();
    std::fs::remove_file(&file).unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let errors: Vec<_> = report["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["severity"] == 0)
        .collect();
    assert_eq!(report["numErrors"], 0, "{name}: {errors:#?}");
    // What it warns about is what it cannot know: the Radiance image of MOZ_texture_rgbe
    // (its MIME type and format, /images/1, 3, …: every page's second image).
    for m in report["messages"].as_array().unwrap() {
        if m["severity"] == 1 {
            let pointer = m["pointer"].as_str().unwrap();
            let image: usize = pointer
                .strip_prefix("/images/")
                .and_then(|r| r.split('/').next())
                .and_then(|i| i.parse().ok())
                .unwrap_or_else(|| panic!("unexpected warning {m}"));
            assert_eq!(image % 2, 1, "unexpected warning {m}");
        }
    }
}

#[test]
fn the_lit_glb_reads_back_with_its_lightmap_uvs() {
    let imported = kiln::scene::gltf_import::load_slice(&lit_glb(), None).unwrap();
    let state = imported.scene.current();
    let lightmapped = state
        .objects
        .values()
        .filter(|o| state.meshes[&o.mesh].lightmap_uvs.is_some())
        .count();
    assert_eq!(lightmapped, demo::cornell().current().objects.len());
}

/// The asset's own TEXCOORD_0 survives the lit GLB: every object's triangle corners carry the
/// texture coordinates they had in the Blender-made file (the lightmap UVs go to TEXCOORD_1).
#[test]
fn the_lit_glb_keeps_the_assets_texture_coordinates() {
    let corners = |scene: &kiln::scene::Scene| {
        let state = scene.current().clone();
        let mut out: Vec<(String, Vec<[u32; 5]>)> = state
            .objects
            .values()
            .map(|o| {
                let mesh = &state.meshes[&o.mesh];
                let uv0 = mesh.texcoords.as_ref().expect("TEXCOORD_0 kept");
                let mut c: Vec<[u32; 5]> = mesh
                    .triangles
                    .iter()
                    .flatten()
                    .map(|&v| {
                        let (p, t) = (mesh.positions[v as usize], uv0[v as usize]);
                        [p.x, p.y, p.z, t.x, t.y].map(f32::to_bits)
                    })
                    .collect();
                c.sort_unstable();
                (o.name.clone(), c)
            })
            .collect();
        out.sort();
        out
    };
    let original = blender_file();
    let lit = kiln::scene::gltf_import::load_slice(&lit_glb_of(original.clone()), None)
        .unwrap()
        .scene;
    assert_eq!(corners(&lit), corners(&original));
}

/// The asset's base-colour texture survives the lit GLB: the same image bytes on TEXCOORD_0,
/// with a factor that times the texture's mean gives the albedo kiln baked with, and reads
/// back as the same material (albedo, texture) again.
#[test]
fn the_lit_glb_keeps_the_assets_base_colour_texture() {
    let original = textured_file();
    let state = original.current().clone();
    let checker = state
        .materials
        .values()
        .find(|m| m.name == "Checker")
        .unwrap()
        .clone();
    let texture = checker.base_color_texture.clone().expect("texture kept");
    assert_eq!(texture.mime_type, "image/png");
    assert!(texture.image.starts_with(b"\x89PNG"));
    // The checker's two colours in equal parts, decoded from sRGB (Blender's byte images
    // hold display values): squares of 0.8 and of (0.05, 0.2, 0.6).
    let linear = |c: f32| ((c + 0.055) / 1.055).powf(2.4);
    let want = [0.05, 0.2, 0.6].map(|c| (linear(0.8) + linear(c)) / 2.0);
    for (m, want) in texture.mean.to_array().iter().zip(want) {
        assert!((m - want).abs() < 0.01, "mean {}", texture.mean);
    }
    assert_eq!(checker.albedo, texture.mean, "baked as its mean");
    let glb = lit_glb_of(original.clone());
    let (doc, blob) = split_glb(&glb);
    let mat = doc["materials"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "Checker")
        .unwrap();
    let pbr = &mat["pbrMetallicRoughness"];
    assert_eq!(pbr["baseColorTexture"]["texCoord"], 0);
    let t = &doc["textures"][pbr["baseColorTexture"]["index"].as_u64().unwrap() as usize];
    let image = &doc["images"][t["source"].as_u64().unwrap() as usize];
    let view = &doc["bufferViews"][image["bufferView"].as_u64().unwrap() as usize];
    let (offset, length) = (
        view["byteOffset"].as_u64().unwrap_or(0) as usize,
        view["byteLength"].as_u64().unwrap() as usize,
    );
    assert_eq!(
        &blob[offset..offset + length],
        &texture.image[..],
        "the same bytes"
    );
    assert_eq!(image["mimeType"], "image/png");
    for c in 0..3 {
        let f = pbr["baseColorFactor"][c].as_f64().unwrap() as f32;
        assert!(
            (f * texture.mean[c] - checker.albedo[c]).abs() < 1e-5,
            "factor {f}"
        );
    }
    // The lightmap is still the lightmap: MOZ_lightmap names a page texture, not this one.
    assert_ne!(
        mat["extensions"]["MOZ_lightmap"]["index"],
        pbr["baseColorTexture"]["index"]
    );
    let back = kiln::scene::gltf_import::load_slice(&glb, None)
        .unwrap()
        .scene;
    let again = back
        .current()
        .materials
        .values()
        .find(|m| m.name == "Checker")
        .unwrap()
        .clone();
    assert_eq!(again.base_color_texture.as_deref(), Some(&*texture));
    assert!((again.albedo - checker.albedo).abs().max_element() < 1e-5);
}

/// A GLB's JSON and binary chunk.
fn split_glb(glb: &[u8]) -> (serde_json::Value, &[u8]) {
    let json_len = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
    let doc = serde_json::from_slice(&glb[20..20 + json_len]).unwrap();
    (doc, &glb[20 + json_len + 8..])
}
