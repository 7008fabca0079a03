//! Accumulation: exact reversibility, subtraction with an old epoch, and direct light
//! against analytic values (CPU backend).

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::{accumulate, AccumulateSettings, BatchEntry, Epoch};
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::lightmap::Lightmap;
use kiln::scene::demo::{quad_mesh, SceneBuilder};
use kiln::scene::light::{spot_falloff, EmissionProfile};
use kiln::scene::photometry::PhotometricTable;
use kiln::scene::{demo, Edit, Material, ObjectId, SceneState, Transform};
use kiln::virtual_light::VirtualLight;
use std::sync::Arc;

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

fn atlas_of(state: &SceneState, texels_per_metre: f32) -> Atlas {
    let settings = AtlasSettings {
        texels_per_metre,
        validity_rays: 0,
        ..AtlasSettings::default()
    };
    Atlas::build(state, &settings, None).unwrap()
}

fn lights(rng: &mut Lcg) -> Vec<VirtualLight> {
    let mut out = Vec::new();
    for k in 0..8 {
        // Intensities spread over 1e-3 .. 1e6.
        let scale = 10f32.powf(-3.0 + 9.0 * rng.next());
        let p = Vec3::new(
            rng.next() * 1.6 - 0.8,
            0.3 + rng.next() * 1.5,
            rng.next() * 1.6 - 0.8,
        );
        out.push(match k % 4 {
            0 => VirtualLight::Point {
                position: p,
                rotation: Quat::IDENTITY,
                profile: EmissionProfile::Isotropic,
                intensity: Vec3::new(1.0, 0.7, 0.4) * scale,
                min_distance: 0.0,
                range: None,
            },
            1 => VirtualLight::Polygon {
                vertices: vec![
                    p,
                    p + Vec3::X * 0.2,
                    p + Vec3::new(0.2, 0.0, 0.2),
                    p + Vec3::Z * 0.2,
                ],
                normal: Vec3::NEG_Y,
                radiance: Vec3::splat(scale),
                shadow_points: Default::default(),
            },
            2 => VirtualLight::Disk {
                center: p,
                normal: Vec3::new(rng.next() - 0.5, -1.0, rng.next() - 0.5).normalize(),
                radius: 0.1,
                radiance: Vec3::splat(scale),
                shadow_points: Default::default(),
            },
            _ => VirtualLight::Directional {
                direction: Vec3::new(0.3, -1.0, 0.2).normalize(),
                illuminance: Vec3::splat(scale),
                flux: Vec3::ZERO,
            },
        });
    }
    out
}

fn entries(ls: &[VirtualLight], sign: i8, epoch: &Epoch) -> Vec<BatchEntry> {
    ls.iter()
        .map(|l| BatchEntry {
            light: l.clone(),
            sign,
            epoch: epoch.clone(),
        })
        .collect()
}

/// Random batches of adds and subtracts, in random order, cancel to all-zero bits; all
/// lights minus light k equals a bake without k, bit for bit.
#[test]
fn adds_and_subtracts_cancel_exactly() {
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 8.0);
    let epoch = Epoch::of_state(state);
    let mut rng = Lcg(42);
    let ls = lights(&mut rng);
    let settings = AccumulateSettings {
        shadow_samples: 4,
        ..Default::default()
    };
    let scale = kiln::lightmap::scale_for_flux(1e4);
    // Every light twice added, twice subtracted, shuffled into batches of random sizes.
    let mut ops: Vec<(usize, i8)> = (0..ls.len())
        .flat_map(|i| [(i, 1), (i, 1), (i, -1), (i, -1)])
        .collect();
    for i in (1..ops.len()).rev() {
        let j = (rng.next() * (i + 1) as f32) as usize % (i + 1);
        ops.swap(i, j);
    }
    let mut lm = Lightmap::new(&atlas, scale);
    let mut at = 0;
    while at < ops.len() {
        let n = 1 + (rng.next() * 5.0) as usize;
        let batch: Vec<BatchEntry> = ops[at..(at + n).min(ops.len())]
            .iter()
            .map(|&(i, sign)| BatchEntry {
                light: ls[i].clone(),
                sign,
                epoch: epoch.clone(),
            })
            .collect();
        accumulate(&mut lm, &atlas, &batch, &settings);
        at += n;
    }
    assert!(lm.is_zero(), "adds and subtracts did not cancel");

    let mut all = Lightmap::new(&atlas, scale);
    accumulate(&mut all, &atlas, &entries(&ls, 1, &epoch), &settings);
    assert!(!all.is_zero());
    let k = 2;
    accumulate(
        &mut all,
        &atlas,
        &entries(&ls[k..k + 1], -1, &epoch),
        &settings,
    );
    let without: Vec<VirtualLight> = ls
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != k)
        .map(|(_, l)| l.clone())
        .collect();
    let mut fresh = Lightmap::new(&atlas, scale);
    accumulate(&mut fresh, &atlas, &entries(&without, 1, &epoch), &settings);
    for (a, b) in all.pages.iter().zip(&fresh.pages) {
        assert!(
            a.sums == b.sums,
            "all minus k differs from a bake without k"
        );
    }
}

/// 10^5 add/subtract cycles of contributions spanning 1e-3 .. 1e6 in intensity stay exact:
/// the accumulators end where they started, bit for bit.
#[test]
fn long_add_subtract_histories_stay_exact() {
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 4.0);
    let epoch = Epoch::of_state(state);
    let scale = kiln::lightmap::scale_for_flux(1e4);
    let settings = AccumulateSettings {
        shadow_samples: 1,
        ..Default::default()
    };
    let mut rng = Lcg(7);
    let ls = lights(&mut rng);
    // Each light's exact fixed-point contribution, from a real accumulation.
    let deltas: Vec<Vec<Vec<[i64; 3]>>> = ls
        .iter()
        .map(|l| {
            let mut one = Lightmap::new(&atlas, scale);
            accumulate(
                &mut one,
                &atlas,
                &entries(std::slice::from_ref(l), 1, &epoch),
                &settings,
            );
            one.pages.iter().map(|p| p.sums.clone()).collect()
        })
        .collect();
    let mut lm = Lightmap::new(&atlas, scale);
    accumulate(&mut lm, &atlas, &entries(&ls, 1, &epoch), &settings);
    let start: Vec<Vec<[i64; 3]>> = lm.pages.iter().map(|p| p.sums.clone()).collect();
    let neg = |d: &Vec<[i64; 3]>| {
        d.iter()
            .map(|v| v.map(|x| x.wrapping_neg()))
            .collect::<Vec<_>>()
    };
    let mut open: Vec<usize> = Vec::new();
    for _ in 0..100_000 {
        let i = (rng.next() * ls.len() as f32) as usize % ls.len();
        if rng.next() < 0.5 || open.is_empty() {
            for (p, d) in deltas[i].iter().enumerate() {
                lm.add_page_delta(p, d);
            }
            open.push(i);
        } else {
            let j = open.swap_remove((rng.next() * open.len() as f32) as usize % open.len());
            for (p, d) in deltas[j].iter().enumerate() {
                lm.add_page_delta(p, &neg(d));
            }
        }
    }
    for j in open {
        for (p, d) in deltas[j].iter().enumerate() {
            lm.add_page_delta(p, &neg(d));
        }
    }
    let end: Vec<Vec<[i64; 3]>> = lm.pages.iter().map(|p| p.sums.clone()).collect();
    assert!(start == end, "the history did not return to the start");
    // And the evaluation itself repeats exactly: 200 more full add/subtract cycles.
    for _ in 0..200 {
        let i = (rng.next() * ls.len() as f32) as usize % ls.len();
        accumulate(
            &mut lm,
            &atlas,
            &entries(&ls[i..i + 1], 1, &epoch),
            &settings,
        );
        accumulate(
            &mut lm,
            &atlas,
            &entries(&ls[i..i + 1], -1, &epoch),
            &settings,
        );
    }
    let again: Vec<Vec<[i64; 3]>> = lm.pages.iter().map(|p| p.sums.clone()).collect();
    assert!(start == again);
}

/// Bake, move an object, subtract with the old epoch and add with the new: the result is a
/// fresh bake of the moved scene, bit for bit.
#[test]
fn subtracting_with_the_old_epoch_equals_a_fresh_bake() {
    let mut scene = demo::cornell();
    let old_state = scene.current().clone();
    let atlas = atlas_of(&old_state, 8.0);
    let old = Epoch::of_state(old_state);
    let mut rng = Lcg(3);
    let ls = lights(&mut rng);
    let settings = AccumulateSettings {
        shadow_samples: 4,
        ..Default::default()
    };
    let scale = kiln::lightmap::scale_for_flux(1e4);
    let mut lm = Lightmap::new(&atlas, scale);
    accumulate(&mut lm, &atlas, &entries(&ls, 1, &old), &settings);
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
    let mut batch = entries(&ls, -1, &old);
    batch.extend(entries(&ls, 1, &new));
    accumulate(&mut lm, &atlas, &batch, &settings);
    let mut fresh = Lightmap::new(&atlas, scale);
    accumulate(&mut fresh, &atlas, &entries(&ls, 1, &new), &settings);
    for (a, b) in lm.pages.iter().zip(&fresh.pages) {
        assert!(
            a.sums == b.sums,
            "incremental result differs from a fresh bake"
        );
    }
    // Removing the object: its texels get nothing from the new epoch.
    let removed = scene
        .apply(&Edit::RemoveObject {
            object: ObjectId(5).into(),
        })
        .unwrap();
    let gone = Epoch::of_state(removed);
    assert!(!gone.has_object(ObjectId(5)));
    let mut only_new = Lightmap::new(&atlas, scale);
    accumulate(&mut only_new, &atlas, &entries(&ls, 1, &gone), &settings);
    for (p, page) in atlas.pages.iter().enumerate() {
        for (i, t) in page.texels.iter().enumerate() {
            if t.as_ref().is_some_and(|t| t.object == ObjectId(5)) {
                assert_eq!(only_new.pages[p].sums[i], [0; 3]);
            }
        }
    }
}

/// A 10 m floor, lightmapped at 4 texels/m.
fn floor() -> (Arc<SceneState>, Atlas) {
    let mut b = SceneBuilder::default();
    let m = b.material(Material::diffuse("floor", Vec3::splat(0.5)));
    let mesh = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-5.0, 0.0, -5.0),
        Vec3::new(0.0, 0.0, 10.0),
        Vec3::new(10.0, 0.0, 0.0),
    ));
    b.object("floor", mesh, Affine3A::IDENTITY, vec![m]);
    let scene = b.finish();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 4.0);
    (state, atlas)
}

/// Bakes one light on the floor and compares every texel with `analytic(x)`; texels where
/// the analytic value is tiny against the peak are skipped (relative error is meaningless
/// there). Returns the texels checked, including the most grazing incidence seen.
fn check_floor(
    light: VirtualLight,
    samples: u32,
    analytic: &dyn Fn(Vec3) -> f64,
    what: &str,
) -> (usize, f32) {
    let (state, atlas) = floor();
    let epoch = Epoch::of_state(state);
    let mut lm = Lightmap::new(&atlas, kiln::lightmap::scale_for_flux(1e5));
    accumulate(
        &mut lm,
        &atlas,
        &entries(std::slice::from_ref(&light), 1, &epoch),
        &AccumulateSettings {
            shadow_samples: samples,
            ..Default::default()
        },
    );
    let mut peak = 0.0f64;
    let mut texels = Vec::new();
    for (p, page) in atlas.pages.iter().enumerate() {
        for (i, t) in page.texels.iter().enumerate() {
            if let Some(t) = t {
                let (x, _) = epoch.place(t).unwrap();
                let want = analytic(x);
                peak = peak.max(want);
                texels.push((x, want, lm.texel(p, i)[0] as f64));
            }
        }
    }
    let mut checked = 0;
    let mut grazing = 0.0f32;
    for (x, want, got) in texels {
        if want < 1e-3 * peak {
            continue;
        }
        let rel = (got - want).abs() / want;
        assert!(
            rel < 5e-3,
            "{what} at {x}: {got} vs analytic {want} ({:.3}%)",
            rel * 100.0
        );
        checked += 1;
        if let VirtualLight::Point { position, .. } = &light {
            grazing = grazing.max((position - x).normalize().dot(Vec3::Y).acos().to_degrees());
        }
    }
    (checked, grazing)
}

#[test]
fn direct_light_matches_analytic_values() {
    // Point light: E = I·cosθ/d², out to 86° incidence at the floor's corners.
    let p = Vec3::new(0.3, 0.5, -0.2);
    let (n, grazing) = check_floor(
        VirtualLight::Point {
            position: p,
            rotation: Quat::IDENTITY,
            profile: EmissionProfile::Isotropic,
            intensity: Vec3::splat(1000.0),
            min_distance: 0.0,
            range: None,
        },
        1,
        &|x| {
            let d = (p - x).as_dvec3();
            1000.0 * d.y / d.length().powi(3)
        },
        "point",
    );
    assert!(
        n > 1000 && grazing > 80.0,
        "{n} texels, most grazing {grazing}°"
    );

    // Spot: the cone edge is where the falloff ramps.
    let down = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
    let (ci, co) = (0.35f32, 0.6f32);
    check_floor(
        VirtualLight::Point {
            position: Vec3::new(0.0, 2.0, 0.0),
            rotation: down,
            profile: EmissionProfile::Spot {
                inner_cone: ci,
                outer_cone: co,
            },
            intensity: Vec3::splat(500.0),
            min_distance: 0.0,
            range: None,
        },
        1,
        &|x| {
            let d = (Vec3::new(0.0, 2.0, 0.0) - x).as_dvec3();
            let cos = d.y / d.length();
            spot_falloff(cos as f32, ci.cos(), co.cos()) as f64 * 500.0 * cos / d.length_squared()
        },
        "spot",
    );

    // A measured profile (own LM-63 table).
    let ies = "IESNA:LM-63-2002\nTILT=NONE\n1 1000 1 5 3 1 1 0.5 0.5 0.1\n1 1 100\n\
               0 30 60 90 120\n0 90 180\n\
               500 800 600 100 0\n400 900 700 200 0\n500 800 600 100 0\n";
    let table = Arc::new(PhotometricTable::parse_ies(ies).unwrap());
    let profile = EmissionProfile::Photometric(table.clone());
    let at = Vec3::new(0.0, 1.5, 0.0);
    check_floor(
        VirtualLight::Point {
            position: at,
            rotation: Quat::IDENTITY,
            profile: profile.clone(),
            intensity: Vec3::splat(table.peak_candela as f32),
            min_distance: 0.0,
            range: None,
        },
        1,
        &|x| {
            let d = (at - x).as_dvec3();
            let local = -(d / d.length()).as_vec3();
            let (h, v) = table.angles_of(local);
            table.candela_at(h, v) * (d.y / d.length()) / d.length_squared()
        },
        "photometric",
    );

    // A manufacturer's table, when ../shared/ies is there.
    let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/ies/5.ies");
    if let Ok(bytes) = std::fs::read(&shared) {
        let table =
            Arc::new(PhotometricTable::parse_ies(&String::from_utf8_lossy(&bytes)).unwrap());
        let down = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
        let at = Vec3::new(0.0, 2.5, 0.0);
        let light = VirtualLight::Point {
            position: at,
            rotation: down,
            profile: EmissionProfile::Photometric(table.clone()),
            intensity: Vec3::splat(table.peak_candela as f32),
            min_distance: 0.0,
            range: None,
        };
        check_floor(
            light,
            1,
            &|x| {
                let d = (at - x).as_dvec3();
                let local = down.inverse() * -(d / d.length()).as_vec3();
                let (h, v) = table.angles_of(local);
                table.candela_at(h, v) * (d.y / d.length()) / d.length_squared()
            },
            "5.ies",
        );
    }

    // Lambertian rectangle and disk overhead, against a fine midpoint quadrature of
    // L·cosθ·cosθ'/d² over the emitter.
    let rect = [
        Vec3::new(-0.4, 1.0, -0.25),
        Vec3::new(0.4, 1.0, -0.25),
        Vec3::new(0.4, 1.0, 0.25),
        Vec3::new(-0.4, 1.0, 0.25),
    ];
    let quad =
        |x: Vec3, inside: &dyn Fn(f64, f64) -> bool, (x0, x1, z0, z1): (f64, f64, f64, f64)| {
            let steps = 400;
            let (dx, dz) = ((x1 - x0) / steps as f64, (z1 - z0) / steps as f64);
            let mut e = 0.0;
            for i in 0..steps {
                for j in 0..steps {
                    let (qx, qz) = (x0 + (i as f64 + 0.5) * dx, z0 + (j as f64 + 0.5) * dz);
                    if !inside(qx, qz) {
                        continue;
                    }
                    let d = glam::DVec3::new(qx, 1.0, qz) - x.as_dvec3();
                    let cos = d.y / d.length();
                    e += cos * cos / d.length_squared() * dx * dz;
                }
            }
            e
        };
    check_floor(
        VirtualLight::Polygon {
            vertices: rect.to_vec(),
            normal: Vec3::NEG_Y,
            radiance: Vec3::splat(100.0),
            shadow_points: Default::default(),
        },
        1,
        &|x| 100.0 * quad(x, &|_, _| true, (-0.4, 0.4, -0.25, 0.25)),
        "rectangle",
    );
    check_floor(
        VirtualLight::Disk {
            center: Vec3::new(0.5, 1.0, 0.0),
            normal: Vec3::NEG_Y,
            radius: 0.3,
            radiance: Vec3::splat(100.0),
            shadow_points: Default::default(),
        },
        1,
        &|x| {
            100.0
                * quad(
                    x,
                    &|qx, qz| (qx - 0.5).powi(2) + qz * qz <= 0.09,
                    (0.2, 0.8, -0.3, 0.3),
                )
        },
        "disk",
    );
}

/// Tiles: an accumulation marks exactly the tiles whose texels changed, bumps their
/// versions, and `tiles_since` lists them; views are dilated, accumulators never are.
#[test]
fn tiles_track_what_changed_and_views_dilate() {
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 40.0);
    let epoch = Epoch::of_state(state);
    let mut lm = Lightmap::new(&atlas, kiln::lightmap::scale_for_flux(1e4));
    assert!(lm.take_dirty().is_empty());
    // A weak point light in a corner near the floor lights only part of the room.
    let spot = VirtualLight::Point {
        position: Vec3::new(0.9, 0.1, 0.9),
        rotation: Quat::IDENTITY,
        profile: EmissionProfile::Isotropic,
        intensity: Vec3::splat(10.0),
        min_distance: 0.0,
        range: None,
    };
    let before: Vec<Vec<[i64; 3]>> = lm.pages.iter().map(|p| p.sums.clone()).collect();
    accumulate(
        &mut lm,
        &atlas,
        &entries(&[spot], 1, &epoch),
        &AccumulateSettings {
            shadow_samples: 1,
            ..Default::default()
        },
    );
    let dirty = lm.take_dirty();
    assert!(!dirty.is_empty());
    let tile = kiln::lightmap::TILE_SIZE;
    let mut changed = std::collections::BTreeSet::new();
    for (p, page) in lm.pages.iter().enumerate() {
        for (i, s) in page.sums.iter().enumerate() {
            if *s != before[p][i] {
                let (x, y) = (i as u32 % page.width, i as u32 / page.width);
                changed.insert(kiln::lightmap::TileRef {
                    page: p as u32,
                    x: x / tile,
                    y: y / tile,
                });
            }
        }
    }
    assert_eq!(
        dirty.into_iter().collect::<std::collections::BTreeSet<_>>(),
        changed
    );
    let since: Vec<_> = lm.tiles_since(0).into_iter().map(|(t, _)| t).collect();
    assert_eq!(
        since.into_iter().collect::<std::collections::BTreeSet<_>>(),
        changed
    );
    assert!(lm.tiles_since(lm.version()).is_empty());
    assert!(lm.take_dirty().is_empty(), "the dirty set was not cleared");
    // The exported view fills empty texels next to lit ones; the accumulators stay empty.
    let view = kiln::lightmap::export::page_view(&lm, &atlas, 0);
    let page = &atlas.pages[0];
    let filled = page
        .texels
        .iter()
        .zip(&view)
        .enumerate()
        .filter(|(i, (t, v))| t.is_none() && v[0] > 0.0 && lm.pages[0].sums[*i] == [0; 3])
        .count();
    assert!(filled > 0, "dilation filled nothing");
}

/// Differential re-evaluation of a move gives the same bits as subtracting with the old
/// epoch and adding with the new, and evaluates only part of the texels: less for a small
/// object than for a large one. The lights' records, carried through it, are those a fresh
/// evaluation in the new epoch records.
#[test]
fn differential_reevaluation_equals_full_subtract_and_add() {
    use kiln::accumulate::accumulate_differential;
    let mut fractions = Vec::new();
    for (object, transform) in [
        // The short box (small), nudged.
        (
            ObjectId(6),
            Transform {
                translation: [0.35, 0.3, 0.3],
                rotation: [0.0, -0.1, 0.0, 0.995],
                scale: [1.0, 1.0, 1.0],
            },
        ),
        // The tall box (large), moved across the room.
        (
            ObjectId(5),
            Transform {
                translation: [0.3, 0.6, -0.4],
                rotation: [0.0, 0.3, 0.0, 0.954],
                scale: [1.0, 1.0, 1.0],
            },
        ),
    ] {
        let mut scene = demo::cornell();
        let old_state = scene.current().clone();
        let atlas = atlas_of(&old_state, 12.0);
        let old = Epoch::of_state(old_state);
        let mut rng = Lcg(17);
        let ls = lights(&mut rng);
        let settings = AccumulateSettings {
            shadow_samples: 4,
            ..Default::default()
        };
        let scale = kiln::lightmap::scale_for_flux(1e4);
        let mut base = Lightmap::new(&atlas, scale);
        let all = vec![true; ls.len()];
        let (_, before) = kiln::accumulate::accumulate_recording(
            &mut base,
            &atlas,
            &entries(&ls, 1, &old),
            &settings,
            &all,
        );
        let new = Epoch::of_state(
            scene
                .apply(&Edit::MoveObject {
                    object: object.into(),
                    transform,
                })
                .unwrap(),
        );
        let mut full = base.clone();
        let mut both = entries(&ls, -1, &old);
        both.extend(entries(&ls, 1, &new));
        accumulate(&mut full, &atlas, &both, &settings);
        // Without records, and with them (the moved object's texels then give up the
        // lights' old contributions from their terms).
        let budget = kiln::accumulate::contribution::ContributionBudget::new(1 << 30);
        let recorded: Vec<_> = before
            .into_iter()
            .map(|p| budget.admit(p).unwrap())
            .collect();
        let priors: Vec<_> = recorded.iter().map(|r| Some(r.as_ref())).collect();
        let mut results = Vec::new();
        for priors in [vec![None; ls.len()], priors] {
            let mut diff = base.clone();
            let (stats, revisits) =
                accumulate_differential(&mut diff, &atlas, &ls, &priors, &old, &new, &settings);
            for (a, b) in full.pages.iter().zip(&diff.pages) {
                let bad = a.sums.iter().zip(&b.sums).filter(|(x, y)| x != y).count();
                assert_eq!(
                    bad, 0,
                    "object {object}: {bad} texels differ from full subtract/add"
                );
            }
            results.push((stats, revisits));
        }
        let (stats, revisits) = results.pop().unwrap();
        assert!(
            stats.done.evaluations < results[0].0.done.evaluations,
            "the records saved no evaluation"
        );
        // Each light's record, carried through the differential, is the record an
        // evaluation in the new epoch makes.
        let (_, after) = kiln::accumulate::accumulate_recording(
            &mut Lightmap::new(&atlas, scale),
            &atlas,
            &entries(&ls, 1, &new),
            &settings,
            &all,
        );
        let carrier = kiln::accumulate::RecordCarrier::new(&atlas, &old, &new);
        let sorted = |pages: Vec<(u32, Vec<kiln::accumulate::contribution::Term>)>| {
            pages
                .into_iter()
                .map(|(p, mut t)| {
                    t.sort_by_key(|t| t.texel);
                    (p, t)
                })
                .collect::<Vec<_>>()
        };
        let mut revisited = 0;
        for (k, ((prior, revisit), fresh)) in recorded.iter().zip(&revisits).zip(after).enumerate()
        {
            let carried = carrier
                .carry(prior, revisit)
                .unwrap_or_else(|| prior.pages().to_vec());
            assert!(
                sorted(carried) == sorted(fresh),
                "object {object}, light {k}: the carried record differs from a fresh one"
            );
            revisited += revisit.texels.iter().map(|(_, t)| t.len()).sum::<usize>();
        }
        assert!(revisited > 0, "object {object}: nothing revisited");
        let fraction = stats.done.evaluations as f64 / stats.full_evaluations as f64;
        eprintln!(
            "object {object}: evaluated {:.1}% of the texel-light pairs",
            fraction * 100.0
        );
        assert!(fraction < 1.0);
        fractions.push(fraction);
    }
    assert!(
        fractions[0] < fractions[1],
        "the small move evaluated more than the large one"
    );
}

/// A point light with a KHR_lights_punctual range lights nothing beyond it, and culling
/// skips the blocks there without changing a bit: the same light without a range is culled
/// less, and evaluating every pair gives the culled lightmap exactly.
#[test]
fn a_ranged_light_is_culled_beyond_its_range_without_changing_a_bit() {
    let scene = demo::cornell();
    let state = scene.current().clone();
    let atlas = atlas_of(&state, 12.0);
    let epoch = Epoch::of_state(state);
    let position = Vec3::new(-0.7, 0.3, -0.7);
    let light = |range| VirtualLight::Point {
        position,
        rotation: Quat::IDENTITY,
        profile: EmissionProfile::Isotropic,
        intensity: Vec3::splat(50.0),
        min_distance: 0.0,
        range,
    };
    let scale = kiln::lightmap::scale_for_flux(1e4);
    let run = |l: VirtualLight, culling: bool| {
        let settings = AccumulateSettings {
            shadow_samples: 1,
            culling,
            ..Default::default()
        };
        let mut lm = Lightmap::new(&atlas, scale);
        let stats = accumulate(&mut lm, &atlas, &entries(&[l], 1, &epoch), &settings);
        (lm, stats)
    };
    let (ranged, ranged_stats) = run(light(Some(0.9)), true);
    let (every_pair, _) = run(light(Some(0.9)), false);
    let (_, unbounded_stats) = run(light(None), true);
    assert!(ranged
        .pages
        .iter()
        .zip(&every_pair.pages)
        .all(|(a, b)| a.sums == b.sums));
    assert!(
        ranged_stats.culled > unbounded_stats.culled,
        "the range culled nothing: {} vs {} pairs",
        ranged_stats.culled,
        unbounded_stats.culled
    );
    let (mut lit, mut beyond) = (0, 0);
    for (page, p) in ranged.pages.iter().enumerate() {
        for (t, sum) in p.sums.iter().enumerate() {
            let Some(texel) = atlas.pages[page].texels[t].as_ref() else {
                continue;
            };
            let Some((x, _)) = epoch.place(texel) else {
                continue;
            };
            if x.distance(position) > 0.9 * 1.001 {
                beyond += 1;
                assert_eq!(*sum, [0; 3], "texel at {x} beyond the range is lit");
            } else if sum[1] > 0 {
                lit += 1;
            }
        }
    }
    assert!(lit > 0 && beyond > 0, "lit {lit}, beyond {beyond}");
}

/// An edit that moves an instance lays out only the top level: the new epoch shares the
/// old one's flat bottom levels (the same allocation), and they equal a fresh layout's; an
/// edit that adds a mesh lays them out again.
#[test]
fn epochs_share_the_flat_bottom_levels_of_unchanged_meshes() {
    use kiln::trace::gpu_layout::GpuSceneLayout;
    use kiln::trace::SceneBvh;
    let mut scene = demo::cornell();
    let first = scene.current().clone();
    let old_bvh = Arc::new(SceneBvh::build(&first, None));
    let old = Epoch::new(first, old_bvh.clone());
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
    let bvh = Arc::new(SceneBvh::build(&moved, Some(&old_bvh)));
    let new = Epoch::after(moved, bvh.clone(), Some(&old));
    let (a, b) = (&old.layout.layout, &new.layout.layout);
    assert!(Arc::ptr_eq(&a.blas_nodes, &b.blas_nodes));
    assert!(Arc::ptr_eq(&a.triangles, &b.triangles));
    let fresh = GpuSceneLayout::from_scene(&bvh);
    assert_eq!(*fresh.blas_nodes, *b.blas_nodes);
    assert_eq!(*fresh.triangles, *b.triangles);
    assert_eq!(fresh.instances, b.instances);
    assert_eq!(fresh.tlas_nodes, b.tlas_nodes);
    let grown = scene
        .apply(
            &serde_json::from_str(
                r#"{"edit":"add_mesh","name":"tri","positions":[[0,0,0],[1,0,0],[0,1,0]],"indices":[0,1,2]}"#,
            )
            .unwrap(),
        )
        .unwrap();
    let grown_state = scene
        .apply(
            &serde_json::from_str(&format!(
                r#"{{"edit":"add_object","name":"t","mesh":{},"transform":{{"translation":[0,0.5,0]}},"materials":[0]}}"#,
                grown.meshes.keys().max().unwrap().0
            ))
            .unwrap(),
        )
        .unwrap();
    let grown_bvh = Arc::new(SceneBvh::build(&grown_state, Some(&bvh)));
    let third = Epoch::after(grown_state, grown_bvh, Some(&new));
    assert!(!Arc::ptr_eq(&b.blas_nodes, &third.layout.layout.blas_nodes));
    assert!(third.layout.layout.triangles.len() > b.triangles.len());
}
