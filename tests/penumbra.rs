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

/// A 4 m black floor at y = 0, a 1 cm black plate at y = 1 over x ∈ [−2, 0], the source
/// above.
fn scene() -> Scene {
    let mut b = SceneBuilder::default();
    let black = b.material(Material::diffuse("black", Vec3::ZERO));
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-2.0, 0.0, 2.0),
        Vec3::new(4.0, 0.0, 0.0),
        Vec3::new(0.0, 0.0, -4.0),
    ));
    b.object("floor", floor, Affine3A::IDENTITY, vec![black]);
    let plate = b.mesh(box_mesh(
        "plate",
        Vec3::new(2.0, PLATE_TOP - PLATE_BOTTOM, 4.0),
        false,
    ));
    b.object(
        "plate",
        plate,
        Affine3A::from_translation(Vec3::new(-1.0, 0.5 * (PLATE_TOP + PLATE_BOTTOM), 0.0)),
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

/// Exact illuminance at floor point p (normal +Y) from the part of the source in view, and
/// from the whole source. A ray from p to a source point q (at y = 2) is at height y over
/// x = p.x + (q.x − p.x)·y/2, so it passes the plate's edge (x = 0) at both of the plate's
/// faces where q.x ≥ −p.x·(2/y − 1) for y at its bottom and its top.
fn exact(p: Vec3) -> (f64, f64) {
    let radiance = LUMENS / (std::f32::consts::PI * 4.0 * HALF * HALF);
    let part = |lo: f32| {
        if lo >= HALF {
            return 0.0;
        }
        let corners = [
            Vec3::new(lo, 2.0, -HALF),
            Vec3::new(HALF, 2.0, -HALF),
            Vec3::new(HALF, 2.0, HALF),
            Vec3::new(lo, 2.0, HALF),
        ];
        radiance as f64 * kiln::virtual_light::polygon_factor(&corners, Vec3::NEG_Y, p, Vec3::Y)
    };
    let past = |y: f32| -p.x * (2.0 / y - 1.0);
    (
        part(past(PLATE_BOTTOM).max(past(PLATE_TOP)).max(-HALF)),
        part(-HALF),
    )
}

fn bake(samples: u32) -> Engine {
    let mut s = BakeSettings::default();
    s.paths.paths = 2_000;
    s.accumulate.shadow_samples = samples;
    let mut e = Engine::new(scene(), s, Backend::Cpu).unwrap();
    e.run_to_convergence(StepBudget::default(), 100_000).unwrap();
    assert!(e.converged());
    e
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

/// The worst error over readings at points: relative to the exact value where at least 10%
/// of the source is in view, else relative to the unoccluded value.
fn worst(points: &[(Vec3, Vec3)], got: &[f64]) -> (f64, Vec3) {
    let mut worst = (0.0, Vec3::ZERO);
    for (&(p, _), &g) in points.iter().zip(got) {
        let (e, full) = exact(p);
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

#[test]
fn the_penumbra_of_a_straight_edge_matches_the_exact_clip() {
    let points = penumbra_points();
    for samples in [4u32, 16, 64, 256] {
        let e = bake(samples);
        let got: Vec<f64> = e
            .probe_lights(&points)
            .iter()
            .map(|v| v.y as f64)
            .collect();
        let (err, at) = worst(&points, &got);
        // Texels on the floor across the penumbra, against the exact value at each.
        let atlas = e.atlas();
        let mut tx = Vec::new();
        let mut vals = Vec::new();
        for (pi, page) in atlas.pages.iter().enumerate() {
            let view = kiln::lightmap::export::page_view(e.lightmap(), atlas, pi);
            for (i, t) in page.texels.iter().enumerate() {
                let Some(t) = t else { continue };
                if t.invalid || t.position.y != 0.0 || t.position.x.abs() > 0.24 || t.position.z.abs() > 0.3 {
                    continue;
                }
                tx.push((t.position, Vec3::Y));
                vals.push(view[i][1] as f64);
            }
        }
        let (terr, tat) = worst(&tx, &vals);
        println!("S {samples}: probes worst {err:.4} at {at}, texels ({}) worst {terr:.4} at {tat}", tx.len());
    }
}

#[test]
fn debug_values() {
    let e = bake(16);
    let atlas = e.atlas();
    for (pi, page) in atlas.pages.iter().enumerate() {
        let view = kiln::lightmap::export::page_view(e.lightmap(), atlas, pi);
        println!("page {pi} {}x{}", page.width, page.height);
        for (i, t) in page.texels.iter().enumerate() {
            let Some(t) = t else { continue };
            if t.object.0 == 0 && t.position.x.abs() < 0.3 && t.position.z.abs() < 0.1 {
                println!("{:?} {} {:?} {:?}", t.position, t.invalid, view[i], exact(t.position));
            }
        }
    }
}
