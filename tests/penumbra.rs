//! Soft shadows against an exact penumbra (`kiln::scene::penumbra`, after CIE 171's test
//! cases): a square Lambertian source, a black floor and a black occluder between them. The
//! part of the source each floor point sees is clipped exactly and its irradiance is
//! Lambert's formula, so every error here is the baker's.

use glam::Vec3;
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::penumbra::{exact, penumbra_points, scene, Occluder};
use kiln::settings::BakeSettings;

fn bake(settings: BakeSettings) -> Engine {
    bake_with(Occluder::Plate, settings)
}

fn bake_with(occluder: Occluder, settings: BakeSettings) -> Engine {
    let mut e = Engine::new(scene(occluder), settings, Backend::Cpu).unwrap();
    e.run_to_convergence(StepBudget::default(), 100_000)
        .unwrap();
    assert!(e.converged());
    e
}

/// The defaults, with few paths: the scene is black, so no path carries light.
fn defaults() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.paths.paths = 2_000;
    s
}

/// The worst error of readings at points: relative to the exact value where at least 10%
/// of the source is in view, else relative to the unoccluded value (near the umbra the exact
/// value goes to 0).
fn worst(points: &[(Vec3, Vec3)], got: &[f64]) -> (f64, Vec3) {
    worst_with(Occluder::Plate, points, got)
}

fn worst_with(occluder: Occluder, points: &[(Vec3, Vec3)], got: &[f64]) -> (f64, Vec3) {
    let mut worst = (0.0, Vec3::ZERO);
    for (&(p, _), &g) in points.iter().zip(got) {
        let (e, full) = exact(occluder, p, Vec3::Y);
        let err = if e >= 0.1 * full {
            (g - e).abs() / e
        } else {
            (g - e).abs() / full
        };
        if err > worst.0 {
            worst = (err, p);
        }
    }
    worst
}

fn probe(e: &Engine, points: &[(Vec3, Vec3)]) -> Vec<f64> {
    e.probe_lights(points).iter().map(|v| v.y as f64).collect()
}

/// Valid floor texels across the penumbra (where the lightmap holds its own value, not a
/// dilated one), with their values.
fn penumbra_texels(e: &Engine) -> (Vec<(Vec3, Vec3)>, Vec<f64>) {
    let atlas = e.atlas();
    let (mut at, mut values) = (Vec::new(), Vec::new());
    for (page, texels) in atlas.pages.iter().enumerate() {
        let view = kiln::lightmap::export::page_view(e.lightmap(), atlas, page);
        for (i, t) in texels.texels.iter().enumerate() {
            let Some(t) = t else { continue };
            let p = t.position;
            if t.invalid || p.y != 0.0 || p.x.abs() > 0.24 || p.z.abs() > 0.3 {
                continue;
            }
            at.push((p, Vec3::Y));
            values.push(view[i][1] as f64);
        }
    }
    (at, values)
}

/// The bars of issue 15 at the default settings: probes (calculation points, refined to the
/// default probe tolerance) within 0.5% across the penumbra, lightmap texels within 2%.
#[test]
fn the_penumbra_of_a_straight_edge_matches_the_exact_clip() {
    let e = bake(defaults());
    let points = penumbra_points();
    // In full light and full shadow the reading is exact.
    let lit = [(Vec3::new(0.6, 0.0, 0.0), Vec3::Y)];
    let (full, _) = exact(Occluder::Plate, lit[0].0, Vec3::Y);
    assert!(
        (probe(&e, &lit)[0] - full).abs() <= 1e-4 * full,
        "full light"
    );
    let dark = [(Vec3::new(-0.6, 0.0, 0.0), Vec3::Y)];
    assert_eq!(probe(&e, &dark)[0], 0.0, "full shadow");
    let (err, at) = worst(&points, &probe(&e, &points));
    println!("probes: worst {:.3}% at {at}", err * 100.0);
    assert!(err <= 0.005, "probes: {:.3}% at {at}", err * 100.0);
    let (texels, values) = penumbra_texels(&e);
    assert!(texels.len() >= 60, "{} texels", texels.len());
    let (err, at) = worst(&texels, &values);
    println!(
        "texels: worst {:.3}% at {at} of {}",
        err * 100.0,
        texels.len()
    );
    assert!(err <= 0.02, "texels: {:.3}% at {at}", err * 100.0);
}

/// With more shadow samples the result approaches the exact value at every point: the
/// visibility is stratified and weighted, not biased.
#[test]
fn the_penumbra_converges_with_the_shadow_samples() {
    let points = penumbra_points();
    let mut errors = Vec::new();
    for samples in [4u32, 16, 64, 256] {
        let mut s = defaults();
        s.accumulate.shadow_samples = samples;
        // Read at the bake's own S.
        s.probes.tolerance = 1.0;
        let e = bake(s);
        let (err, _) = worst(&points, &probe(&e, &points));
        let (texels, values) = penumbra_texels(&e);
        let (texel_err, _) = worst(&texels, &values);
        errors.push((samples, err, texel_err));
    }
    println!("S, worst probe, worst texel: {errors:?}");
    for w in errors.windows(2) {
        assert!(w[1].1 < w[0].1, "{errors:?}");
    }
    let (_, last, last_texel) = errors[errors.len() - 1];
    assert!(last < 0.0015 && last_texel < 0.0015, "{errors:?}");
}

/// A sliver occluder: a 4 mm rod, whose shadow on the source (8 mm) falls between the
/// penumbra detector's rays (the direct light's pieces here are 31 mm across). The lightmap
/// misses part of it at the default S; a probe, refined to the default tolerance with every
/// cell traced, reads it within 0.5%.
#[test]
fn a_sliver_occluder_is_read_by_a_probe_to_the_tolerance() {
    let rod = Occluder::Rod { side: 0.004 };
    let e = bake_with(rod, defaults());
    let points: Vec<(Vec3, Vec3)> = (-20..=20)
        .map(|k| (Vec3::new(k as f32 * 0.01, 0.0, 0.05), Vec3::Y))
        .collect();
    let (err, at) = worst_with(rod, &points, &probe(&e, &points));
    println!("rod probes: worst {:.3}% at {at}", err * 100.0);
    assert!(err <= 0.005, "rod probes: {:.3}% at {at}", err * 100.0);
    let (texels, values) = penumbra_texels(&e);
    let (err, at) = worst_with(rod, &texels, &values);
    println!("rod texels: worst {:.3}% at {at}", err * 100.0);
    assert!(err <= 0.02, "rod texels: {:.3}% at {at}", err * 100.0);
}

/// Grazing receivers: normals 85° from the vertical, so that the receiver's horizon cuts the
/// source (cells clipped by it, detector rays below it left out) on top of the plate's
/// shadow. Readings stay finite, non-negative and within 1% of the exact clip.
#[test]
fn grazing_receivers_in_the_penumbra_match_the_exact_clip() {
    let e = bake(defaults());
    let tilt = 85f32.to_radians();
    let mut points = Vec::new();
    for sign in [1.0f32, -1.0] {
        let n = Vec3::new(sign * tilt.sin(), tilt.cos(), 0.0);
        for k in -10..=15 {
            points.push((Vec3::new(k as f32 * 0.02, 0.0, 0.05), n));
        }
    }
    let got = e.probe_lights(&points);
    let mut worst = (0.0f64, Vec3::ZERO);
    for (&(p, n), g) in points.iter().zip(&got) {
        assert!(g.is_finite() && g.min_element() >= 0.0, "{p} {n}: {g}");
        let (want, full) = exact(Occluder::Plate, p, n);
        let err = (g.y as f64 - want).abs() / full.max(1e-9);
        if err > worst.0 {
            worst = (err, p);
        }
    }
    println!(
        "grazing: worst {:.3}% of the unoccluded at {}",
        worst.0 * 100.0,
        worst.1
    );
    assert!(
        worst.0 <= 0.01,
        "grazing: {:.3}% at {}",
        worst.0 * 100.0,
        worst.1
    );
}
