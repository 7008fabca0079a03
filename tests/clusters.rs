//! Virtual lights: the exact incremental octree, per-cell plane detection, energy
//! conservation, and Refine/Merge balancing that terminates at an order-independent fixed
//! point.

use glam::{DVec3, Vec3};
use kiln::cluster::balance::ChangeKind;
use kiln::cluster::octree::root_cube;
use kiln::cluster::similarity::cluster_cell;
use kiln::cluster::{
    ClusterSettings, Clusters, NoSurfaces, NodeRef, OctreeSettings, SimilaritySettings, Surfaces,
};
use kiln::paths::{Continuation, EmitterId, PathRef, PathSettings, PathStore, Vpl, VplDelta};
use kiln::scene::{demo, LightId, ObjectId};
use kiln::trace::SceneBvh;
use kiln::virtual_light::{polygon_area, VirtualLight};
use std::collections::BTreeSet;
use std::sync::Arc;

/// A small deterministic generator (tests must not depend on an RNG crate's stream).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }
}

fn vpl(i: u32, position: Vec3, normal: Vec3, flux: f32, rng: &mut Lcg) -> Vpl {
    let continuation = match i % 3 {
        0 => Continuation::Escaped,
        1 => Continuation::Hit {
            distance: 0.5 + rng.next() * 3.0,
            albedo: rng.next(),
        },
        _ => Continuation::NotScattered,
    };
    Vpl {
        path: PathRef {
            emitter: EmitterId::Light(LightId(i % 5)),
            path: i,
        },
        bounce: (i % 3) as u8,
        position,
        normal,
        flux: Vec3::new(flux, flux * 0.8, flux * 0.6),
        reflectance: 0.4 + 0.5 * rng.next(),
        object: kiln::scene::ObjectId(i % 7),
        triangle: i,
        continuation,
    }
}

/// VPLs on the walls and floor of a 10 m room, with a few on a box.
fn room_vpls(count: u32, seed: u64) -> Vec<Vpl> {
    let mut rng = Lcg(seed);
    (0..count)
        .map(|i| {
            let (u, v) = (rng.next() * 10.0, rng.next() * 10.0);
            let (p, n) = match i % 4 {
                0 => (Vec3::new(u, 0.0, v), Vec3::Y),
                1 => (Vec3::new(0.0, u * 0.4, v), Vec3::X),
                2 => (Vec3::new(u, v * 0.4, 0.0), Vec3::Z),
                _ => (Vec3::new(4.0 + u * 0.1, 1.0, 4.0 + v * 0.1), Vec3::Y),
            };
            vpl(i, p, n, 0.5 + rng.next(), &mut rng)
        })
        .collect()
}

fn settings(budget: usize, capacity: usize) -> ClusterSettings {
    ClusterSettings {
        octree: OctreeSettings {
            leaf_capacity: capacity,
            max_depth: 24,
        },
        similarity: SimilaritySettings::default(),
        budget,
    }
}

fn empty_clusters(s: ClusterSettings) -> Clusters {
    let (min, size) = root_cube(Vec3::splat(-0.5), Vec3::splat(10.5));
    Clusters::new(min, size, 1.0, s)
}

fn total_light_flux(c: &Clusters) -> DVec3 {
    c.selected()
        .iter()
        .flat_map(|&n| c.lights(n, &NoSurfaces))
        .map(|l| l.flux)
        .sum()
}

/// Random add/remove histories give exactly the octree built from the final VPL set, and
/// the virtual lights of any balanced selection carry exactly the VPLs' flux.
#[test]
fn incremental_octree_equals_rebuilt_and_flux_is_conserved() {
    let all = room_vpls(6_000, 7);
    let mut rng = Lcg(99);
    let mut c = empty_clusters(settings(128, 8));
    let mut present: BTreeSet<usize> = BTreeSet::new();
    for round in 0..40 {
        let mut deltas = Vec::new();
        for _ in 0..400 {
            let i = (rng.next() * all.len() as f32) as usize % all.len();
            if present.remove(&i) {
                deltas.push(VplDelta::Removed(all[i]));
            } else {
                present.insert(i);
                deltas.push(VplDelta::Added(all[i]));
            }
        }
        c.apply(&deltas).unwrap();
        let report = c.balance(usize::MAX);
        assert!(report.balanced, "round {round} did not balance");
        c.check_cover().unwrap();
        let expected: DVec3 = present.iter().map(|&i| all[i].flux.as_dvec3()).sum();
        let got = total_light_flux(&c);
        assert!(
            (got - expected).abs().max_element() <= 1e-9 * expected.max_element().max(1.0),
            "round {round}: lights {got} vs VPLs {expected}"
        );
        assert!((c.vpl_flux() - expected).abs().max_element() < 1e-6);
    }
    let mut rebuilt = empty_clusters(settings(128, 8));
    let final_set: Vec<VplDelta> = present
        .iter()
        .rev()
        .map(|&i| VplDelta::Added(all[i]))
        .collect();
    rebuilt.apply(&final_set).unwrap();
    assert!(
        c.octree().canonical() == rebuilt.octree().canonical(),
        "incremental octree differs from rebuilt"
    );
}

/// A synthetic plane patch: origin, two spanning vectors, normal.
type Plane = (Vec3, Vec3, Vec3, Vec3);

/// Synthetic cells: planes meeting in a corner, a step, a room corner — with noise in the
/// positions — give one polygon per plane; a curved patch gives disks.
#[test]
fn plane_detection_finds_the_planes_of_a_cell() {
    let s = SimilaritySettings::default();
    let cell_min = Vec3::ZERO;
    let size = 1.0;
    let mut rng = Lcg(3);
    let mut noisy =
        |p: Vec3| p + Vec3::new(rng.next() - 0.5, rng.next() - 0.5, rng.next() - 0.5) * 2e-4;
    let mut make = |planes: &[Plane], per: u32| {
        let mut out = Vec::new();
        let mut r2 = Lcg(11);
        for (k, &(origin, u, v, n)) in planes.iter().enumerate() {
            for i in 0..per {
                let p = noisy(origin + u * r2.next() + v * r2.next());
                out.push(vpl(k as u32 * 10_000 + i, p, n, 1.0, &mut r2));
            }
        }
        out.sort_by_key(|v| (v.path, v.bounce));
        out
    };
    let floor = (
        Vec3::new(0.05, 0.2, 0.05),
        Vec3::X * 0.9,
        Vec3::Z * 0.9,
        Vec3::Y,
    );
    let wall = (
        Vec3::new(0.3, 0.2, 0.05),
        Vec3::Y * 0.7,
        Vec3::Z * 0.9,
        Vec3::X,
    );
    let back = (
        Vec3::new(0.05, 0.2, 0.35),
        Vec3::X * 0.9,
        Vec3::Y * 0.7,
        Vec3::Z,
    );
    let upper = (
        Vec3::new(0.5, 0.6, 0.05),
        Vec3::X * 0.45,
        Vec3::Z * 0.9,
        Vec3::Y,
    );
    let cases: Vec<(&str, Vec<Plane>, usize)> = vec![
        ("one plane", vec![floor], 1),
        ("two walls in a corner", vec![floor, wall], 2),
        ("room corner", vec![floor, wall, back], 3),
        ("a step", vec![floor, upper], 2),
        ("four planes", vec![floor, wall, back, upper], 4),
    ];
    for (what, planes, polygons) in cases {
        let vpls = make(&planes, 200);
        let lights = cluster_cell(&vpls, cell_min, size, &s, &NoSurfaces);
        let found = lights
            .iter()
            .filter(|l| matches!(l.light, VirtualLight::Polygon { .. }))
            .count();
        assert_eq!(
            found,
            polygons,
            "{what}: {found} polygons, {} lights",
            lights.len()
        );
        assert!(lights.len() <= s.max_lights);
        // Every polygon lies on one of the planes (within the noise), inside the cell.
        for l in &lights {
            if let VirtualLight::Polygon {
                vertices, normal, ..
            } = &l.light
            {
                assert!(planes.iter().any(|(o, _, _, n)| normal.dot(*n) > 0.999
                    && vertices
                        .iter()
                        .all(|q| (q.dot(*n) - o.dot(*n)).abs() < 2e-3)));
                assert!(vertices
                    .iter()
                    .all(|q| q.cmpge(Vec3::splat(-1e-5)).all()
                        && q.cmple(Vec3::splat(1.0 + 1e-5)).all()));
            }
        }
        let flux: DVec3 = lights.iter().map(|l| l.flux).sum();
        let expected: DVec3 = vpls.iter().map(|v| v.flux.as_dvec3()).sum();
        assert!((flux - expected).abs().max_element() < 1e-9);
        // Shadow rays aim at the VPLs themselves (lifted by the ray offset), never at the
        // parts of a grown polygon or a disk that reach past the surface.
        for l in &lights {
            let (VirtualLight::Polygon { shadow_points, .. }
            | VirtualLight::Disk { shadow_points, .. }) = &l.light
            else {
                panic!("{what}: a cluster light is a polygon or a disk");
            };
            // One point per cell of each kept grid, in the cells' order.
            assert!(shadow_points.centre.is_some());
            assert_eq!(
                shadow_points.levels.len(),
                kiln::virtual_light::CLUSTER_GRIDS.len()
            );
            for (k, &grid) in kiln::virtual_light::CLUSTER_GRIDS.iter().enumerate() {
                assert_eq!(
                    shadow_points.levels[k].len(),
                    l.light.shadow_cells(grid).len(),
                    "{what}: grid {grid}"
                );
            }
            for p in shadow_points
                .centre
                .iter()
                .chain(shadow_points.levels.iter().flatten())
            {
                assert!(
                    vpls.iter().any(|v| (v.position - *p).length() < 1e-4),
                    "{what}: shadow point {p} is on no VPL"
                );
            }
        }
    }
    // More clusters than K: the K − 1 largest planes become polygons, the rest disks.
    let mut mixed = make(&[floor, wall, back, upper], 200);
    let mut r4 = Lcg(17);
    for i in 0..100 {
        let n = Vec3::new(r4.next() - 0.5, r4.next() - 0.5, 1.0).normalize();
        mixed.push(vpl(
            90_000 + i,
            Vec3::new(0.7, 0.7, 0.7) + n * 0.1,
            n,
            1.0,
            &mut r4,
        ));
    }
    let lights = cluster_cell(&mixed, cell_min, size, &s, &NoSurfaces);
    let polygons = lights
        .iter()
        .filter(|l| matches!(l.light, VirtualLight::Polygon { .. }))
        .count();
    assert_eq!((polygons, lights.len()), (s.max_lights - 1, s.max_lights));
    // A curved patch (a sphere cap) has no plane: disks only.
    let mut r3 = Lcg(5);
    let cap: Vec<Vpl> = (0..300)
        .map(|i| {
            let n = Vec3::new(r3.next() - 0.5, 1.0, r3.next() - 0.5).normalize();
            vpl(i, Vec3::splat(0.5) + n * 0.3, n, 1.0, &mut r3)
        })
        .collect();
    let lights = cluster_cell(&cap, cell_min, size, &s, &NoSurfaces);
    assert!(lights
        .iter()
        .all(|l| matches!(l.light, VirtualLight::Disk { .. })));
    assert!(!lights.is_empty() && lights.len() <= s.max_lights);
}

/// Balancing reaches its fixed point for budgets from 64 to 100k; at the fixed point every
/// refined node's effective metric is at least every selected one's.
#[test]
fn balancing_reaches_its_fixed_point_for_any_budget() {
    let vpls = room_vpls(120_000, 21);
    let mut base = empty_clusters(settings(64, 1));
    let adds: Vec<VplDelta> = vpls.iter().map(|v| VplDelta::Added(*v)).collect();
    base.apply(&adds).unwrap();
    for budget in [64usize, 1_000, 10_000, 100_000] {
        let mut c = base.clone();
        c.set_budget(budget);
        let r = c.balance(usize::MAX);
        assert!(r.balanced);
        c.check_cover().unwrap();
        let selected = c.selected().len();
        assert!(
            selected >= budget.min(80_000) && selected <= budget + 7,
            "budget {budget}: {selected} selected"
        );
        let tau = c
            .selected()
            .iter()
            .filter(|&&n| !c.children(n).is_empty())
            .map(|&n| c.effective_metric(n))
            .fold(0.0f64, f64::max);
        let mut lowest_mergeable = f64::INFINITY;
        for &n in c.refined() {
            let children = c.children(n);
            if children.iter().all(|ch| c.selected().contains(ch)) {
                let b = c.effective_metric(n);
                assert!(b >= tau, "budget {budget}: mergeable node below τ");
                lowest_mergeable = lowest_mergeable.min(b);
            }
        }
        // How sharp the cut is: the cheapest merge costs this factor above the largest
        // selected metric.
        if tau > 0.0 {
            let factor = lowest_mergeable / tau;
            assert!(factor >= 1.0 && factor.is_finite());
            eprintln!("budget {budget}: {selected} selected, τ = {tau:.3e}, cheapest merge at {factor:.2} τ");
        }
    }
}

/// 10^4 random edit rounds: each balances to a fixed point (no cycle: Algorithm 1 ends
/// within its proven bound of two operations per node) and keeps the selection a cover.
#[test]
fn no_refine_merge_cycle_in_random_edit_rounds() {
    let all = room_vpls(3_000, 5);
    let mut c = empty_clusters(settings(48, 4));
    let mut present = BTreeSet::new();
    let mut rng = Lcg(1234);
    let rounds = std::env::var("KILN_BALANCE_ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000);
    for round in 0..rounds {
        let mut deltas = Vec::new();
        for _ in 0..(1 + (rng.next() * 12.0) as usize) {
            let i = (rng.next() * all.len() as f32) as usize % all.len();
            if present.remove(&i) {
                deltas.push(VplDelta::Removed(all[i]));
            } else {
                present.insert(i);
                deltas.push(VplDelta::Added(all[i]));
            }
        }
        c.apply(&deltas).unwrap();
        let bound = 2 * c.octree().node_count() + 16;
        let r = c.balance(bound);
        assert!(
            r.balanced,
            "round {round}: not balanced within {bound} operations"
        );
        if round % 500 == 0 {
            c.check_cover().unwrap();
        }
    }
    c.check_cover().unwrap();
}

/// The same VPL set inserted in two different orders gives the same octree and, balanced
/// from the roots, the same selection.
#[test]
fn balanced_selection_does_not_depend_on_arrival_order() {
    let vpls = room_vpls(20_000, 8);
    let mut a = empty_clusters(settings(500, 8));
    let mut b = empty_clusters(settings(500, 8));
    a.apply(&vpls.iter().map(|v| VplDelta::Added(*v)).collect::<Vec<_>>())
        .unwrap();
    b.apply(
        &vpls
            .iter()
            .rev()
            .map(|v| VplDelta::Added(*v))
            .collect::<Vec<_>>(),
    )
    .unwrap();
    assert!(a.octree().canonical() == b.octree().canonical());
    a.balance(usize::MAX);
    b.balance(usize::MAX);
    let cells = |c: &Clusters| -> BTreeSet<(u8, [u32; 3])> {
        let (root_min, _) = c.octree().root();
        c.selected()
            .iter()
            .filter_map(|n| match n {
                NodeRef::Octree(id) => {
                    let node = c.octree().node(*id);
                    Some((
                        node.depth,
                        ((node.min - root_min) / node.size)
                            .round()
                            .as_uvec3()
                            .to_array(),
                    ))
                }
                _ => None,
            })
            .collect()
    };
    assert_eq!(cells(&a), cells(&b));
}

/// On a real scene: clusters from a traced path store cover every VPL and aperture, their
/// virtual lights carry the VPL and emitter flux, direct trees refine, and path edits flow
/// through as deltas.
#[test]
fn clusters_from_a_path_store() {
    let mut scene = demo::cornell();
    let state = scene.current().clone();
    let bvh = Arc::new(SceneBvh::build(&state, None));
    let mut store = PathStore::trace(
        state,
        bvh,
        PathSettings {
            paths: 4_000,
            ..PathSettings::default()
        },
    );
    let mut c = Clusters::from_store(&store, settings(256, 16)).unwrap();
    let r = c.balance(usize::MAX);
    assert!(r.balanced);
    c.check_cover().unwrap();
    assert!(
        c.selected()
            .iter()
            .any(|n| matches!(n, NodeRef::Direct(_, k) if *k > 0)),
        "the area light was never refined"
    );
    let vpl_flux: DVec3 = store.vpls().map(|v| v.flux.as_dvec3()).sum();
    let emitter_flux: DVec3 = store
        .emitter_ids()
        .map(|id| {
            let e = store.emitter(id).unwrap();
            e.chroma.as_dvec3() * e.flux
        })
        .sum();
    let got = total_light_flux(&c);
    let want = vpl_flux + emitter_flux;
    assert!(
        (got - want).abs().max_element() < 1e-6 * want.max_element(),
        "{got} vs {want}"
    );
    let lights: usize = c
        .selected()
        .iter()
        .map(|&n| c.lights(n, store.state().as_ref()).len())
        .sum();
    eprintln!(
        "{} selected nodes, {lights} virtual lights",
        c.selected().len()
    );

    // Move the short box: the path deltas keep the octree equal to one rebuilt from the
    // store's VPLs, and the balance reports the nodes that leave and enter.
    let moved = scene
        .apply(&kiln::scene::Edit::MoveObject {
            object: kiln::scene::ObjectId(6).into(),
            transform: kiln::scene::Transform {
                translation: [0.1, 0.3, 0.2],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [1.0, 1.0, 1.0],
            },
        })
        .unwrap();
    store.update_scene(moved);
    let report = store.validate_all();
    let structure = c.apply(&report.deltas).unwrap();
    let balance = c.balance(usize::MAX);
    assert!(balance.balanced);
    c.check_cover().unwrap();
    for change in structure.iter().chain(&balance.changes) {
        if change.kind == ChangeKind::Refine || change.kind == ChangeKind::Merge {
            assert!(!change.left.is_empty() && !change.entered.is_empty());
        }
    }
    let mut rebuilt = Clusters::new(
        c.octree().root().0,
        c.octree().root().1,
        store.allocation().energy_per_path,
        settings(256, 16),
    );
    rebuilt
        .apply(&store.vpls().map(VplDelta::Added).collect::<Vec<_>>())
        .unwrap();
    assert!(rebuilt.octree().canonical() == c.octree().canonical());
}

/// A Lambertian area light's kd-tree: its leaves carry the root's flux exactly, and (the
/// polygon formula being additive) light a receiver exactly as the whole aperture does.
#[test]
fn direct_tree_leaves_add_up_to_the_aperture() {
    use kiln::cluster::direct::DirectTree;
    use kiln::paths::Emitter;
    use kiln::scene::light::{Aperture, EmissionProfile, Intensity, Light};
    let light = Light {
        range: None,
        name: "panel".into(),
        position: Vec3::new(0.0, 2.0, 0.0),
        rotation: glam::Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: 1.2,
            height: 0.3,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Lumens(3000.0),
        color: Vec3::new(1.0, 0.9, 0.8),
    };
    let bounds = (Vec3::splat(-5.0), Vec3::splat(5.0));
    let emitter = Emitter::of_light(LightId(0), &light, bounds).unwrap();
    let tree = DirectTree::new(&emitter, 4);
    let leaves: Vec<u32> = (0..tree.nodes.len() as u32)
        .filter(|&n| tree.nodes[n as usize].children.is_none())
        .collect();
    assert_eq!(leaves.len(), 256);
    let leaf_flux: DVec3 = leaves.iter().map(|&n| tree.nodes[n as usize].flux).sum();
    let root_flux = tree.nodes[0].flux;
    assert!((leaf_flux - root_flux).abs().max_element() < 1e-9 * root_flux.max_element());
    for (x, n) in [
        (Vec3::new(0.3, 0.0, 0.2), Vec3::Y),
        (
            Vec3::new(2.0, 1.0, -1.0),
            Vec3::new(-1.0, 0.5, 0.2).normalize(),
        ),
        (Vec3::new(0.0, 1.99, 0.0), Vec3::Y),
    ] {
        let whole: Vec3 = tree.lights(0).iter().map(|l| l.irradiance(x, n)).sum();
        let parts: Vec3 = leaves
            .iter()
            .flat_map(|&k| tree.lights(k))
            .map(|l| l.irradiance(x, n))
            .sum();
        assert!(
            ((whole - parts).abs() / whole.max(Vec3::splat(1e-9))).max_element() < 1e-4,
            "{x}: {whole} vs {parts}"
        );
    }
}

/// A plane cluster's shape depends on where its VPLs are, not on their flux: scaling and
/// tinting the flux of one emitter's VPLs (an intensity or colour edit) gives polygons of
/// the same shapes with other powers, so the edit re-powers them. A disk follows the flux
/// (which side of a curved patch the light is on), so one holding the edited emitter's VPLs
/// moves.
#[test]
fn a_power_edit_keeps_every_polygon_shape() {
    let mut rng = Lcg(5);
    let mut vpls = room_vpls(2_000, 3);
    // A curved blob: VPLs with scattered normals become disks.
    for i in 0..300u32 {
        let n = Vec3::new(rng.next() - 0.5, rng.next(), rng.next() - 0.5).normalize();
        let p = Vec3::new(6.0, 2.0, 6.0) + n * 0.8;
        vpls.push(vpl(100_000 + i, p, n, 0.2 + rng.next(), &mut rng));
    }
    vpls.sort_by_key(|v| (v.path, v.bounce));
    let s = SimilaritySettings::default();
    let before = cluster_cell(&vpls, Vec3::splat(-0.1), 10.5, &s, &NoSurfaces);
    let edited: Vec<Vpl> = vpls
        .iter()
        .map(|v| {
            let mut v = *v;
            if v.path.emitter == EmitterId::Light(LightId(0)) {
                v.flux *= Vec3::new(0.3, 0.45, 0.2);
            }
            v
        })
        .collect();
    let after = cluster_cell(&edited, Vec3::splat(-0.1), 10.5, &s, &NoSurfaces);
    assert_eq!(before.len(), after.len());
    let is_disk = |l: &VirtualLight| matches!(l, VirtualLight::Disk { .. });
    assert!(before.iter().any(|l| is_disk(&l.light)));
    assert!(before.iter().any(|l| !is_disk(&l.light)));
    for (b, a) in before.iter().zip(&after) {
        assert_ne!(
            b.flux, a.flux,
            "every light holds VPLs of the edited emitter"
        );
        if is_disk(&b.light) {
            assert!(!b.light.same_shape(&a.light), "a disk follows its flux");
        } else {
            assert!(
                b.light.same_shape(&a.light),
                "{:?} became {:?}",
                b.light,
                a.light
            );
        }
    }
}

/// A 4 × 4 m floor of two triangles (object 0), as a scene would give it.
struct Floor;

impl Surfaces for Floor {
    fn triangle(&self, object: ObjectId, triangle: u32) -> Option<[Vec3; 3]> {
        let (a, b, c, d) = (
            Vec3::ZERO,
            Vec3::new(4.0, 0.0, 0.0),
            Vec3::new(4.0, 0.0, 4.0),
            Vec3::new(0.0, 0.0, 4.0),
        );
        match (object.0, triangle) {
            (0, 0) => Some([a, b, c]),
            (0, 1) => Some([a, c, d]),
            _ => None,
        }
    }
}

/// VPLs of paths `first..first + count` at random places on the floor, each on the
/// triangle that holds it.
fn floor_vpls(first: u32, count: u32, rng: &mut Lcg) -> Vec<Vpl> {
    (first..first + count)
        .map(|i| {
            let p = Vec3::new(0.05 + 3.9 * rng.next(), 0.0, 0.05 + 3.9 * rng.next());
            let mut v = vpl(i, p, Vec3::Y, 0.5 + rng.next(), rng);
            v.object = ObjectId(0);
            v.triangle = u32::from(p.z > p.x);
            v
        })
        .collect()
}

/// A plane cluster's polygon is cut from the triangles its VPLs lie on: it covers the whole
/// floor in the cell (both triangles: the hull keeps every corner), its shadow rays aim at
/// the floor, and paths re-traced to other places on the same floor change its power, not
/// its shape — while a polygon fitted to the VPLs alone changes.
#[test]
fn re_traced_paths_on_the_same_surfaces_keep_the_shape() {
    let mut rng = Lcg(11);
    let s = SimilaritySettings::default();
    let (cell_min, cell_size) = (Vec3::new(0.0, -0.5, 0.0), 4.0);
    let vpls = floor_vpls(0, 400, &mut rng);
    let before = cluster_cell(&vpls, cell_min, cell_size, &s, &Floor);
    assert_eq!(before.len(), 1);
    let VirtualLight::Polygon {
        vertices,
        shadow_points,
        ..
    } = &before[0].light
    else {
        panic!("a floor is a polygon: {:?}", before[0].light);
    };
    assert!(
        (polygon_area(vertices) - 16.0).abs() < 1e-3,
        "the floor's area: {}",
        polygon_area(vertices)
    );
    for p in shadow_points
        .levels
        .iter()
        .flatten()
        .chain(&shadow_points.centre)
    {
        assert!(p.y > 0.0 && p.y < 1e-3, "{p} lies on the floor");
        assert!(
            (0.0..=4.0).contains(&p.x) && (0.0..=4.0).contains(&p.z),
            "{p}"
        );
    }
    // A tenth of the paths re-traced: their VPLs land elsewhere on the floor.
    let mut retraced = vpls.clone();
    let moved = floor_vpls(0, 40, &mut rng);
    retraced[..40].copy_from_slice(&moved);
    let after = cluster_cell(&retraced, cell_min, cell_size, &s, &Floor);
    assert_eq!(after.len(), 1);
    assert!(before[0].light.same_shape(&after[0].light));
    assert_ne!(before[0].flux, after[0].flux);
    let fitted = |v: &[Vpl]| cluster_cell(v, cell_min, cell_size, &s, &NoSurfaces);
    assert!(!fitted(&vpls)[0]
        .light
        .same_shape(&fitted(&retraced)[0].light));
}
