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
