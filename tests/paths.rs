//! Particle paths: emission sampling, energy bookkeeping, and validation after edits that
//! ends exactly where a fresh trace of the edited scene starts.

use glam::{Quat, Vec3};
use kiln::paths::qmc::HitDimension;
use kiln::paths::{Bounces, EmitterId, PathRef, PathSettings, PathStore, Vpl, VplDelta};
use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
use kiln::scene::photometry::PhotometricTable;
use kiln::scene::{
    demo, gltf_import, Edit, LightChange, LightId, Material, MaterialChange, MaterialId, ObjectId,
    Scene, SceneState, Transform,
};
use kiln::trace::SceneBvh;
use std::collections::HashMap;
use std::sync::Arc;

fn settings(paths: u32) -> PathSettings {
    PathSettings {
        paths,
        bounces: Bounces::Auto { threshold: 1e-3 },
    }
}

fn trace(state: &Arc<SceneState>, s: PathSettings) -> PathStore {
    PathStore::trace(state.clone(), Arc::new(SceneBvh::build(state, None)), s)
}

/// A fresh trace of the store's current scene with the store's allocation.
fn fresh_like(store: &PathStore) -> PathStore {
    let state = store.state().clone();
    let bvh = Arc::new(SceneBvh::build(&state, None));
    PathStore::trace_with(state, bvh, *store.settings(), Some(&store.allocation()))
}

/// The VPL set as a map, for replaying deltas.
fn vpl_map(store: &PathStore) -> HashMap<(PathRef, u8), Vpl> {
    store.vpls().map(|v| ((v.path, v.bounce), v)).collect()
}

/// Applies deltas to a VPL map, checking each is consistent with what was there.
fn apply_deltas(map: &mut HashMap<(PathRef, u8), Vpl>, deltas: &[VplDelta]) {
    for d in deltas {
        match d {
            VplDelta::Removed(v) => {
                let old = map.remove(&(v.path, v.bounce));
                assert_eq!(old.as_ref(), Some(v), "removed VPL was not the stored one");
            }
            VplDelta::Added(v) => {
                assert!(
                    map.insert((v.path, v.bounce), *v).is_none(),
                    "added VPL already present: {v:?}"
                );
            }
            VplDelta::Changed { old, new } => {
                let prev = map.insert((new.path, new.bounce), *new);
                assert_eq!(prev.as_ref(), Some(old), "changed VPL's old value differs");
            }
        }
    }
}

/// Closed furnace: every path hits, and bounce k carries Φ·ρ^(k+1) within QMC error.
#[test]
fn furnace_bounce_flux_follows_the_albedo_series() {
    let rho = 0.6f64;
    let cd = 100.0f32;
    let scene = demo::furnace(2.0, rho as f32, cd);
    let state = scene.current().clone();
    let store = trace(&state, settings(20_000));
    let phi = cd as f64 * 4.0 * std::f64::consts::PI;
    let id = EmitterId::Light(LightId(0));
    let (count, energy) = store.paths_of(id).unwrap();
    assert_eq!(count, 20_000);
    assert!((count as f64 * energy - phi).abs() < 1e-9 * phi);
    for path in 0..count {
        let (v, end) = store.path(PathRef { emitter: id, path }).unwrap();
        assert!(!v.is_empty(), "path {path} missed the closed sphere");
        assert_ne!(end, kiln::paths::PathEnd::Escaped, "path {path} escaped");
    }
    let by_bounce = store.flux_by_bounce();
    // 0.6^(B) ≥ 1e-3 → B = 13 generations.
    assert_eq!(store.bounces(), 13);
    for (k, f) in by_bounce.iter().enumerate().take(6) {
        let expected = phi * rho.powi(k as i32 + 1);
        // Russian roulette survival is a binomial count: allow 4 standard errors.
        let survivors = count as f64 * rho.powi(k as i32);
        let tolerance = 4.0 / survivors.sqrt();
        for c in f.to_array() {
            let rel = (c - expected).abs() / expected;
            assert!(rel < tolerance, "bounce {k}: {c} vs {expected} ({rel})");
        }
    }
}

/// A scene of black surfaces gets no bounce: no scattered rays, no VPLs; the emission
/// rays still find where the direct light lands.
#[test]
fn black_scene_does_no_indirect_work() {
    let scene = demo::furnace(2.0, 0.0, 100.0);
    let store = trace(scene.current(), settings(5_000));
    assert_eq!(store.bounces(), 0);
    let c = store.counters();
    assert_eq!(c.bounce_rays, 0);
    assert_eq!(c.emission_rays, 5_000);
    assert_eq!(store.vpls().count(), 0);
    // Fixed bounces on black walls still make no VPL: absorbed at the first hit.
    let s = PathSettings {
        paths: 2_000,
        bounces: Bounces::Fixed(4),
    };
    let store = trace(scene.current(), s);
    assert_eq!(store.counters().bounce_rays, 0);
    assert_eq!(store.vpls().count(), 0);
}

/// Paths leave each light with the distribution of its profile: zonal fractions of the
/// sampled directions match the profile integrated over each zone.
fn check_zonal_distribution(light: Light, paths: u32, tolerance: f64) {
    let mut scene = kiln::scene::demo::SceneBuilder::default();
    scene.light(light.clone());
    let scene = scene.finish();
    let state = scene.current().clone();
    let store = trace(&state, settings(paths));
    let emitter = store.emitter(EmitterId::Light(LightId(0))).unwrap().clone();
    let zones = 18;
    let mut sampled = vec![0.0f64; zones];
    for i in 0..paths {
        let e = emitter.emit(&kiln::paths::qmc::PathSampler::new(emitter.id.seed(), i));
        let local = light.rotation.inverse() * e.direction;
        let gamma = (-local.z).clamp(-1.0, 1.0).acos().to_degrees() as f64;
        sampled[((gamma / 10.0) as usize).min(zones - 1)] += 1.0 / paths as f64;
    }
    // Reference: the profile integrated over each zone numerically.
    let mut reference = vec![0.0f64; zones];
    let (nt, np) = (720, 360);
    for a in 0..nt {
        let g = (a as f64 + 0.5) / nt as f64 * std::f64::consts::PI;
        let w =
            g.sin() * (std::f64::consts::PI / nt as f64) * (2.0 * std::f64::consts::PI / np as f64);
        for b in 0..np {
            let c = (b as f64 + 0.5) / np as f64 * 2.0 * std::f64::consts::PI;
            let dir = Vec3::new(
                (g.sin() * c.cos()) as f32,
                (g.sin() * c.sin()) as f32,
                -(g.cos()) as f32,
            );
            reference[((g.to_degrees() / 10.0) as usize).min(zones - 1)] +=
                light.profile.relative_intensity(dir) as f64 * w;
        }
    }
    let total: f64 = reference.iter().sum();
    for z in 0..zones {
        let r = reference[z] / total;
        assert!(
            (sampled[z] - r).abs() < tolerance,
            "zone {z}: sampled {} vs profile {r}",
            sampled[z]
        );
    }
}

fn point_light(profile: EmissionProfile) -> Light {
    Light {
        range: None,
        name: "l".into(),
        position: Vec3::ZERO,
        rotation: Quat::from_rotation_x(0.4),
        aperture: Aperture::Point,
        profile,
        intensity: Intensity::Candela(1000.0),
        color: Vec3::ONE,
    }
}

#[test]
fn emission_follows_each_profile() {
    check_zonal_distribution(point_light(EmissionProfile::Isotropic), 16_384, 3e-3);
    check_zonal_distribution(point_light(EmissionProfile::Lambertian), 16_384, 3e-3);
    check_zonal_distribution(
        point_light(EmissionProfile::Spot {
            inner_cone: 0.2,
            outer_cone: 0.6,
        }),
        16_384,
        3e-3,
    );
    // A small LM-63 table of our own: a batwing with asymmetric horizontal columns.
    let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 1000 1 5 3 1 1 0.5 0.5 0.1\n1 1 100\n\
               0 30 60 90 120\n0 90 180\n\
               500 800 600 100 0\n400 900 700 200 0\n500 800 600 100 0\n";
    let table = Arc::new(PhotometricTable::parse_ies(ies).unwrap());
    check_zonal_distribution(
        point_light(EmissionProfile::Photometric(table)),
        32_768,
        3e-3,
    );
}

/// The manufacturer files in ../shared/ies: the sampled flux (paths × energy) equals the
/// reference lumens, and the sampled directions follow the table (zonal check above).
#[test]
fn shared_ies_files_emit_their_reference_lumens() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/ies");
    let Ok(readme) = std::fs::read_to_string(dir.join("README.md")) else {
        eprintln!("../shared/ies not present: skipping the reference-lumen check");
        return;
    };
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("ies") {
            continue;
        }
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        let Some(reference) = readme.lines().find(|l| l.contains(&name)).and_then(|l| {
            l.split(|c: char| c == '|' || c.is_whitespace())
                .filter_map(|w| w.replace(',', "").parse::<f64>().ok())
                .rfind(|&x| x > 10.0)
        }) else {
            continue;
        };
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        let table = Arc::new(PhotometricTable::parse_ies(&text).unwrap());
        let light = Light {
            intensity: Intensity::Candela(table.peak_candela as f32),
            ..point_light(EmissionProfile::Photometric(table.clone()))
        };
        let mut b = kiln::scene::demo::SceneBuilder::default();
        b.light(light.clone());
        let scene = b.finish();
        let store = trace(scene.current(), settings(4096));
        let (count, energy) = store.paths_of(EmitterId::Light(LightId(0))).unwrap();
        let sampled = count as f64 * energy;
        let rel = (sampled - reference).abs() / reference;
        assert!(
            rel < 5e-3,
            "{name}: sampled {sampled} lm vs reference {reference}"
        );
        check_zonal_distribution(light, 16_384, 4e-3);
        checked += 1;
    }
    assert!(checked > 0, "no IES file with a reference found in {dir:?}");
}

/// An intensity or colour change rescales: no ray is cast, and the result equals a fresh
/// trace with the new intensity.
#[test]
fn intensity_edit_rescales_without_rays() {
    let mut scene = demo::cornell();
    let mut store = trace(scene.current(), settings(3_000));
    let mut vpls = vpl_map(&store);
    let before = store.counters();
    let edit = Edit::ModifyLight {
        light: LightId(0).into(),
        change: LightChange {
            intensity: Some(Intensity::Lumens(4500.0)),
            color: Some(Vec3::new(0.8, 0.9, 1.0)),
            ..Default::default()
        },
    };
    store.update_scene(scene.apply(&edit).unwrap());
    let r = store.validate_all();
    apply_deltas(&mut vpls, &r.deltas);
    let c = store.counters();
    assert_eq!(c.rays(), before.rays(), "an intensity edit cast rays");
    assert_eq!(c.paths_retraced, before.paths_retraced);
    assert_eq!(c.segments_tested, before.segments_tested);
    assert!(r
        .deltas
        .iter()
        .all(|d| matches!(d, VplDelta::Changed { .. })));
    assert!(r.counters.vpls_changed > 0);
    assert_eq!(store.difference(&fresh_like(&store)), None);
    assert_eq!(vpls, vpl_map(&store));
}

/// Moving an object no path touches costs no re-trace; a move re-traces only paths whose
/// segments meet the object's old or new place.
#[test]
fn moves_retrace_only_paths_that_meet_the_object() {
    let mut scene = demo::cornell();
    // A small box far outside the room, where no path goes (the room is closed on 5 sides
    // and the light faces down, but paths can leave through the open front: put it behind).
    let mesh = scene.current().objects[&ObjectId(5)].mesh;
    let white = MaterialId(0);
    let far = Transform {
        translation: [0.0, 1.0, -30.0],
        rotation: [0.0, 0.0, 0.0, 1.0],
        scale: [0.1, 0.1, 0.1],
    };
    let state = scene
        .apply(&Edit::AddObject {
            name: "far".into(),
            mesh: mesh.into(),
            transform: far,
            materials: vec![white.into()],
            receives_lightmap: true,
        })
        .unwrap();
    let far_id = *state.objects.keys().last().unwrap();
    let mut store = trace(&state, settings(4_000));
    let touching = store.vpls().filter(|v| v.object == far_id).count();
    assert_eq!(touching, 0, "test set-up: a path reached the far box");
    let before = store.counters();
    let moved = Transform {
        translation: [0.5, 1.0, -31.0],
        ..far
    };
    store.update_scene(
        scene
            .apply(&Edit::MoveObject {
                object: far_id.into(),
                transform: moved,
            })
            .unwrap(),
    );
    let r = store.validate_all();
    let c = store.counters();
    assert_eq!(
        c.paths_retraced, before.paths_retraced,
        "far move re-traced paths"
    );
    assert_eq!(c.rays(), before.rays());
    assert!(r.deltas.is_empty());
    assert!(
        r.counters.segments_tested > 0,
        "segments were not tested at all"
    );

    // Now move the short box inside the room: the re-traced paths are exactly among those
    // with a segment meeting its old or new bounds (checked independently here).
    let old_state = store.state().clone();
    let short = ObjectId(6);
    let new_state = scene
        .apply(&Edit::MoveObject {
            object: short.into(),
            transform: Transform {
                translation: [0.2, 0.3, 0.1],
                rotation: [0.0, 0.2, 0.0, 0.98],
                scale: [1.0, 1.0, 1.0],
            },
        })
        .unwrap();
    let old_box = old_state.object_bounds(short).unwrap();
    let new_box = new_state.object_bounds(short).unwrap();
    let old_paths: Vec<(PathRef, Vec<kiln::paths::Vertex>, kiln::paths::PathEnd)> = store
        .emitter_ids()
        .flat_map(|id| {
            let n = store.paths_of(id).unwrap().0;
            (0..n).map(move |path| PathRef { emitter: id, path })
        })
        .map(|r| {
            let (v, end) = store.path(r).unwrap();
            (r, v.to_vec(), end)
        })
        .collect();
    let before = store.counters();
    store.update_scene(new_state);
    store.validate_all();
    let retraced = store.counters().paths_retraced - before.paths_retraced;
    assert!(retraced > 0);
    // Independent bound: paths with a segment (or escape ray) through either box.
    let meets = |a: Vec3, b: Vec3, bx: &kiln::scene::Bounds| {
        let (lo, hi) = (bx.min - Vec3::splat(1e-4), bx.max + Vec3::splat(1e-4));
        let d = b - a;
        let inv = d.recip();
        let t0 = (lo - a) * inv;
        let t1 = (hi - a) * inv;
        let enter = t0.min(t1).max_element().max(0.0);
        let exit = t0.max(t1).min_element().min(1.0);
        enter <= exit
    };
    let mut may_change = 0;
    let mut changed = 0;
    for (r, old, old_end) in &old_paths {
        let sampler = kiln::paths::qmc::PathSampler::new(r.emitter.seed(), r.path);
        let emission = store.emitter(r.emitter).unwrap().emit(&sampler);
        let mut points = vec![emission.origin];
        points.extend(old.iter().map(|v| v.position));
        if *old_end == kiln::paths::PathEnd::Escaped {
            // The escape ray, from the path's own QMC numbers, out to well past the room.
            let direction = match old.last() {
                None => emission.direction,
                Some(v) => kiln::paths::qmc::cosine_hemisphere(
                    v.normal,
                    sampler.hit(old.len() - 1, HitDimension::DirectionU),
                    sampler.hit(old.len() - 1, HitDimension::DirectionV),
                ),
            };
            let last = *points.last().unwrap();
            points.push(last + direction * 1e3);
        }
        let meets_box = points
            .windows(2)
            .any(|w| meets(w[0], w[1], &old_box) || meets(w[0], w[1], &new_box));
        if meets_box {
            may_change += 1;
        }
        let (now, _) = store.path(*r).unwrap();
        if now.len() != old.len() || now.iter().zip(old).any(|(a, b)| a.position != b.position) {
            changed += 1;
            assert!(meets_box, "path {r:?} changed without meeting the box");
        }
    }
    assert!(changed > 0);
    assert!(
        retraced as usize <= may_change,
        "re-traced {retraced} paths, only {may_change} can meet the box"
    );
    assert!(
        (retraced as usize) < old_paths.len() / 2,
        "a local move re-traced {retraced} of {} paths",
        old_paths.len()
    );
    assert_eq!(store.difference(&fresh_like(&store)), None);
}

/// An albedo change re-weights the VPLs on the object and re-traces only where a Russian
/// roulette decision flips: a darker surface only cuts paths short (no ray at all), a
/// brighter one extends the few paths whose decision turns to "continue".
#[test]
fn albedo_edit_reweights_and_retraces_only_flipped_decisions() {
    let mut scene = demo::cornell();
    let mut store = trace(scene.current(), settings(3_000));
    let mut albedo_edit = |store: &mut PathStore, albedo: f32| {
        let state = scene
            .apply(&Edit::ChangeMaterial {
                material: MaterialId(0).into(),
                change: MaterialChange {
                    albedo: Some(Vec3::splat(albedo)),
                    ..Default::default()
                },
            })
            .unwrap();
        let before = store.counters();
        store.update_scene(state);
        let r = store.validate_all();
        assert_eq!(store.difference(&fresh_like(store)), None);
        (r, before, store.counters())
    };
    // Darker white (0.73 → 0.70).
    let (r, before, c) = albedo_edit(&mut store, 0.70);
    assert_eq!(c.rays(), before.rays(), "a darker surface cast rays");
    assert!(
        r.counters.vpls_changed > 0,
        "VPL fluxes were not re-weighted"
    );
    assert!(r.counters.vpls_removed > 0, "no path was cut short");
    assert_eq!(
        c.segments_tested, before.segments_tested,
        "no geometry changed"
    );
    // Brighter white (0.70 → 0.74).
    let (r, before, c) = albedo_edit(&mut store, 0.74);
    let walked = c.paths_walked - before.paths_walked;
    let retraced = c.paths_retraced - before.paths_retraced;
    assert!(
        walked > 0 && retraced > 0,
        "walked {walked}, re-traced {retraced}"
    );
    assert!(
        retraced * 10 < walked,
        "albedo change re-traced {retraced} of {walked} walked paths"
    );
    assert!(r.counters.vpls_added > 0);
    assert_eq!(
        c.segments_tested, before.segments_tested,
        "no geometry changed"
    );
}

/// Random edit sessions on several scenes: after validation (in random slices, sometimes
/// with the next edit arriving mid-way) the store equals a fresh trace of the final scene,
/// VPL for VPL, bit for bit, and the deltas it reported rebuild its VPL set exactly.
#[test]
fn validated_store_equals_a_fresh_trace_after_random_edits() {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestRunner};
    let scenes: Vec<(&str, Scene)> = vec![
        ("cornell", demo::cornell()),
        ("room_spots", load("room_spots.glb")),
        ("courtyard_sun", load("courtyard_sun.glb")),
        ("emissive", emissive_scene()),
    ];
    let cases = std::env::var("KILN_PATH_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    for (name, base) in scenes {
        let mut runner = TestRunner::new(Config {
            cases,
            failure_persistence: None,
            ..Default::default()
        });
        let edits = prop::collection::vec(
            (
                0u8..12,
                any::<u32>(),
                -1.0f32..1.0,
                -1.0f32..1.0,
                0.0f32..1.0,
                any::<bool>(),
            ),
            1..8,
        );
        runner
            .run(&edits, |edits| {
                let mut scene = base.clone();
                let mut store = trace(scene.current(), settings(1_500));
                let mut vpls = vpl_map(&store);
                for (kind, pick, a, b, c, merge) in edits {
                    let Some(edit) = random_edit(scene.current(), kind, pick, a, b, c) else {
                        continue;
                    };
                    let Ok(state) = scene.apply(&edit) else {
                        continue;
                    };
                    store.update_scene(state);
                    // Sometimes leave work queued for the next edit to merge with.
                    let slices = if merge { 1 } else { usize::MAX };
                    let budget = 1 + (pick as usize % 700);
                    for _ in 0..slices {
                        let r = store.validate(budget);
                        apply_deltas(&mut vpls, &r.deltas);
                        if r.complete {
                            break;
                        }
                    }
                }
                let r = store.validate_all();
                apply_deltas(&mut vpls, &r.deltas);
                prop_assert!(store.is_valid());
                let fresh = fresh_like(&store);
                prop_assert_eq!(store.difference(&fresh), None, "scene {}", name);
                prop_assert!(vpls == vpl_map(&store), "deltas do not rebuild the VPL set");
                Ok(())
            })
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

fn load(file: &str) -> Scene {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(file);
    gltf_import::load_path(&path).unwrap().scene
}

/// Cornell with the light replaced by an emissive panel and a spot added.
fn emissive_scene() -> Scene {
    let mut scene = demo::cornell();
    let panel = scene
        .apply(&Edit::AddMaterial {
            material: Material {
                name: "panel".into(),
                albedo: Vec3::splat(0.5),
                emission: Vec3::new(40.0, 30.0, 20.0),
                double_sided: false,
                base_color_texture: None,
            },
        })
        .unwrap();
    let panel_material = *panel.materials.keys().last().unwrap();
    let mesh = scene.current().objects[&ObjectId(6)].mesh;
    scene
        .apply(&Edit::AddObject {
            name: "glowing_box".into(),
            mesh: mesh.into(),
            transform: Transform {
                translation: [-0.5, 1.5, 0.3],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [0.3, 0.1, 0.3],
            },
            materials: vec![panel_material.into()],
            receives_lightmap: true,
        })
        .unwrap();
    scene
        .apply(&Edit::RemoveLight {
            light: LightId(0).into(),
        })
        .unwrap();
    scene
        .apply(&Edit::AddLight {
            light: Light {
                range: None,
                name: "spot".into(),
                position: Vec3::new(0.3, 1.8, 0.5),
                rotation: Quat::from_rotation_x(-1.2),
                aperture: Aperture::Disk { radius: 0.05 },
                profile: EmissionProfile::Spot {
                    inner_cone: 0.3,
                    outer_cone: 0.6,
                },
                intensity: Intensity::Candela(800.0),
                color: Vec3::new(1.0, 0.9, 0.7),
            },
        })
        .unwrap();
    scene
}

/// A valid-looking edit of a random kind on random existing ids.
fn random_edit(s: &SceneState, kind: u8, pick: u32, a: f32, b: f32, c: f32) -> Option<Edit> {
    let object = |p: u32| {
        s.objects
            .keys()
            .nth(p as usize % s.objects.len().max(1))
            .copied()
    };
    let light = |p: u32| {
        s.lights
            .keys()
            .nth(p as usize % s.lights.len().max(1))
            .copied()
    };
    let material = |p: u32| {
        s.materials
            .keys()
            .nth(p as usize % s.materials.len().max(1))
            .copied()
    };
    let scene_box = s.bounds();
    let size = scene_box.diagonal().length().max(1.0);
    Some(match kind {
        0 | 1 => {
            let id = object(pick)?;
            let o = &s.objects[&id];
            let (scale, rotation, translation) = o.transform.to_scale_rotation_translation();
            let rotation = Quat::from_rotation_y(b * 0.5) * rotation;
            Edit::MoveObject {
                object: id.into(),
                transform: Transform {
                    translation: (translation + Vec3::new(a, b * 0.3, c - 0.5) * 0.1 * size)
                        .to_array(),
                    rotation: rotation.normalize().to_array(),
                    scale: scale.to_array(),
                },
            }
        }
        2 => Edit::RemoveObject {
            object: object(pick)?.into(),
        },
        3 => {
            let id = object(pick)?;
            let o = &s.objects[&id];
            let centre = (scene_box.min + scene_box.max) * 0.5;
            Edit::AddObject {
                name: "added".into(),
                mesh: o.mesh.into(),
                transform: Transform {
                    translation: (centre + Vec3::new(a, b, c - 0.5) * 0.3 * size).to_array(),
                    rotation: [0.0, 0.0, 0.0, 1.0],
                    scale: [0.2, 0.2, 0.2],
                },
                materials: o.materials.iter().map(|&m| m.into()).collect(),
                receives_lightmap: true,
            }
        }
        4 => Edit::ModifyLight {
            light: light(pick)?.into(),
            change: LightChange {
                intensity: Some(Intensity::Candela(50.0 + 2000.0 * c)),
                ..Default::default()
            },
        },
        5 => Edit::ModifyLight {
            light: light(pick)?.into(),
            change: LightChange {
                color: Some(Vec3::new(1.0, 0.5 + c * 0.5, 0.3 + c * 0.7)),
                ..Default::default()
            },
        },
        6 => {
            let id = light(pick)?;
            let l = &s.lights[&id];
            Edit::ModifyLight {
                light: id.into(),
                change: LightChange {
                    position: Some(l.position + Vec3::new(a, b * 0.2, c - 0.5) * 0.05 * size),
                    ..Default::default()
                },
            }
        }
        7 => Edit::RemoveLight {
            light: light(pick)?.into(),
        },
        8 => {
            let centre = (scene_box.min + scene_box.max) * 0.5;
            Edit::AddLight {
                light: Light {
                    range: None,
                    name: "added".into(),
                    position: centre + Vec3::new(a, b, c - 0.5) * 0.3 * size,
                    rotation: Quat::from_rotation_x(a * 3.0),
                    aperture: if pick % 2 == 0 {
                        Aperture::Point
                    } else {
                        Aperture::Rectangle {
                            width: 0.2,
                            height: 0.1,
                        }
                    },
                    profile: if pick % 3 == 0 {
                        EmissionProfile::Isotropic
                    } else {
                        EmissionProfile::Lambertian
                    },
                    intensity: Intensity::Lumens(500.0 + 3000.0 * c),
                    color: Vec3::ONE,
                },
            }
        }
        9 => Edit::ChangeMaterial {
            material: material(pick)?.into(),
            change: MaterialChange {
                albedo: Some(Vec3::new(c, c * 0.9, (1.0 - c) * 0.8)),
                ..Default::default()
            },
        },
        10 => {
            let id = object(pick)?;
            Edit::SetObjectMaterial {
                object: id.into(),
                slot: 0,
                material: material(pick / 7)?.into(),
            }
        }
        _ => Edit::ChangeMaterial {
            material: material(pick)?.into(),
            change: MaterialChange {
                emission: Some(Vec3::new(c, c * 0.8, c * 0.5) * 20.0),
                ..Default::default()
            },
        },
    })
}

/// Every light kind sends its analytic flux (paths × energy per path), from its aperture.
#[test]
fn every_light_kind_emits_its_analytic_flux_from_its_aperture() {
    use glam::Vec2;
    let down = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
    let at = Vec3::new(0.0, 1.5, 0.0);
    let light = |aperture, profile, intensity| Light {
        range: None,
        name: "l".into(),
        position: at,
        rotation: down,
        aperture,
        profile,
        intensity,
        color: Vec3::new(1.0, 0.8, 0.6),
    };
    let lights = [
        light(
            Aperture::Point,
            EmissionProfile::Isotropic,
            Intensity::Candela(100.0),
        ),
        light(
            Aperture::Sphere { radius: 0.2 },
            EmissionProfile::Isotropic,
            Intensity::Lumens(2000.0),
        ),
        light(
            Aperture::Rectangle {
                width: 0.6,
                height: 0.2,
            },
            EmissionProfile::Lambertian,
            Intensity::Lumens(1500.0),
        ),
        light(
            Aperture::Disk { radius: 0.3 },
            EmissionProfile::Spot {
                inner_cone: 0.2,
                outer_cone: 0.5,
            },
            Intensity::Candela(700.0),
        ),
        light(
            Aperture::Polygon {
                vertices: vec![
                    Vec2::new(0.0, 0.0),
                    Vec2::new(0.4, 0.0),
                    Vec2::new(0.4, 0.2),
                    Vec2::new(0.2, 0.2),
                    Vec2::new(0.2, 0.4),
                    Vec2::new(0.0, 0.4),
                ],
            },
            EmissionProfile::Lambertian,
            Intensity::Lumens(900.0),
        ),
        light(
            Aperture::Directional {
                angular_radius: 0.01,
            },
            EmissionProfile::Isotropic,
            Intensity::Lux(1000.0),
        ),
    ];
    let lum = |c: Vec3| c.dot(kiln::scene::LUMINANCE_WEIGHTS) as f64;
    for l in lights {
        let mut scene = demo::cornell();
        scene
            .apply(&Edit::RemoveLight {
                light: LightId(0).into(),
            })
            .unwrap();
        let state = scene.apply(&Edit::AddLight { light: l.clone() }).unwrap();
        let id = *state.lights.keys().next().unwrap();
        let store = trace(&state, settings(4_000));
        let emitter_id = EmitterId::Light(id);
        let (count, energy) = store.paths_of(emitter_id).unwrap();
        let sampled = count as f64 * energy;
        let analytic = match l.aperture {
            Aperture::Directional { .. } => {
                let e = store.emitter(emitter_id).unwrap();
                let kiln::paths::emitter::EmissionShape::Directional { disk_radius, .. } = e.shape
                else {
                    panic!("directional shape expected");
                };
                1000.0 * std::f64::consts::PI * (disk_radius as f64).powi(2)
            }
            _ => l.luminous_flux().unwrap(),
        } * lum(l.color);
        assert!(
            (sampled - analytic).abs() < 1e-9 * analytic,
            "{:?}: {sampled} vs {analytic}",
            l.aperture
        );
        let emitter = store.emitter(emitter_id).unwrap().clone();
        for i in 0..256 {
            let e = emitter.emit(&kiln::paths::qmc::PathSampler::new(emitter.id.seed(), i));
            let local = down.inverse() * (e.origin - at);
            assert!((e.direction.length() - 1.0).abs() < 1e-5);
            assert!((e.chroma.dot(kiln::scene::LUMINANCE_WEIGHTS) - 1.0).abs() < 1e-5);
            match &l.aperture {
                Aperture::Point => assert_eq!(e.origin, at),
                Aperture::Sphere { radius } => assert!((local.length() - radius).abs() < 1e-5),
                Aperture::Rectangle { width, height } => assert!(
                    local.z.abs() < 1e-5
                        && local.x.abs() <= width / 2.0 + 1e-5
                        && local.y.abs() <= height / 2.0 + 1e-5
                ),
                Aperture::Disk { radius } => {
                    assert!(local.z.abs() < 1e-5 && local.truncate().length() <= radius + 1e-5)
                }
                Aperture::Polygon { .. } => assert!(
                    local.z.abs() < 1e-5
                        && (0.0..=0.4 + 1e-5).contains(&local.x)
                        && (0.0..=0.4 + 1e-5).contains(&local.y)
                        && !(local.x > 0.2 + 1e-5 && local.y > 0.2 + 1e-5)
                ),
                Aperture::Directional { .. } => {
                    // Starts outside the scene, heading down within the sun's cone.
                    assert!(e.origin.y > state.bounds().max.y);
                    assert!(e.direction.dot(Vec3::NEG_Y) > 0.01f32.cos() - 1e-5);
                }
            }
        }
    }
    // An emissive mesh: π·L·A per emitting side, luminance-weighted.
    let scene = emissive_scene();
    let state = scene.current().clone();
    let store = trace(&state, settings(4_000));
    let glowing = *state.objects.keys().last().unwrap();
    let (count, energy) = store.paths_of(EmitterId::Surface(glowing)).unwrap();
    let surfaces = state.emissive_surfaces();
    let s = surfaces.iter().find(|s| s.object == glowing).unwrap();
    let expected = lum(s.flux_rgb);
    assert!(((count as f64 * energy) - expected).abs() < 1e-4 * expected);
}

/// A box moved back and forth a thousand times re-routes the same paths again and again: the
/// object→path links stay bounded (they grew by an entry per returning path and edit, for
/// ever, before compaction), and the store still equals a fresh trace.
#[test]
fn links_stay_bounded_over_a_long_history_of_moves() {
    let mut scene = kiln::scene::demo::cornell();
    let mut store = trace(scene.current(), settings(4_000));
    let mut links = Vec::new();
    for i in 0..1000 {
        let x = 0.4 - 0.3 * ((i % 20) as f32 / 20.0);
        let edit: Edit = serde_json::from_str(&format!(
            r#"{{"edit":"move_object","object":6,"transform":{{"translation":[{x},0.3,0.35]}}}}"#
        ))
        .unwrap();
        store.update_scene(scene.apply(&edit).unwrap());
        store.validate_all();
        if i % 100 == 99 {
            links.push(store.memory().link_bytes);
        }
    }
    let first = links[0];
    let most = *links.iter().max().unwrap();
    println!("link bytes every 100 moves: {links:?}");
    assert!(most <= 3 * first, "links grew from {first} to {most} bytes");
    assert_eq!(store.difference(&fresh_like(&store)), None);
}

/// Path counts are a function of the light as it is, not of the powers it passed through:
/// a light taken to 5× its power and then to 1.2×, validated in between, holds the paths of
/// one taken straight to 1.2×, and of a fresh trace with the store's allocation. (They once
/// kept the count of the previous state while within a factor of two of it: the first
/// store re-allocated twice and ended with 1.2× the paths, the second kept its count, and a
/// server's lightmap then depended on which states it had validated.)
#[test]
fn path_counts_do_not_depend_on_the_powers_a_light_passed_through() {
    let power = |lumens: f32| Edit::ModifyLight {
        light: LightId(0).into(),
        change: LightChange {
            intensity: Some(Intensity::Lumens(lumens)),
            ..Default::default()
        },
    };
    let base = demo::cornell();
    let lumens = match base.current().lights[&LightId(0)].intensity {
        Intensity::Lumens(l) => l,
        ref other => panic!("the cornell light is not in lumens: {other:?}"),
    };
    let mut stepped_scene = base.clone();
    let mut stepped = trace(stepped_scene.current(), settings(3_000));
    let counts = |s: &PathStore| -> Vec<(EmitterId, u32)> {
        s.emitter_ids()
            .map(|id| (id, s.paths_of(id).unwrap().0))
            .collect()
    };
    let start = counts(&stepped);
    for f in [5.0, 1.2] {
        stepped.update_scene(stepped_scene.apply(&power(lumens * f)).unwrap());
        stepped.validate_all();
    }
    let mut direct_scene = base.clone();
    let mut direct = trace(direct_scene.current(), settings(3_000));
    direct_scene.apply(&power(lumens * 5.0)).unwrap();
    direct.update_scene(direct_scene.apply(&power(lumens * 1.2)).unwrap());
    direct.validate_all();
    assert_eq!(
        counts(&stepped),
        start,
        "1.2× keeps the count the light started with"
    );
    assert_eq!(counts(&stepped), counts(&direct));
    assert_eq!(stepped.difference(&direct), None);
    assert_eq!(stepped.difference(&fresh_like(&stepped)), None);
}
