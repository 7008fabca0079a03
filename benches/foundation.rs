//! Foundation benchmark: BVH build time (top level over instances, and one BVH over all
//! triangles flattened), CPU rays/s (closest and any hit) and atlas
//! generation time (layout, and the validity rays on top) on the warehouse demo at three sizes. Prints a table and writes it to
//! `target/bench/foundation.csv`. Run: `cargo bench --bench foundation [-- SIZES...]`.

use glam::Vec3;
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::scene::demo;
use kiln::trace::{MeshBvh, Ray, SceneBvh};
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this binary without it,
    // and then it is a quick smoke run on the smallest warehouse only.
    let args: Vec<String> = std::env::args().skip(1).collect();
    let benchmarking = args.iter().any(|a| a == "--bench");
    let sizes: Vec<u32> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let sizes = match (sizes.is_empty(), benchmarking) {
        (false, _) => sizes,
        (true, true) => vec![4, 16, 60],
        (true, false) => vec![1],
    };
    let ray_count = if benchmarking { 400_000 } else { 2_000 };
    let mut csv = String::from("size,triangles,objects,tlas_build_s,flat_bvh_build_s,closest_rays_per_s,any_rays_per_s,atlas_s,validity_s,atlas_texels,atlas_pages,atlas_charts\n");
    println!(
        "{:>5} {:>10} {:>8} {:>9} {:>9} {:>14} {:>14} {:>9} {:>9} {:>11} {:>6} {:>8}",
        "size",
        "triangles",
        "objects",
        "tlas (s)",
        "flat (s)",
        "closest rays/s",
        "any rays/s",
        "atlas (s)",
        "valid (s)",
        "texels",
        "pages",
        "charts"
    );
    for size in sizes {
        let scene = demo::warehouse(size);
        let state = scene.current();
        let t0 = Instant::now();
        let bvh = SceneBvh::build(state, None);
        let build = t0.elapsed().as_secs_f64();
        // The same triangles as one mesh: what building a BVH over that many triangles costs
        // when nothing is instanced.
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for o in state.objects.values() {
            let m = &state.meshes[&o.mesh];
            let base = positions.len() as u32;
            positions.extend(m.positions.iter().map(|&p| o.transform.transform_point3(p)));
            triangles.extend(m.triangles.iter().map(|t| t.map(|i| i + base)));
        }
        let tf = Instant::now();
        std::hint::black_box(MeshBvh::build(&positions, &triangles));
        let flat_build = tf.elapsed().as_secs_f64();
        let b = state.bounds();
        // Deterministic rays from points inside the hall in spread-out directions.
        let n = ray_count;
        let rays: Vec<Ray> = (0..n)
            .map(|i| {
                let f =
                    |k: u32| ((i as u64 * 2654435761 + k as u64 * 40503) % 10007) as f32 / 10007.0;
                let o = b.min + (b.max - b.min) * Vec3::new(f(1), f(2) * 0.9 + 0.05, f(3));
                let d = Vec3::new(f(4) - 0.5, f(5) - 0.5, f(6) - 0.5).normalize_or(Vec3::Y);
                Ray::new(o, d, f32::INFINITY)
            })
            .collect();
        let t1 = Instant::now();
        let hits = rays
            .par_iter()
            .filter(|r| bvh.closest_hit(r).is_some())
            .count();
        let closest = n as f64 / t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let blocked = rays
            .par_iter()
            .filter(|r| bvh.any_hit(&Ray { t_max: 5.0, ..**r }))
            .count();
        let any = n as f64 / t2.elapsed().as_secs_f64();
        // Size 60 needs ~78 M texels at 8 texels/m (≈ 3.4 GB of texel records).
        let layout = AtlasSettings {
            texels_per_metre: 8.0,
            max_texels: 128 << 20,
            validity_rays: 0,
            ..AtlasSettings::default()
        };
        let t3 = Instant::now();
        let atlas = Atlas::build(state, &layout, None).expect("atlas");
        let atlas_s = t3.elapsed().as_secs_f64();
        let t4 = Instant::now();
        std::hint::black_box(
            Atlas::build(
                state,
                &AtlasSettings {
                    validity_rays: 16,
                    ..layout.clone()
                },
                Some(&bvh),
            )
            .expect("atlas"),
        );
        let validity_s = t4.elapsed().as_secs_f64() - atlas_s;
        std::hint::black_box((hits, blocked));
        println!(
            "{size:>5} {:>10} {:>8} {build:>9.3} {flat_build:>9.3} {closest:>14.0} {any:>14.0} {atlas_s:>9.2} {validity_s:>9.2} {:>11} {:>6} {:>8}",
            state.triangle_count(),
            state.objects.len(),
            atlas.stats.used_texels,
            atlas.stats.pages,
            atlas.stats.charts
        );
        csv += &format!(
            "{size},{},{},{build},{closest},{any},{atlas_s},{},{},{}\n",
            state.triangle_count(),
            state.objects.len(),
            atlas.stats.used_texels,
            atlas.stats.pages,
            atlas.stats.charts
        );
    }
    if !benchmarking {
        return;
    }
    std::fs::create_dir_all("target/bench").ok();
    std::fs::write("target/bench/foundation.csv", csv).expect("write csv");
    println!(
        "wrote target/bench/foundation.csv ({} threads)",
        rayon::current_num_threads()
    );
}
