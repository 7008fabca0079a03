//! Soft shadows against an exact penumbra (after CIE 171's test cases): a square Lambertian
//! source, a receiver floor and a straight-edged opaque plate between them. The part of the
//! source each floor point sees past the plate's edge is a polygon, clipped exactly, and its
//! irradiance is Lambert's formula. Everything is black, so the lightmap is direct light.

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::demo::{box_mesh, quad_mesh, SceneBuilder};
use kiln::scene::{Aperture, EmissionProfile, Intensity, Light, Material, Scene};
use kiln::settings::BakeSettings;

/// Half the source's side (m); it hangs at y = 2 facing down.
const HALF: f32 = 0.25;
const LUMENS: f32 = 1000.0;

/// The plate's faces: it is a box, so the floor below sees its front faces.
const PLATE_BOTTOM: f32 = 0.995;
const PLATE_TOP: f32 = 1.005;

/// What stands between the source and the floor.
#[derive(Clone, Copy, Debug)]
enum Occluder {
    /// A 1 cm plate at y = 1 over x ∈ [−2, 0].
    Plate,
    /// A rod of square section `side` along z at y = 1, x = 0: a sliver whose shadow on
    /// the source is a strip narrower than the spacing of the detector's rays.
    Rod { side: f32 },
}

/// The source's part x ∈ [lo, hi] (its whole depth in z): its irradiance at floor point p.
fn source_part(p: Vec3, lo: f32, hi: f32) -> f64 {
    let (lo, hi) = (lo.max(-HALF), hi.min(HALF));
    if lo >= hi {
        return 0.0;
    }
    let radiance = LUMENS / (std::f32::consts::PI * 4.0 * HALF * HALF);
    let corners = [
        Vec3::new(lo, 2.0, -HALF),
        Vec3::new(hi, 2.0, -HALF),
        Vec3::new(hi, 2.0, HALF),
        Vec3::new(lo, 2.0, HALF),
    ];
    radiance as f64 * kiln::virtual_light::polygon_factor(&corners, Vec3::NEG_Y, p, Vec3::Y)
}

/// A 4 m black floor at y = 0, the occluder, the source above.
fn scene_with(occluder: Occluder) -> Scene {
    let mut b = SceneBuilder::default();
    let black = b.material(Material::diffuse("black", Vec3::ZERO));
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-2.0, 0.0, 2.0),
        Vec3::new(4.0, 0.0, 0.0),
        Vec3::new(0.0, 0.0, -4.0),
    ));
    b.object("floor", floor, Affine3A::IDENTITY, vec![black]);
    let (size, centre) = match occluder {
        Occluder::Plate => (
            Vec3::new(2.0, PLATE_TOP - PLATE_BOTTOM, 4.0),
            Vec3::new(-1.0, 0.5 * (PLATE_TOP + PLATE_BOTTOM), 0.0),
        ),
        Occluder::Rod { side } => (Vec3::new(side, side, 4.0), Vec3::new(0.0, 1.0, 0.0)),
    };
    let mesh = b.mesh(box_mesh("occluder", size, false));
    b.object(
        "occluder",
        mesh,
        Affine3A::from_translation(centre),
        vec![black],
    );
    b.light(Light {
        range: None,
        name: "source".into(),
        position: Vec3::new(0.0, 2.0, 0.0),
        // Local −Z (the emission axis) turned to point down.
        rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: 2.0 * HALF,
            height: 2.0 * HALF,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Lumens(LUMENS),
        color: Vec3::ONE,
    });
    b.finish()
}

/// Exact illuminance at floor point p (normal +Y) from the part of the source in view past
/// the plate, and from the whole source. A ray from p to a source point q (at y = 2) is at
/// height y over x = p.x + (q.x − p.x)·y/2, so it passes the plate's edge (x = 0) at both of
/// the plate's faces where q.x ≥ −p.x·(2/y − 1) for y at its bottom and its top.
fn exact(p: Vec3) -> (f64, f64) {
    exact_with(Occluder::Plate, p)
}

fn exact_with(occluder: Occluder, p: Vec3) -> (f64, f64) {
    // The source point q.x at which the ray at height y reaches x = edge.
    let through = |edge: f32, y: f32| (edge - p.x * (1.0 - y / 2.0)) * 2.0 / y;
    let seen = match occluder {
        Occluder::Plate => source_part(
            p,
            through(0.0, PLATE_BOTTOM).max(through(0.0, PLATE_TOP)),
            HALF,
        ),
        Occluder::Rod { side } => {
            // Blocked where the ray's x over the rod's heights meets [−side/2, side/2].
            let (h, y0, y1) = (side / 2.0, 1.0 - side / 2.0, 1.0 + side / 2.0);
            let a = through(-h, y0).min(through(-h, y1));
            let b = through(h, y0).max(through(h, y1));
            source_part(p, -HALF, a) + source_part(p, b, HALF)
        }
    };
    (seen, source_part(p, -HALF, HALF))
}

fn bake(settings: BakeSettings) -> Engine {
    bake_with(Occluder::Plate, settings)
}

fn bake_with(occluder: Occluder, settings: BakeSettings) -> Engine {
    let mut e = Engine::new(scene_with(occluder), settings, Backend::Cpu).unwrap();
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

/// Floor points across the penumbra (x from −0.24 to 0.24 m), on and off the source's axis.
fn penumbra_points() -> Vec<(Vec3, Vec3)> {
    let mut points = Vec::new();
    for z in [0.0f32, 0.17] {
        for k in -12..=12 {
            points.push((Vec3::new(k as f32 * 0.02, 0.0, z), Vec3::Y));
        }
    }
    points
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
        let (e, full) = exact_with(occluder, p);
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
    let (full, _) = exact(lit[0].0);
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
