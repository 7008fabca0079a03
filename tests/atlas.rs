//! Atlas properties: every texel has one owner, charts keep their padding, every triangle
//! of at least one texel of area gets a texel, asset UVs are honoured, and texels inside
//! geometry are marked invalid.

use glam::{Affine3A, Vec3};
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::scene::demo::{self, box_mesh, quad_mesh, SceneBuilder};
use kiln::scene::{gltf_import, Material, Scene};
use kiln::trace::SceneBvh;
use proptest::prelude::*;
use std::collections::HashMap;

fn check_padding_and_coverage(scene: &Scene, settings: &AtlasSettings) -> Atlas {
    let state = scene.current();
    let atlas = Atlas::build(state, settings, None).unwrap();
    let pad = settings.padding as i64;
    let mut texels_per_triangle: HashMap<(u32, u32), u32> = HashMap::new();
    for page in &atlas.pages {
        let (size, height) = (page.width as i64, page.height as i64);
        for y in 0..height {
            for x in 0..size {
                let i = (y * size + x) as usize;
                let Some(t) = page.texels[i] else {
                    assert_eq!(page.chart_of[i], u32::MAX);
                    continue;
                };
                *texels_per_triangle
                    .entry((t.object.0, t.triangle))
                    .or_default() += 1;
                let chart = page.chart_of[i];
                assert_eq!(atlas.charts[chart as usize].object, t.object);
                assert!(atlas.charts[chart as usize].triangles.contains(&t.triangle));
                // No texel of another chart within `padding` texels.
                for dy in -pad..=pad {
                    for dx in -pad..=pad {
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= size || ny >= height {
                            continue;
                        }
                        let other = page.chart_of[(ny * size + nx) as usize];
                        assert!(
                            other == u32::MAX || other == chart,
                            "charts {chart} and {other} closer than the padding at ({x},{y})"
                        );
                    }
                }
                assert!(t.position.is_finite() && (t.normal.length() - 1.0).abs() < 1e-3);
            }
        }
    }
    // Every triangle with at least one texel of area got at least one texel.
    let d2 = settings.texels_per_metre * settings.texels_per_metre;
    for (&id, object) in state.objects.iter() {
        let mesh = &state.meshes[&object.mesh];
        for t in 0..mesh.triangles.len() {
            let [a, b, c] = mesh
                .triangle_positions(t)
                .map(|p| object.transform.transform_point3(p));
            let area_texels = 0.5 * (b - a).cross(c - a).length() * d2;
            if area_texels >= 1.0 && mesh.lightmap_uvs.is_none() {
                assert!(
                    texels_per_triangle
                        .get(&(id.0, t as u32))
                        .copied()
                        .unwrap_or(0)
                        > 0,
                    "triangle {t} of object {id} ({area_texels} texels of area) got none"
                );
            }
        }
    }
    atlas
}

/// The atlas at default settings without the validity rays.
fn layout_only(scene: &Scene) -> Atlas {
    let settings = AtlasSettings {
        validity_rays: 0,
        ..AtlasSettings::default()
    };
    Atlas::build(scene.current(), &settings, None).unwrap()
}

#[test]
fn demo_scenes_satisfy_atlas_invariants() {
    let s = AtlasSettings {
        texels_per_metre: 12.0,
        validity_rays: 0,
        ..AtlasSettings::default()
    };
    for scene in [
        demo::cornell(),
        demo::furnace(1.0, 0.5, 100.0),
        demo::warehouse(1),
    ] {
        let atlas = check_padding_and_coverage(&scene, &s);
        assert!(atlas.stats.utilization > 0.05, "{:?}", atlas.stats);
    }
}

#[test]
fn thin_and_degenerate_triangles_get_conservative_texels() {
    let mut b = SceneBuilder::default();
    let m = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
    // A sliver 2 m long and 1 mm wide: far less than a texel across, still lightmapped.
    let sliver = b.mesh(
        kiln::scene::Mesh::new(
            "sliver",
            vec![
                Vec3::ZERO,
                Vec3::new(2.0, 0.0, 0.0),
                Vec3::new(1.0, 0.0, 0.001),
            ],
            None,
            None,
            vec![[0, 2, 1]],
            vec![0],
        )
        .unwrap(),
    );
    b.object("sliver", sliver, Affine3A::IDENTITY, vec![m]);
    let degenerate = b.mesh(
        kiln::scene::Mesh::new(
            "line",
            vec![Vec3::ZERO, Vec3::X, Vec3::X * 2.0],
            None,
            None,
            vec![[0, 1, 2]],
            vec![0],
        )
        .unwrap(),
    );
    b.object(
        "line",
        degenerate,
        Affine3A::from_translation(Vec3::Z * 3.0),
        vec![m],
    );
    let scene = b.finish();
    let atlas = layout_only(&scene);
    let owners: Vec<_> = atlas
        .pages
        .iter()
        .flat_map(|p| p.texels.iter().flatten().map(|t| t.object.0))
        .collect();
    assert!(
        owners.iter().filter(|&&o| o == 0).count() >= 16,
        "the 2 m sliver spans ~32 texels"
    );
    assert!(atlas.stats.conservative_texels > 0);
    assert!(
        owners.contains(&1),
        "the degenerate triangle still gets texels"
    );
}

#[test]
fn asset_lightmap_uvs_are_used() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/cornell_point.glb");
    let scene = gltf_import::load_path(&path).unwrap().scene;
    let atlas = layout_only(&scene);
    assert_eq!(atlas.charts.len(), scene.current().objects.len());
    assert!(atlas.charts.iter().all(|c| c.from_asset_uvs));
}

#[test]
fn texels_inside_geometry_are_invalid() {
    // A floor with a closed box standing on it: floor texels under the box see only the
    // box's inner (back) faces.
    let mut b = SceneBuilder::default();
    let m = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-2.0, 0.0, -2.0),
        Vec3::new(0.0, 0.0, 4.0),
        Vec3::new(4.0, 0.0, 0.0),
    ));
    b.object("floor", floor, Affine3A::IDENTITY, vec![m]);
    let cube = b.mesh(box_mesh("cube", Vec3::ONE, false));
    b.object(
        "cube",
        cube,
        Affine3A::from_translation(Vec3::new(0.0, 0.45, 0.0)),
        vec![m],
    );
    let scene = b.finish();
    let state = scene.current();
    let bvh = SceneBvh::build(state, None);
    let atlas = Atlas::build(state, &AtlasSettings::default(), Some(&bvh)).unwrap();
    let floor_id = *state.objects.keys().next().unwrap();
    let mut under = (0, 0);
    let mut outside = (0, 0);
    for t in atlas
        .pages
        .iter()
        .flat_map(|p| p.texels.iter().flatten())
        .filter(|t| t.object == floor_id)
    {
        let p = t.position;
        if p.x.abs() < 0.4 && p.z.abs() < 0.4 {
            under.0 += 1;
            under.1 += t.invalid as u32;
        } else if p.x.abs() > 0.7 || p.z.abs() > 0.7 {
            outside.0 += 1;
            outside.1 += t.invalid as u32;
        }
    }
    assert!(
        under.0 > 50 && under.1 == under.0,
        "under the box: {under:?}"
    );
    assert_eq!(outside.1, 0, "open floor texels are valid: {outside:?}");
}

#[test]
fn bad_settings_are_rejected_with_the_setting_named() {
    let state = demo::cornell();
    for (s, word) in [
        (
            AtlasSettings {
                texels_per_metre: f32::NAN,
                ..AtlasSettings::default()
            },
            "texels_per_metre",
        ),
        (
            AtlasSettings {
                page_size: 1 << 20,
                ..AtlasSettings::default()
            },
            "page_size",
        ),
        (
            AtlasSettings {
                max_texels: 1000,
                ..AtlasSettings::default()
            },
            "would need",
        ),
        (
            AtlasSettings {
                padding: 500,
                ..AtlasSettings::default()
            },
            "padding",
        ),
    ] {
        let e = Atlas::build(state.current(), &s, None).unwrap_err();
        // The texel limit is its own kind of failure; the others are settings.
        assert_eq!(
            matches!(e, kiln::atlas::AtlasError::TooManyTexels { .. }),
            word == "would need",
            "{e:?}"
        );
        assert!(e.to_string().contains(word), "{e}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    /// Random boxes, rotated and scaled, at random densities and paddings.
    #[test]
    fn random_boxes_pack_without_overlap(
        boxes in prop::collection::vec(((0.05f32..3.0, 0.05f32..3.0, 0.05f32..3.0), 0.0f32..std::f32::consts::TAU), 1..8),
        density in 2.0f32..40.0,
        padding in 0u32..4,
    ) {
        let mut b = SceneBuilder::default();
        let m = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
        for (i, ((x, y, z), a)) in boxes.iter().enumerate() {
            let mesh = b.mesh(box_mesh("b", Vec3::new(*x, *y, *z), false));
            b.object(format!("b{i}"), mesh, Affine3A::from_rotation_translation(glam::Quat::from_rotation_y(*a), Vec3::new(i as f32 * 4.0, 0.0, 0.0)), vec![m]);
        }
        let scene = b.finish();
        let s = AtlasSettings { texels_per_metre: density, padding, page_size: 256, validity_rays: 0, ..AtlasSettings::default() };
        check_padding_and_coverage(&scene, &s);
    }
}

/// The layout is a function of the scene: built twice from Blender-made files (whose meshes
/// share edges in many ways), every texel is the same. Chart growth once followed a hash
/// map's order, which changes from one map to the next: two bakes of one file differed.
#[test]
fn the_same_scene_lays_out_the_same_texels() {
    for file in ["room_spots.glb", "courtyard_sun.glb"] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(file);
        let scene = kiln::scene::gltf_import::load_path(&path).unwrap().scene;
        let settings = kiln::atlas::AtlasSettings {
            texels_per_metre: 5.0,
            validity_rays: 0,
            ..Default::default()
        };
        let a = kiln::atlas::Atlas::build(scene.current(), &settings, None).unwrap();
        for _ in 0..3 {
            let b = kiln::atlas::Atlas::build(scene.current(), &settings, None).unwrap();
            for (p, q) in a.pages.iter().zip(&b.pages) {
                assert!(
                    p.texels == q.texels,
                    "{file}: the texels differ between builds"
                );
            }
        }
    }
}
