//! Accumulation benchmark (CPU backend): texel-light evaluations per second against texels
//! and triangles (warehouse at several sizes, 16 point lights per batch), and what shadow
//! samples cost and buy: S = 1, 4, 16, 64 for a Lambertian rectangle light above a floor
//! with a box casting a penumbra, error against S = 1024. Prints tables and writes
//! `target/bench/accumulate.csv` and `target/bench/shadow_samples.csv`.
//! Run: `cargo bench --bench accumulate`.

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::gpu::GpuAccumulator;
use kiln::accumulate::{accumulate, AccumulateSettings, BatchEntry, Epoch};
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::lightmap::{scale_for_flux, Lightmap};
use kiln::scene::demo::{self, box_mesh, quad_mesh, SceneBuilder};
use kiln::scene::light::EmissionProfile;
use kiln::scene::Material;
use kiln::virtual_light::VirtualLight;
use std::time::Instant;

fn main() {
    let benchmarking = std::env::args().any(|a| a == "--bench");
    let sizes: &[u32] = if benchmarking { &[2, 4, 8] } else { &[1] };
    let densities: &[f32] = if benchmarking { &[2.0, 4.0] } else { &[1.0] };
    // Devices: the CPU twin, then every wgpu backend that has an adapter here (pipelines
    // compiled before timing).
    let mut devices: Vec<(String, Option<GpuAccumulator>)> = vec![("cpu".into(), None)];
    for (name, backends) in [
        ("vulkan", wgpu::Backends::VULKAN),
        ("gl", wgpu::Backends::GL),
    ] {
        match GpuAccumulator::new(backends) {
            Ok(g) => devices.push((format!("{name}:{}", g.device.info.name), Some(g))),
            Err(e) => eprintln!("{name}: {e}"),
        }
    }
    let mut csv = String::from(
        "device,size,triangles,texels_per_metre,texels,lights,evaluations,seconds,evaluations_per_s\n",
    );
    println!(
        "{:>28} {:>4} {:>9} {:>6} {:>9} {:>6} {:>12} {:>8} {:>12}",
        "device", "size", "tris", "tx/m", "texels", "lights", "evaluations", "s", "evals/s"
    );
    for &size in sizes {
        for &density in densities {
            let scene = demo::warehouse(size);
            let state = scene.current().clone();
            let atlas = Atlas::build(
                &state,
                &AtlasSettings {
                    texels_per_metre: density,
                    validity_rays: 0,
                    ..AtlasSettings::default()
                },
                None,
            )
            .unwrap();
            let texels: usize = atlas
                .pages
                .iter()
                .map(|p| p.texels.iter().flatten().count())
                .sum();
            let epoch = Epoch::of_state(state.clone());
            let b = state.bounds();
            let lights: Vec<BatchEntry> = (0..16)
                .map(|i| {
                    let f = |k: u32| ((i * 7919 + k * 104729) % 1000) as f32 / 1000.0;
                    BatchEntry {
                        light: VirtualLight::Point {
                            position: b.min + (b.max - b.min) * Vec3::new(f(1), 0.9, f(2)),
                            rotation: Quat::IDENTITY,
                            profile: EmissionProfile::Isotropic,
                            intensity: Vec3::splat(100.0),
                            min_distance: 0.0,
                            range: None,
                        },
                        sign: 1,
                        epoch: epoch.clone(),
                    }
                })
                .collect();
            for (device, gpu) in &devices {
                let mut lm = Lightmap::new(&atlas, scale_for_flux(1e5));
                let settings = AccumulateSettings {
                    shadow_samples: 1,
                    ..Default::default()
                };
                if let Some(g) = gpu {
                    // Upload the epoch once before timing, as a server holding it would.
                    g.accumulate(&mut lm, &atlas, &lights[..1], &settings)
                        .unwrap();
                    lm = Lightmap::new(&atlas, scale_for_flux(1e5));
                }
                let t = Instant::now();
                let stats = match gpu {
                    Some(g) => g.accumulate(&mut lm, &atlas, &lights, &settings).unwrap(),
                    None => accumulate(&mut lm, &atlas, &lights, &settings),
                };
                let s = t.elapsed().as_secs_f64();
                let row = [
                    device.clone(),
                    size.to_string(),
                    state.triangle_count().to_string(),
                    density.to_string(),
                    texels.to_string(),
                    lights.len().to_string(),
                    stats.evaluations.to_string(),
                    format!("{s:.3}"),
                    format!("{:.0}", stats.evaluations as f64 / s),
                ];
                println!(
                    "{:>28} {:>4} {:>9} {:>6} {:>9} {:>6} {:>12} {:>8} {:>12}",
                    row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8]
                );
                csv.push_str(&row.join(","));
                csv.push('\n');
            }
        }
    }

    // Shadow samples: a 1 m × 0.5 m panel 2 m above a floor, a box between them.
    let mut b = SceneBuilder::default();
    let grey = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-2.0, 0.0, -2.0),
        Vec3::new(0.0, 0.0, 4.0),
        Vec3::new(4.0, 0.0, 0.0),
    ));
    b.object("floor", floor, Affine3A::IDENTITY, vec![grey]);
    let blocker = b.mesh(box_mesh("blocker", Vec3::new(0.6, 0.1, 0.6), false));
    b.object(
        "blocker",
        blocker,
        Affine3A::from_translation(Vec3::new(0.2, 1.0, 0.0)),
        vec![grey],
    );
    let scene = b.finish();
    let state = scene.current().clone();
    let density = if benchmarking { 16.0 } else { 4.0 };
    let atlas = Atlas::build(
        &state,
        &AtlasSettings {
            texels_per_metre: density,
            validity_rays: 0,
            ..AtlasSettings::default()
        },
        None,
    )
    .unwrap();
    let epoch = Epoch::of_state(state);
    let panel = VirtualLight::Polygon {
        vertices: vec![
            Vec3::new(-0.5, 2.0, -0.25),
            Vec3::new(0.5, 2.0, -0.25),
            Vec3::new(0.5, 2.0, 0.25),
            Vec3::new(-0.5, 2.0, 0.25),
        ],
        normal: Vec3::NEG_Y,
        radiance: Vec3::splat(1000.0),
        shadow_points: Default::default(),
    };
    let bake = |s: u32| {
        let mut lm = Lightmap::new(&atlas, scale_for_flux(1e5));
        let t = Instant::now();
        accumulate(
            &mut lm,
            &atlas,
            &[BatchEntry {
                light: panel.clone(),
                sign: 1,
                epoch: epoch.clone(),
            }],
            &AccumulateSettings {
                shadow_samples: s,
                ..Default::default()
            },
        );
        (lm, t.elapsed().as_secs_f64())
    };
    let (reference, _) = bake(1024);
    let floor_texels: Vec<(usize, usize)> = atlas
        .pages
        .iter()
        .enumerate()
        .flat_map(|(p, page)| {
            page.texels
                .iter()
                .enumerate()
                .filter(|(_, t)| {
                    t.as_ref()
                        .is_some_and(|t| t.object == kiln::scene::ObjectId(0))
                })
                .map(move |(i, _)| (p, i))
        })
        .collect();
    let mut shadow_csv =
        String::from("shadow_samples,seconds,rms_error_lux,relative_rms,max_error_lux\n");
    println!(
        "\n{:>4} {:>9} {:>12} {:>10} {:>12}",
        "S", "s", "RMS (lx)", "rel RMS", "max (lx)"
    );
    let mean: f64 = floor_texels
        .iter()
        .map(|&(p, i)| reference.texel(p, i)[0] as f64)
        .sum::<f64>()
        / floor_texels.len() as f64;
    for s in [1u32, 4, 16, 64] {
        let (lm, secs) = bake(s);
        let (mut sq, mut max) = (0.0f64, 0.0f64);
        for &(p, i) in &floor_texels {
            let e = (lm.texel(p, i)[0] - reference.texel(p, i)[0]) as f64;
            sq += e * e;
            max = max.max(e.abs());
        }
        let rms = (sq / floor_texels.len() as f64).sqrt();
        println!(
            "{s:>4} {secs:>9.3} {rms:>12.3} {:>10.4} {max:>12.2}",
            rms / mean
        );
        shadow_csv.push_str(&format!(
            "{s},{secs:.4},{rms:.4},{:.5},{max:.3}\n",
            rms / mean
        ));
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("accumulate.csv"), csv).unwrap();
    std::fs::write(dir.join("shadow_samples.csv"), shadow_csv).unwrap();
}
