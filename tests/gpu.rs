//! The accumulation kernel on real wgpu backends against its CPU twin: Vulkan (lavapipe on
//! machines without a GPU) bit for bit, GL (llvmpipe) within a stated tolerance. Where no
//! adapter of a backend exists the check says so and is skipped for that backend, unless
//! `KILN_REQUIRE_GPU=1` (scripts/test.sh sets it where lavapipe is installed, as in CI): then
//! a missing Vulkan adapter fails.

use glam::{Quat, Vec3};
use kiln::accumulate::gpu::GpuAccumulator;
use kiln::accumulate::{accumulate, AccumulateSettings, BatchEntry, Epoch};
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::lightmap::{scale_for_flux, Lightmap};
use kiln::scene::light::EmissionProfile;
use kiln::scene::photometry::PhotometricTable;
use kiln::scene::{demo, Edit, ObjectId, Transform};
use kiln::virtual_light::VirtualLight;
use std::sync::Arc;

fn lights() -> Vec<VirtualLight> {
    let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 1000 1 5 3 1 1 0.5 0.5 0.1\n1 1 100\n\
               0 30 60 90 120\n0 90 180\n500 800 600 100 0\n400 900 700 200 0\n500 800 600 100 0\n";
    let table = Arc::new(PhotometricTable::parse_ies(ies).unwrap());
    vec![
        VirtualLight::Point {
            position: Vec3::new(0.2, 1.7, 0.1),
            rotation: Quat::from_rotation_x(-1.2),
            profile: EmissionProfile::Spot {
                inner_cone: 0.3,
                outer_cone: 0.7,
            },
            intensity: Vec3::new(900.0, 800.0, 700.0),
            min_distance: 0.0,
            // The floor's centre is 1.7 m away: part of it inside the window, part beyond.
            range: Some(2.0),
        },
        VirtualLight::Point {
            position: Vec3::new(-0.3, 1.2, 0.4),
            rotation: Quat::from_rotation_z(0.4),
            profile: EmissionProfile::Photometric(table),
            intensity: Vec3::splat(900.0),
            min_distance: 0.05,
            range: None,
        },
        VirtualLight::Polygon {
            vertices: vec![
                Vec3::new(-0.25, 1.99, -0.2),
                Vec3::new(0.25, 1.99, -0.2),
                Vec3::new(0.25, 1.99, 0.2),
                Vec3::new(-0.25, 1.99, 0.2),
            ],
            normal: Vec3::NEG_Y,
            radiance: Vec3::splat(2000.0),
            shadow_points: Default::default(),
        },
        // A clustered polygon lying on the floor, its vertices coplanar only to rounding:
        // the floor's texels under it are on its plane (nothing), the walls' see it.
        VirtualLight::Polygon {
            vertices: vec![
                Vec3::new(-0.6, -1e-7, -0.5),
                Vec3::new(0.4, 1e-7, -0.5),
                Vec3::new(0.4, 2e-7, 0.6),
                Vec3::new(-0.6, 0.0, 0.6),
            ],
            normal: Vec3::Y,
            radiance: Vec3::splat(50.0),
            shadow_points: Default::default(),
        },
        // A disk on the floor facing up: receivers on the walls see it straddle their horizon.
        VirtualLight::Disk {
            center: Vec3::new(-0.5, 0.01, 0.6),
            normal: Vec3::Y,
            radius: 0.3,
            radiance: Vec3::new(20.0, 10.0, 5.0),
            shadow_points: Default::default(),
        },
        VirtualLight::Directional {
            direction: Vec3::new(0.1, -0.3, -1.0).normalize(),
            illuminance: Vec3::splat(300.0),
            flux: Vec3::ZERO,
        },
    ]
}

fn batch(ls: &[VirtualLight], sign: i8, epoch: &Epoch) -> Vec<BatchEntry> {
    ls.iter()
        .map(|l| BatchEntry {
            light: l.clone(),
            sign,
            epoch: epoch.clone(),
        })
        .collect()
}

/// An atlas without validity rays (the tests light everything, inside or not).
fn atlas_of(state: &kiln::scene::SceneState, texels_per_metre: f32) -> Atlas {
    let settings = AtlasSettings {
        texels_per_metre,
        validity_rays: 0,
        ..AtlasSettings::default()
    };
    Atlas::build(state, &settings, None).unwrap()
}

/// The kernel on a backend: None (the check is skipped) only where the machine has no
/// adapter of that backend; a kernel that fails to compile on an existing adapter fails the
/// test.
fn accumulator(backend: wgpu::Backends) -> Option<GpuAccumulator> {
    match kiln::accumulate::device::GpuDevice::open(backend) {
        Err(e) if backend == wgpu::Backends::VULKAN && require_vulkan() => {
            panic!("KILN_REQUIRE_GPU is set but there is no Vulkan adapter: {e}")
        }
        Err(e) => {
            eprintln!("{backend:?}: no adapter ({e}); skipped");
            None
        }
        Ok(_) => Some(GpuAccumulator::new(backend).unwrap()),
    }
}

/// Whether a missing Vulkan adapter fails the device checks instead of skipping them
/// (`KILN_REQUIRE_GPU=1`: scripts/test.sh sets it where it finds lavapipe installed).
fn require_vulkan() -> bool {
    std::env::var("KILN_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

fn max_relative_difference(a: &Lightmap, b: &Lightmap) -> f64 {
    let mut peak = 0.0f64;
    let mut worst = 0.0f64;
    for (pa, pb) in a.pages.iter().zip(&b.pages) {
        for (x, y) in pa.sums.iter().zip(&pb.sums) {
            for c in 0..3 {
                peak = peak.max(x[c].unsigned_abs() as f64);
                worst = worst.max((x[c] as f64 - y[c] as f64).abs());
            }
        }
    }
    worst / peak.max(1.0)
}

/// How many accumulators two lightmaps hold differently.
fn differing_texels(a: &Lightmap, b: &Lightmap) -> usize {
    a.pages
        .iter()
        .zip(&b.pages)
        .map(|(a, b)| a.sums.iter().zip(&b.sums).filter(|(x, y)| x != y).count())
        .sum()
}

#[test]
fn device_kernel_matches_its_cpu_twin() {
    let mut scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 12.0);
    let old = Epoch::of_state(state);
    let moved = scene
        .apply(&Edit::MoveObject {
            object: ObjectId(5).into(),
            transform: Transform {
                translation: [0.2, 0.6, 0.3],
                rotation: [0.0, 0.38, 0.0, 0.925],
                scale: [1.0, 1.0, 1.0],
            },
        })
        .unwrap();
    let new = Epoch::of_state(moved);
    let ls = lights();
    let scale = scale_for_flux(1e4);
    let mut ran = 0;
    // S = 4: a 2 × 2 grid that is its own detector; S = 16: the corner detector, then 4 × 4
    // weighted cells where it disagrees.
    for samples in [4, 16] {
        let settings = AccumulateSettings {
            shadow_samples: samples,
            ..Default::default()
        };
        // Add everything under the old epoch, then move: subtract old, add new (two epoch
        // groups in one batch).
        let mut cpu = Lightmap::new(&atlas, scale);
        accumulate(&mut cpu, &atlas, &batch(&ls, 1, &old), &settings);
        let mut moving = batch(&ls, -1, &old);
        moving.extend(batch(&ls, 1, &new));
        accumulate(&mut cpu, &atlas, &moving, &settings);
        assert!(!cpu.is_zero());
        for (backend, exact) in [(wgpu::Backends::VULKAN, true), (wgpu::Backends::GL, false)] {
            let Some(gpu) = accumulator(backend) else {
                continue;
            };
            eprintln!(
                "{backend:?}: {} ({:?})",
                gpu.device.info.name, gpu.device.info.device_type
            );
            let mut dev = Lightmap::new(&atlas, scale);
            gpu.accumulate(&mut dev, &atlas, &batch(&ls, 1, &old), &settings)
                .unwrap();
            gpu.accumulate(&mut dev, &atlas, &moving, &settings)
                .unwrap();
            let diff = max_relative_difference(&cpu, &dev);
            eprintln!("{backend:?}: largest difference {diff:e} of the peak");
            let texels: usize = cpu.pages.iter().map(|p| p.sums.len()).sum();
            let differing = differing_texels(&cpu, &dev);
            eprintln!("{backend:?}: {differing} of {texels} texels differ from the CPU twin");
            if exact {
                assert_eq!(
                    differing, 0,
                    "{backend:?}: {differing} of {texels} texels differ"
                );
                // The device returns to zero exactly.
                gpu.accumulate(&mut dev, &atlas, &batch(&ls, -1, &new), &settings)
                    .unwrap();
                assert!(dev.is_zero());
            } else {
                assert!(diff < 1e-9, "{backend:?} differs by {diff:e} of the peak");
            }
            ran += 1;
        }
    }
    if ran == 0 {
        eprintln!("no wgpu adapter on this machine: device check skipped");
    }
}

/// Each light kind alone, unoccluded or with one-point visibility: the device equals the
/// CPU twin bit for bit on Vulkan.
#[test]
fn each_light_kind_is_bit_identical_on_vulkan() {
    let Some(gpu) = accumulator(wgpu::Backends::VULKAN) else {
        return;
    };
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 12.0);
    let epoch = Epoch::of_state(state);
    for (k, light) in lights().into_iter().enumerate() {
        let samples = if matches!(light, VirtualLight::Disk { .. }) {
            1
        } else {
            4
        };
        let settings = AccumulateSettings {
            shadow_samples: samples,
            ..Default::default()
        };
        let mut cpu = Lightmap::new(&atlas, scale_for_flux(1e4));
        accumulate(
            &mut cpu,
            &atlas,
            &batch(std::slice::from_ref(&light), 1, &epoch),
            &settings,
        );
        let mut dev = Lightmap::new(&atlas, scale_for_flux(1e4));
        gpu.accumulate(
            &mut dev,
            &atlas,
            &batch(std::slice::from_ref(&light), 1, &epoch),
            &settings,
        )
        .unwrap();
        assert!(!cpu.is_zero(), "light {k} lit nothing");
        for (a, b) in cpu.pages.iter().zip(&dev.pages) {
            let bad = a.sums.iter().zip(&b.sums).filter(|(x, y)| x != y).count();
            assert_eq!(bad, 0, "light {k}: {bad} texels differ");
        }
    }
}

/// Epoch geometry stays on the device while a handle to the epoch lives and is freed after
/// the last one goes.
#[test]
fn device_epochs_are_freed_with_their_last_handle() {
    let Some(gpu) = accumulator(wgpu::Backends::VULKAN) else {
        return;
    };
    let mut scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 4.0);
    let first = Epoch::of_state(state);
    let settings = AccumulateSettings {
        shadow_samples: 1,
        ..Default::default()
    };
    let mut lm = Lightmap::new(&atlas, scale_for_flux(1e4));
    let ls = lights();
    gpu.accumulate(&mut lm, &atlas, &batch(&ls[..1], 1, &first), &settings)
        .unwrap();
    assert_eq!(gpu.device_epochs().len(), 1);
    let moved = scene
        .apply(&Edit::MoveObject {
            object: ObjectId(6).into(),
            transform: Transform {
                translation: [0.1, 0.3, 0.2],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [1.0, 1.0, 1.0],
            },
        })
        .unwrap();
    let second = Epoch::of_state(moved);
    let mut change = batch(&ls[..1], -1, &first);
    change.extend(batch(&ls[..1], 1, &second));
    gpu.accumulate(&mut lm, &atlas, &change, &settings).unwrap();
    let held = gpu.device_epochs();
    assert_eq!(held.len(), 2, "{held:?}");
    assert!(held.iter().all(|(_, bytes)| *bytes > 0));
    // The scene and the batch let go of the first epoch: the next accumulation frees it.
    drop(change);
    drop(first);
    drop(scene);
    gpu.accumulate(&mut lm, &atlas, &batch(&ls[..1], -1, &second), &settings)
        .unwrap();
    let held = gpu.device_epochs();
    assert_eq!(held.len(), 1, "{held:?}");
    assert_eq!(held[0].0, second.state.epoch);
    assert!(lm.is_zero());
}

/// Small office settings (as tests/locality.rs): a bake of a few seconds on lavapipe.
fn office_settings() -> kiln::settings::BakeSettings {
    let mut s = kiln::settings::BakeSettings::default();
    s.atlas.texels_per_metre = 2.5;
    s.paths.paths = 4_000;
    s.clusters.budget = 96;
    s.accumulate.shadow_samples = 16;
    s
}

/// Steps an engine to convergence and sums its reports' counters: (pairs evaluated, pairs
/// culled, differential updates, lights re-powered).
fn converge(engine: &mut kiln::engine::Engine) -> [u64; 4] {
    let budget = kiln::engine::StepBudget {
        paths: 1 << 14,
        updates: 32,
    };
    let mut counts = [0; 4];
    for _ in 0..10_000 {
        let r = engine.step(budget).unwrap();
        counts[0] += r.texel_light_evaluations;
        counts[1] += r.texel_light_culled;
        counts[2] += r.differential_updates;
        counts[3] += r.relit_lights;
        if r.converged {
            return counts;
        }
    }
    panic!("no convergence");
}

/// The engine on the device (lavapipe) culls, re-powers in one evaluation and moves lights
/// by differential re-evaluation as the CPU twin does: after a desk move and an intensity
/// edit in one room of the office it holds the CPU engine's bits, and a fresh bake's, having
/// evaluated the same pairs; each edit's work is a fraction of the bake's.
#[test]
fn the_device_engine_edits_locally_and_ends_on_the_cpu_bits() {
    use kiln::accumulate::Backend;
    use kiln::engine::Engine;
    let Some(gpu) = accumulator(wgpu::Backends::VULKAN) else {
        return;
    };
    let scene = demo::office(2);
    let mut dev = Engine::new(
        scene.clone(),
        office_settings(),
        Backend::Gpu(std::sync::Arc::new(gpu)),
    )
    .unwrap();
    let mut cpu = Engine::new(scene.clone(), office_settings(), Backend::Cpu).unwrap();
    let bake = converge(&mut dev);
    converge(&mut cpu);
    assert!(bake[1] > 0, "the device bake culled nothing: {bake:?}");
    let desk = scene
        .current()
        .objects
        .iter()
        .find(|(_, o)| o.name == "desk_1")
        .map(|(id, _)| *id)
        .unwrap();
    let mut at = scene.current().objects[&desk].transform.translation;
    at[0] -= 0.6;
    at[2] += 0.3;
    let edits: [Edit; 2] = [
        serde_json::from_str(&format!(
            r#"{{"edit":"move_object","object":{},"transform":{{"translation":[{},{},{}]}}}}"#,
            desk.0, at[0], at[1], at[2]
        ))
        .unwrap(),
        serde_json::from_str(
            r#"{"edit":"modify_light","light":1,"change":{"intensity":{"candela":60.0}}}"#,
        )
        .unwrap(),
    ];
    let mut work = [0u64; 4];
    for e in &edits {
        dev.apply(e).unwrap();
        cpu.apply(e).unwrap();
        let c = converge(&mut dev);
        let c_cpu = converge(&mut cpu);
        eprintln!("{e:?}: device {c:?}, cpu {c_cpu:?} (evaluated, culled, differential, relit)");
        // The device evaluates exactly the pairs the twin does: culled, differential and
        // re-powered alike (records carried through the move make the intensity edit cheap).
        assert_eq!(c, c_cpu, "after {e:?}");
        assert!(
            c[0] * 3 < bake[0],
            "{e:?} evaluated {} pairs, the bake {}",
            c[0],
            bake[0]
        );
        for k in 0..4 {
            work[k] += c[k];
        }
        let differing: usize = dev
            .lightmap()
            .pages
            .iter()
            .zip(&cpu.lightmap().pages)
            .map(|(a, b)| a.sums.iter().zip(&b.sums).filter(|(x, y)| x != y).count())
            .sum();
        assert_eq!(
            differing, 0,
            "after {e:?} {differing} texels differ from the CPU engine"
        );
    }
    let mut fresh = Engine::with_layout(
        cpu.scene().clone(),
        cpu.layout(),
        office_settings(),
        Backend::Cpu,
    )
    .unwrap();
    converge(&mut fresh);
    assert_eq!(dev.lightmap().pages.len(), fresh.lightmap().pages.len());
    for (a, b) in dev.lightmap().pages.iter().zip(&fresh.lightmap().pages) {
        assert!(
            a.sums == b.sums,
            "the device engine does not end on a fresh bake"
        );
    }
    eprintln!("device: bake {bake:?}, edits {work:?} (evaluated, culled, differential, relit)");
    assert!(work[2] > 0, "no light moved by differential on the device");
    assert!(work[3] > 0, "no light re-powered on the device");
}

/// The differential on the device, visibility first, against its twin: after moving the
/// tall box, with and without records of the lights, the same bits, the same pairs looked
/// at and the same revisits (what carries the records into the new epoch).
#[test]
fn the_device_differential_matches_its_twin() {
    use kiln::accumulate::{accumulate_differential, accumulate_recording};
    let Some(gpu) = accumulator(wgpu::Backends::VULKAN) else {
        return;
    };
    let mut scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 12.0);
    let old = Epoch::of_state(state);
    let new = Epoch::of_state(
        scene
            .apply(&Edit::MoveObject {
                object: ObjectId(5).into(),
                transform: Transform {
                    translation: [0.2, 0.6, 0.3],
                    rotation: [0.0, 0.38, 0.0, 0.925],
                    scale: [1.0, 1.0, 1.0],
                },
            })
            .unwrap(),
    );
    let ls = lights();
    let settings = AccumulateSettings {
        shadow_samples: 16,
        ..Default::default()
    };
    let mut base = Lightmap::new(&atlas, scale_for_flux(1e4));
    let (_, before) = accumulate_recording(
        &mut base,
        &atlas,
        &batch(&ls, 1, &old),
        &settings,
        &vec![true; ls.len()],
    );
    let budget = kiln::accumulate::contribution::ContributionBudget::new(1 << 30);
    let recorded: Vec<_> = before
        .into_iter()
        .map(|p| budget.admit(p).unwrap())
        .collect();
    let with: Vec<_> = recorded.iter().map(|r| Some(r.as_ref())).collect();
    for priors in [vec![None; ls.len()], with] {
        let mut cpu = base.clone();
        let (cs, cr) =
            accumulate_differential(&mut cpu, &atlas, &ls, &priors, &old, &new, &settings);
        let mut dev = base.clone();
        let (ds, dr) = gpu
            .accumulate_differential(&mut dev, &atlas, &ls, &priors, &old, &new, &settings, false)
            .unwrap();
        let differing = differing_texels(&cpu, &dev);
        assert_eq!(differing, 0, "{differing} texels differ from the twin");
        assert_eq!(cs.done.evaluations, ds.done.evaluations);
        assert!(cs.done.evaluations < cs.full_evaluations / 2, "{cs:?}");
        let sorted = |mut r: kiln::accumulate::contribution::Revisit| {
            for (_, t) in &mut r.terms {
                t.sort_by_key(|t| t.texel);
            }
            r
        };
        for (k, (c, d)) in cr.into_iter().zip(dr).enumerate() {
            assert!(sorted(c) == sorted(d), "light {k}: the revisits differ");
        }
    }
}

/// Re-powering in one evaluation on the device equals its twin: the same bits, pairs and
/// recorded terms for every light kind, each given another power.
#[test]
fn device_relighting_matches_its_twin() {
    use kiln::accumulate::accumulate_relit;
    let Some(gpu) = accumulator(wgpu::Backends::VULKAN) else {
        return;
    };
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 12.0);
    let epoch = Epoch::of_state(state);
    let settings = AccumulateSettings {
        shadow_samples: 4,
        ..Default::default()
    };
    let repowered = |l: &VirtualLight| {
        let mut l = l.clone();
        match &mut l {
            VirtualLight::Point { intensity, .. } => *intensity *= Vec3::new(0.5, 2.0, 1.5),
            VirtualLight::Directional { illuminance, .. } => *illuminance *= 0.25,
            VirtualLight::Polygon { radiance, .. } | VirtualLight::Disk { radiance, .. } => {
                *radiance *= Vec3::new(3.0, 1.0, 0.5)
            }
        }
        l
    };
    let ls = lights();
    let pairs: Vec<(VirtualLight, VirtualLight)> =
        ls.iter().map(|l| (l.clone(), repowered(l))).collect();
    let record = vec![true; pairs.len()];
    let mut base = Lightmap::new(&atlas, scale_for_flux(1e4));
    accumulate(&mut base, &atlas, &batch(&ls, 1, &epoch), &settings);
    let mut cpu = base.clone();
    let (cs, ct) = accumulate_relit(&mut cpu, &atlas, &pairs, &epoch, &settings, &record);
    let mut dev = base.clone();
    let (ds, dt) = gpu
        .accumulate_relit(&mut dev, &atlas, &pairs, &epoch, &settings, &record)
        .unwrap();
    assert!(cpu
        .pages
        .iter()
        .zip(&base.pages)
        .any(|(a, b)| a.sums != b.sums));
    for (a, b) in cpu.pages.iter().zip(&dev.pages) {
        let bad = a.sums.iter().zip(&b.sums).filter(|(x, y)| x != y).count();
        assert_eq!(bad, 0, "{bad} texels differ from the twin");
    }
    assert_eq!((cs.culled, cs.evaluations > 0), (ds.culled, true));
    let sorted = |mut pages: Vec<(u32, Vec<kiln::accumulate::contribution::Term>)>| {
        for (_, t) in &mut pages {
            t.sort_by_key(|t| t.texel);
        }
        pages
    };
    for (k, (c, d)) in ct.into_iter().zip(dt).enumerate() {
        assert!(
            sorted(c) == sorted(d),
            "light {k}: the recorded terms differ"
        );
    }
}
