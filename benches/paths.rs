//! Paths benchmark: paths traced per second, paths validated per second after a local move
//! (one carton shifted 30 cm), and after an intensity edit, with memory per path, on the
//! warehouse demo at two sizes and two path counts. Prints a table and writes it to
//! `target/bench/paths.csv`. Run: `cargo bench --bench paths [-- SIZES...] [--paths N,N]`.

use kiln::paths::{PathSettings, PathStore};
use kiln::scene::{demo, Edit, Intensity, LightChange, LightId, Transform};
use kiln::trace::SceneBvh;
use std::sync::Arc;
use std::time::Instant;

fn main() {
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this binary without it,
    // and then it is a quick smoke run.
    let args: Vec<String> = std::env::args().skip(1).collect();
    let benchmarking = args.iter().any(|a| a == "--bench");
    let paths_flag = args.iter().position(|a| a == "--paths");
    let sizes: Vec<u32> = args
        .iter()
        .enumerate()
        .filter(|(i, _)| paths_flag.is_none_or(|p| *i != p + 1))
        .filter_map(|(_, a)| a.parse().ok())
        .collect();
    let path_counts: Vec<u32> = paths_flag
        .and_then(|i| args.get(i + 1))
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| {
            if benchmarking {
                vec![100_000, 1_000_000]
            } else {
                vec![5_000]
            }
        });
    let sizes = match (sizes.is_empty(), benchmarking) {
        (false, _) => sizes,
        (true, true) => vec![4, 16],
        (true, false) => vec![1],
    };
    let header = "size,triangles,lights,paths,vpls,bounces,trace_s,traced_paths_per_s,bytes_per_path,bytes_per_vpl,move_validate_s,move_validated_paths_per_s,move_retraced,move_segments_tested,intensity_s,intensity_rays";
    let mut csv = format!("{header}\n");
    println!(
        "{:>4} {:>9} {:>6} {:>8} {:>9} {:>3} {:>8} {:>10} {:>6} {:>6} {:>8} {:>11} {:>8} {:>9} {:>8} {:>5}",
        "size", "tris", "lights", "paths", "vpls", "B", "trace s", "traced/s", "B/path", "B/vpl",
        "move s", "validated/s", "retraced", "seg tests", "int s", "rays"
    );
    for &size in &sizes {
        for &paths in &path_counts {
            let mut scene = demo::warehouse(size);
            let state = scene.current().clone();
            let bvh = Arc::new(SceneBvh::build(&state, None));
            let settings = PathSettings {
                paths,
                ..PathSettings::default()
            };
            let t0 = Instant::now();
            let mut store = PathStore::trace(state.clone(), bvh, settings);
            let trace_s = t0.elapsed().as_secs_f64();
            let total = store.path_count();
            let memory = store.memory();
            let bytes = memory.path_bytes + memory.vertex_bytes + memory.link_bytes;

            // A local move: the carton nearest the hall's centre, 30 cm sideways.
            let (&carton, object) = state
                .objects
                .iter()
                .filter(|(_, o)| {
                    state
                        .objects
                        .values()
                        .next()
                        .is_some_and(|h| h.mesh != o.mesh)
                })
                .min_by(|a, b| {
                    let d = |o: &kiln::scene::Object| o.transform.translation.length();
                    d(a.1).total_cmp(&d(b.1))
                })
                .unwrap();
            let (scale, rotation, translation) = object.transform.to_scale_rotation_translation();
            let moved = scene
                .apply(&Edit::MoveObject {
                    object: carton.into(),
                    transform: Transform {
                        translation: (translation + glam::Vec3::new(0.3, 0.0, 0.0)).to_array(),
                        rotation: rotation.to_array(),
                        scale: scale.to_array(),
                    },
                })
                .unwrap();
            let before = store.counters();
            let t1 = Instant::now();
            store.update_scene(moved);
            store.validate_all();
            let move_s = t1.elapsed().as_secs_f64();
            let after = store.counters();

            let light = *state.lights.keys().next().unwrap();
            let dimmed = scene
                .apply(&Edit::ModifyLight {
                    light: LightId(light.0).into(),
                    change: LightChange {
                        intensity: Some(Intensity::Lumens(1234.0)),
                        ..Default::default()
                    },
                })
                .unwrap();
            let t2 = Instant::now();
            store.update_scene(dimmed);
            store.validate_all();
            let intensity_s = t2.elapsed().as_secs_f64();
            let intensity_rays = store.counters().rays() - after.rays();

            let row = [
                size.to_string(),
                state.triangle_count().to_string(),
                state.lights.len().to_string(),
                total.to_string(),
                memory.vpls.to_string(),
                store.bounces().to_string(),
                format!("{trace_s:.3}"),
                format!("{:.0}", total as f64 / trace_s),
                format!("{:.1}", bytes as f64 / total as f64),
                format!("{}", std::mem::size_of::<kiln::paths::Vertex>()),
                format!("{move_s:.3}"),
                format!("{:.0}", total as f64 / move_s),
                (after.paths_retraced - before.paths_retraced).to_string(),
                (after.segments_tested - before.segments_tested).to_string(),
                format!("{intensity_s:.3}"),
                intensity_rays.to_string(),
            ];
            csv.push_str(&row.join(","));
            csv.push('\n');
            println!(
                "{:>4} {:>9} {:>6} {:>8} {:>9} {:>3} {:>8} {:>10} {:>6} {:>6} {:>8} {:>11} {:>8} {:>9} {:>8} {:>5}",
                row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8], row[9],
                row[10], row[11], row[12], row[13], row[14], row[15]
            );
        }
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("paths.csv"), csv).unwrap();
}
