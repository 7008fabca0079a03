//! Clustering benchmark on the VPLs of the warehouse's traced paths: octree build
//! (inserting every VPL), balancing to the budget, per-cell clustering of every selected
//! node into virtual lights, and after moving 1% of the VPLs (those in one corner of the
//! hall, shifted 20 cm) the incremental apply plus rebalance. Prints a table and writes
//! `target/bench/clusters.csv`. Run: `cargo bench --bench clusters [-- VPLS,VPLS] [--budget N]`.

use kiln::cluster::octree::root_cube;
use kiln::cluster::{ClusterSettings, Clusters};
use kiln::paths::{PathSettings, PathStore, VplDelta};
use kiln::scene::demo;
use kiln::trace::SceneBvh;
use std::sync::Arc;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let benchmarking = args.iter().any(|a| a == "--bench");
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let targets: Vec<u32> = args
        .iter()
        .find(|a| a.contains(',') || a.parse::<u32>().is_ok())
        .filter(|a| flag("--budget").as_deref() != Some(a.as_str()))
        .map(|a| a.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| {
            if benchmarking {
                vec![100_000, 1_000_000]
            } else {
                vec![5_000]
            }
        });
    let budgets: Vec<usize> = flag("--budget")
        .map(|b| b.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| {
            if benchmarking {
                vec![1_024, 16_384]
            } else {
                vec![256]
            }
        });
    let mut csv = String::from("vpls,budget,octree_nodes,build_s,balance_s,lights_s,lights,lights_per_node,moved_vpls,move_apply_s,move_balance_s,move_changes,move_operations\n");
    println!(
        "{:>8} {:>7} {:>8} {:>8} {:>9} {:>8} {:>8} {:>9} {:>7} {:>9} {:>10} {:>8} {:>5}",
        "vpls",
        "budget",
        "nodes",
        "build s",
        "balance s",
        "lights s",
        "lights",
        "per node",
        "moved",
        "apply s",
        "rebalance",
        "changes",
        "ops"
    );
    for &target in &targets {
        let scene = demo::warehouse(8);
        let state = scene.current().clone();
        let bvh = Arc::new(SceneBvh::build(&state, None));
        let paths = (target as f64 / 1.8).ceil() as u32;
        let store = PathStore::trace(
            state.clone(),
            bvh,
            PathSettings {
                paths,
                ..PathSettings::default()
            },
        );
        let vpls: Vec<_> = store.vpls().collect();
        let b = state.bounds();
        let (root_min, root_size) = root_cube(b.min, b.max);
        // The 1% of VPLs nearest the hall's minimum corner, moved 20 cm along x.
        let mut by_corner: Vec<usize> = (0..vpls.len()).collect();
        by_corner.sort_by(|&i, &j| {
            (vpls[i].position - b.min)
                .length_squared()
                .total_cmp(&(vpls[j].position - b.min).length_squared())
        });
        let moved: Vec<usize> = by_corner[..vpls.len() / 100].to_vec();
        for &budget in &budgets {
            let settings = ClusterSettings {
                budget,
                ..ClusterSettings::default()
            };
            let energy = store.allocation().energy_per_path;
            let t0 = Instant::now();
            let mut clusters = Clusters::new(root_min, root_size, energy, settings);
            let adds: Vec<VplDelta> = vpls.iter().map(|v| VplDelta::Added(*v)).collect();
            clusters.apply(&adds).unwrap();
            let build = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            clusters.balance(usize::MAX);
            let balance = t1.elapsed().as_secs_f64();
            let t2 = Instant::now();
            let selected: Vec<_> = clusters.selected().iter().copied().collect();
            let lights: usize = {
                use rayon::prelude::*;
                selected
                    .par_iter()
                    .map(|&n| clusters.lights(n, store.state().as_ref()).len())
                    .sum()
            };
            let lights_s = t2.elapsed().as_secs_f64();
            let mut deltas = Vec::new();
            for &i in &moved {
                let mut v = vpls[i];
                deltas.push(VplDelta::Removed(v));
                v.position.x += 0.2;
                deltas.push(VplDelta::Added(v));
            }
            let t3 = Instant::now();
            let structure = clusters.apply(&deltas).unwrap();
            let apply = t3.elapsed().as_secs_f64();
            let t4 = Instant::now();
            let r = clusters.balance(usize::MAX);
            let rebalance = t4.elapsed().as_secs_f64();
            let row = [
                vpls.len().to_string(),
                budget.to_string(),
                clusters.octree().node_count().to_string(),
                format!("{build:.3}"),
                format!("{balance:.3}"),
                format!("{lights_s:.3}"),
                lights.to_string(),
                format!("{:.2}", lights as f64 / selected.len().max(1) as f64),
                moved.len().to_string(),
                format!("{apply:.4}"),
                format!("{rebalance:.4}"),
                (structure.len() + r.changes.len()).to_string(),
                (r.refines + r.merges).to_string(),
            ];
            csv.push_str(&row.join(","));
            csv.push('\n');
            println!(
                "{:>8} {:>7} {:>8} {:>8} {:>9} {:>8} {:>8} {:>9} {:>7} {:>9} {:>10} {:>8} {:>5}",
                row[0],
                row[1],
                row[2],
                row[3],
                row[4],
                row[5],
                row[6],
                row[7],
                row[8],
                row[9],
                row[10],
                row[11],
                row[12]
            );
        }
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("clusters.csv"), csv).unwrap();
}
