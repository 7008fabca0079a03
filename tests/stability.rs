//! Hard cases stay numerically stable: tiny and huge scales, intensities nine decades apart,
//! grazing receivers, lights touching surfaces, coincident faces, degenerate and sliver
//! triangles, a light inside geometry, lights of zero size or power, and a million-step
//! add/subtract history. Every output (lightmap, probes, error estimate) is checked for
//! NaN/Inf and negative light after convergence; converged values are checked against
//! analytic values or the Monte Carlo reference.

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::{accumulate, AccumulateSettings, Backend, BatchEntry, Epoch};
use kiln::engine::{Engine, StepBudget};
use kiln::lightmap::Lightmap;
use kiln::reference::{Part, Reference};
use kiln::scene::demo::{box_mesh, quad_mesh, SceneBuilder};
use kiln::scene::{Aperture, EmissionProfile, Intensity, Light, Material, Mesh, Scene};
use kiln::settings::BakeSettings;
use kiln::trace::SceneBvh;
use kiln::virtual_light::VirtualLight;

fn settings(texels_per_metre: f32) -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = texels_per_metre;
    s.paths.paths = 3_000;
    s.clusters.budget = 128;
    s.accumulate.shadow_samples = 2;
    s
}

fn bake(scene: Scene, s: BakeSettings) -> Engine {
    let mut e = Engine::new(scene, s, Backend::Cpu).unwrap();
    e.run_to_convergence(StepBudget::default(), 100_000)
        .unwrap();
    assert!(e.converged());
    e
}

/// Every output finite and non-negative: lightmap accumulators and their view, the estimate,
/// probes at the given points.
fn assert_sane(e: &Engine, points: &[(Vec3, Vec3)], what: &str) {
    for (p, page) in e.lightmap().pages.iter().enumerate() {
        assert!(
            page.sums.iter().flatten().all(|&s| s >= 0),
            "{what}: negative light in page {p}"
        );
        let view = kiln::lightmap::export::page_view(e.lightmap(), e.atlas(), p);
        assert!(
            view.iter().flatten().all(|x| x.is_finite() && *x >= 0.0),
            "{what}: non-finite or negative texel in page {p}"
        );
    }
    let est = e.estimate();
    for v in [
        est.invalid_flux,
        est.relative,
        est.rms_lux,
        est.max_tile_lux,
    ] {
        assert!(v.is_finite() && v >= 0.0, "{what}: estimate {est:?}");
    }
    assert!(e
        .tile_estimates()
        .iter()
        .all(|(_, x)| x.is_finite() && *x >= 0.0));
    for (i, v) in e.probe_lights(points).iter().enumerate() {
        assert!(
            v.is_finite() && v.min_element() >= 0.0,
            "{what}: probe {i} = {v}"
        );
    }
}

/// A builder holding a 20 m black floor at y = 0 facing up; returns it with the black material.
fn black_floor() -> (SceneBuilder, kiln::scene::MaterialId) {
    floor_of(0.0)
}

/// A builder holding a 20 m floor of albedo `albedo` at y = 0 facing up, and its material.
fn floor_of(albedo: f32) -> (SceneBuilder, kiln::scene::MaterialId) {
    let mut b = SceneBuilder::default();
    let material = b.material(Material::diffuse(
        format!("albedo {albedo}"),
        Vec3::splat(albedo),
    ));
    b.floor(20.0, material);
    (b, material)
}

fn point(position: Vec3, candela: f32) -> Light {
    Light {
        range: None,
        name: "point".into(),
        position,
        rotation: Quat::IDENTITY,
        aperture: Aperture::Point,
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Candela(candela),
        color: Vec3::ONE,
    }
}

/// A 1 m Lambertian panel of 1000 lm standing on the floor at x = −5 (its bottom edge
/// touching it), facing +X.
fn standing_panel() -> Light {
    Light {
        range: None,
        name: "panel".into(),
        position: Vec3::new(-5.0, 0.5, 0.0),
        rotation: Quat::from_rotation_y(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: 1.0,
            height: 1.0,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Lumens(1000.0),
        color: Vec3::ONE,
    }
}

/// A grey floor (side 8·s), a box on it (side s), a point light at height 2·s: the same room
/// at any scale `s` (metres), the light scaled by s² so illuminance stays the same.
fn room(s: f32) -> Scene {
    let mut b = SceneBuilder::default();
    let grey = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(-4.0, 0.0, 4.0),
        Vec3::new(8.0, 0.0, 0.0),
        Vec3::new(0.0, 0.0, -8.0),
    ));
    b.object(
        "floor",
        floor,
        Affine3A::from_scale(Vec3::splat(s)),
        vec![grey],
    );
    let cube = b.mesh(box_mesh("cube", Vec3::ONE, false));
    b.object(
        "cube",
        cube,
        Affine3A::from_scale_rotation_translation(
            Vec3::splat(s),
            Quat::IDENTITY,
            Vec3::new(1.0, 0.5, 0.0) * s,
        ),
        vec![grey],
    );
    b.light(point(Vec3::new(0.0, 2.0, 0.0) * s, 100.0 * s * s));
    b.finish()
}

/// From 1 mm to 10 km the same room gives the same illuminance: direct exactly as the
/// analytic value, total as at 1 m.
#[test]
fn tiny_and_huge_scales_give_the_same_light() {
    let unit_points = [
        (Vec3::new(0.0, 0.0, 0.0), Vec3::Y),
        (Vec3::new(-2.0, 0.0, 1.5), Vec3::Y),
        (Vec3::new(2.5, 0.0, 0.0), Vec3::Y),
    ];
    let mut at_one = Vec::new();
    for s in [1.0f32, 1e-3, 1e4] {
        let points: Vec<(Vec3, Vec3)> = unit_points.iter().map(|(p, n)| (*p * s, *n)).collect();
        let e = bake(room(s), settings(2.0 / s));
        assert_sane(&e, &points, &format!("scale {s}"));
        let got = e.probe_lights(&points);
        // Directly under the light: 100 cd at 2 units plus what the room bounces.
        let direct = 100.0 / 4.0;
        assert!(
            got[0].y > direct * 0.999,
            "scale {s}: {} below direct {direct}",
            got[0].y
        );
        if s == 1.0 {
            at_one = got;
        } else {
            // 1% of the value, or 0.1% of the direct light where the value is near zero
            // (a point in the box's shadow, lit only by a faint second bounce).
            for (a, b) in got.iter().zip(&at_one) {
                assert!(
                    (a.y - b.y).abs() <= 0.01 * b.y + 1e-3 * direct,
                    "scale {s}: {a} vs {b} at 1 m"
                );
            }
        }
    }
}

/// A 1e-3 cd and a 1e7 cd light in one scene, behind a wall from each other: the bright side
/// is right to 1%, the dim side right to the fixed-point resolution the bright light sets.
#[test]
fn intensities_ten_decades_apart_in_one_scene() {
    let (mut b, black) = black_floor();
    let wall = b.mesh(box_mesh("wall", Vec3::new(0.1, 20.0, 20.0), false));
    b.object(
        "wall",
        wall,
        Affine3A::from_translation(Vec3::new(0.0, 10.0, 0.0)),
        vec![black],
    );
    b.light(point(Vec3::new(-3.0, 2.0, 0.0), 1e-3));
    b.light(point(Vec3::new(3.0, 2.0, 0.0), 1e7));
    let scene = b.finish();
    let points = [
        (Vec3::new(-3.0, 0.0, 0.0), Vec3::Y),
        (Vec3::new(3.0, 0.0, 0.0), Vec3::Y),
    ];
    let e = bake(scene, settings(1.0));
    assert_sane(&e, &points, "ten decades");
    let got = e.probe_lights(&points);
    let (dim, bright) = (1e-3 / 4.0, 1e7 / 4.0);
    assert!(
        (got[1].y - bright).abs() < 0.01 * bright,
        "bright {}",
        got[1].y
    );
    let resolution = 1.0 / e.lightmap().scale;
    assert!(
        (got[0].y - dim).abs() < 0.01 * dim + 4.0 * resolution,
        "dim {} vs {dim} (resolution {resolution} lx)",
        got[0].y
    );
    // The lightmap texel under the dim light is within its resolution too.
    let lm = e.probe_lightmap(&points[..1])[0].unwrap().y;
    assert!(
        (lm - dim).abs() < 0.05 * dim + 8.0 * resolution,
        "dim texel {lm}"
    );
}

/// Receivers at 89.9° to a point light and beside a rectangle touching the floor.
#[test]
fn grazing_receivers_and_a_light_touching_a_surface() {
    let (mut b, _) = black_floor();
    let h = 0.01f32;
    b.light(point(Vec3::new(0.0, h, 0.0), 100.0));
    // A 1 m Lambertian panel standing on the floor (bottom edge touching it), facing +X.
    b.light(standing_panel());
    let scene = b.finish();
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    // 89.9° from the normal: x = h·tan(89.9°).
    let x = h * (89.9f32).to_radians().tan();
    let mut points = vec![(Vec3::new(x, 0.0, 0.0), Vec3::Y)];
    // Approaching the panel's touching edge: 10 cm, 1 mm, 10 µm in front of it.
    for d in [0.1f32, 1e-3, 1e-5] {
        points.push((Vec3::new(-5.0 + d, 0.0, 0.0), Vec3::Y));
    }
    let mut s = settings(1.0);
    s.accumulate.shadow_samples = 16;
    let e = bake(scene, s);
    assert_sane(&e, &points, "grazing");
    let got = e.probe_lights(&points);
    let exact = 100.0 * h / (h * h + x * x).powf(1.5);
    // The grazing point also sees the panel 5.7 m away: take that from the reference.
    let panel_there = reference
        .irradiance(points[0].0, Vec3::Y, Part::Direct, 4_000, 5)
        .mean
        .y
        - exact;
    assert!(
        (got[0].y - exact - panel_there).abs() < 0.01 * (exact + panel_there),
        "89.9°: {} vs {exact} + {panel_there}",
        got[0].y
    );
    // Near the touching edge a Lambertian emitter gives at most π·L/2 on a perpendicular
    // receiver (the limit of a half-space): bounded, no 1/d² spike. The polygon light's
    // irradiance is Lambert's contour integral, finite at contact; the Monte Carlo
    // reference (uniform area sampling) has unbounded variance there, so the analytic
    // contour integral judges these points.
    let luminance = 1000.0 / std::f32::consts::PI;
    let limit = std::f32::consts::PI * luminance / 2.0;
    let panel = [
        Vec3::new(-5.0, 0.0, -0.5),
        Vec3::new(-5.0, 0.0, 0.5),
        Vec3::new(-5.0, 1.0, 0.5),
        Vec3::new(-5.0, 1.0, -0.5),
    ];
    for (k, g) in got[1..].iter().enumerate() {
        let exact = lambert_contour(points[k + 1].0, Vec3::Y, &panel, luminance);
        assert!(g.y <= limit * 1.001, "{k}: {} above the bound {limit}", g.y);
        assert!(
            (g.y - exact).abs() < 0.01 * exact,
            "{k}: {} vs {exact}",
            g.y
        );
    }
    let far = reference.irradiance(points[1].0, Vec3::Y, Part::Direct, 20_000, 9);
    assert!((got[1].y - far.mean.y).abs() < 4.0 * far.std_error.y + 0.01 * far.mean.y);
}

/// A grazing light and a sliver occluder: a 1 m panel standing on the floor (facing +X, so
/// its light reaches the floor at low elevation) and a 2 mm rod standing 0.2 m in front of
/// it, whose shadow on the panel is a strip a few millimetres wide, narrower than the
/// spacing of the penumbra detector's rays. Every output stays finite and non-negative; the
/// probes (refined to the default tolerance) read the panel minus the rod's strip, clipped
/// exactly, within 1%; and the lightmap never exceeds the unoccluded panel.
#[test]
fn a_grazing_light_and_a_sliver_occluder() {
    let (mut b, black) = black_floor();
    b.light(standing_panel());
    let (rod_x, side) = (-4.8f32, 0.002f32);
    let rod = b.mesh(box_mesh("rod", Vec3::new(side, 1.2, side), false));
    b.object(
        "rod",
        rod,
        Affine3A::from_translation(Vec3::new(rod_x, 0.6, 0.0)),
        vec![black],
    );
    let scene = b.finish();
    let mut s = settings(8.0);
    s.accumulate.shadow_samples = 16;
    let e = bake(scene, s);
    let mut points = Vec::new();
    for x in [-4.5f32, -3.0] {
        for k in -10..=10 {
            points.push((Vec3::new(x, 0.0, k as f32 * 0.005), Vec3::Y));
        }
    }
    assert_sane(&e, &points, "grazing sliver");
    let luminance = 1000.0 / std::f32::consts::PI;
    let panel = |z0: f32, z1: f32| {
        let (z0, z1) = (z0.max(-0.5), z1.min(0.5));
        [
            Vec3::new(-5.0, 0.0, z0),
            Vec3::new(-5.0, 0.0, z1),
            Vec3::new(-5.0, 1.0, z1),
            Vec3::new(-5.0, 1.0, z0),
        ]
    };
    let got = e.probe_lights(&points);
    for (&(p, n), g) in points.iter().zip(&got) {
        // The rod's square section seen from p, cast onto the panel's plane (x = −5): it
        // covers the panel's whole height, as the rod is taller than the panel in view.
        let cast = |cx: f32, cz: f32| p.z + (cz - p.z) * (-5.0 - p.x) / (cx - p.x);
        let zs: Vec<f32> = [(-1.0f32, -1.0f32), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)]
            .iter()
            .map(|(a, c)| cast(rod_x + a * side / 2.0, c * side / 2.0))
            .collect();
        let lo = zs.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = zs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let full = lambert_contour(p, n, &panel(-0.5, 0.5), luminance);
        let mut exact = 0.0;
        if lo > -0.5 {
            exact += lambert_contour(p, n, &panel(-0.5, lo), luminance);
        }
        if hi < 0.5 {
            exact += lambert_contour(p, n, &panel(hi, 0.5), luminance);
        }
        assert!(exact < full, "{p}: the rod hides part of the panel");
        assert!(
            (g.y - exact).abs() <= 0.01 * exact,
            "{p}: {} vs {exact} (unoccluded {full})",
            g.y
        );
    }
    // The lightmap, sampled bilinearly between texels up to one texel (1/8 m) nearer the
    // panel, never exceeds the unoccluded panel there.
    let lightmap = e.probe_lightmap(&points);
    for (&(p, n), light) in points.iter().zip(&lightmap) {
        let light = light.expect("the floor is lightmapped");
        let nearer = p - Vec3::X * 0.125;
        let bound = lambert_contour(nearer, n, &panel(-0.5, 0.5), luminance);
        assert!(light.y <= bound * 1.001, "{p}: {light} above {bound}");
    }
}

/// A clustered polygon light lies on the surface its VPLs came from, its vertices coplanar
/// only to rounding. The surface's own receivers inside it are on its horizon and get
/// nothing — in the f64 specification and in the kernel (before the rule, a receiver inside
/// saw the rounding noise as its whole hemisphere: π·L). A receiver facing it at 1 mm gets
/// almost π·L, one tilted 45° towards it from just beside and above its edge gets light.
#[test]
fn a_polygon_light_on_its_own_surface_lights_none_of_it() {
    let polygon = VirtualLight::Polygon {
        vertices: vec![
            Vec3::new(-0.5, -1e-7, -0.5),
            Vec3::new(0.5, 1e-7, -0.5),
            Vec3::new(0.5, 2e-7, 0.5),
            Vec3::new(-0.5, 0.0, 0.5),
        ],
        normal: Vec3::Y,
        radiance: Vec3::splat(10.0),
        shadow_points: Default::default(),
    };
    let epoch = Epoch::of_state(std::sync::Arc::new(kiln::scene::SceneState::empty()));
    let settings = AccumulateSettings {
        shadow_samples: 4,
        ..Default::default()
    };
    let targets = kiln::accumulate::shadow_targets(&polygon, &settings);
    let batch = kiln::accumulate::kernel::pack(&[(&polygon, false, &targets[..])]);
    let kernel = |x: Vec3, n: Vec3| {
        kiln::accumulate::kernel::point_irradiance(x, n, &batch, &epoch.layout).y
    };
    for x in [
        Vec3::ZERO,
        Vec3::new(0.3, 0.0, -0.2),
        Vec3::new(-0.49, 0.0, 0.49),
    ] {
        assert_eq!(polygon.irradiance(x, Vec3::Y).y, 0.0, "spec at {x}");
        assert_eq!(kernel(x, Vec3::Y), 0.0, "kernel at {x}");
    }
    let pi_l = std::f32::consts::PI * 10.0;
    let facing = kernel(Vec3::new(0.0, 1e-3, 0.0), Vec3::NEG_Y);
    assert!(
        facing > 0.99 * pi_l && facing <= pi_l * 1.0001,
        "facing: {facing}"
    );
    let tilted = Vec3::new(-1.0, 1.0, 0.0).normalize();
    let beside = Vec3::new(0.6, 0.1, 0.0);
    let edge = kernel(beside, tilted);
    let spec = polygon.irradiance(beside, tilted).y;
    assert!(
        edge > 0.05 * pi_l && edge < pi_l,
        "tilted at the edge: {edge}"
    );
    assert!(
        (spec - edge).abs() < 1e-3 * edge,
        "spec {spec}, kernel {edge}"
    );
}

/// Irradiance at (p, n) from a Lambertian polygon of luminance `l` (Lambert's formula:
/// E = L/2 · Σ θᵢ · n·m̂ᵢ over the edges, m̂ᵢ the unit normal of the plane through p and edge i).
fn lambert_contour(p: Vec3, n: Vec3, vertices: &[Vec3], l: f32) -> f32 {
    let mut sum = 0.0f64;
    for i in 0..vertices.len() {
        let a = (vertices[i] - p).as_dvec3().normalize();
        let b = (vertices[(i + 1) % vertices.len()] - p)
            .as_dvec3()
            .normalize();
        let theta = a.dot(b).clamp(-1.0, 1.0).acos();
        let m = a.cross(b).normalize_or_zero();
        sum += theta * m.dot(n.as_dvec3());
    }
    (l as f64 * 0.5 * sum.abs()) as f32
}

/// Coincident faces, zero-area and sliver triangles, a light shut inside a box, a light of
/// zero size and one of zero power: all bake to finite, non-negative light that agrees with
/// the reference. (A zero-size
/// Lambertian panel used to give NaN: its polygon light divided by zero area.)
#[test]
fn degenerate_geometry_and_lights() {
    let mut b = SceneBuilder::default();
    let white = b.material(Material::diffuse("white", Vec3::splat(0.8)));
    let red = b.material(Material::diffuse("red", Vec3::new(0.8, 0.1, 0.1)));
    let floor = || {
        quad_mesh(
            "floor",
            Vec3::new(-3.0, 0.0, 3.0),
            Vec3::new(6.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, -6.0),
        )
    };
    // Two coincident floors of different colours.
    let f1 = b.mesh(floor());
    let f2 = b.mesh(floor());
    b.object("floor_white", f1, Affine3A::IDENTITY, vec![white]);
    b.object("floor_red", f2, Affine3A::IDENTITY, vec![red]);
    // A zero-area triangle (three collinear corners) and a 1e-7 m sliver.
    let weird = Mesh::new(
        "weird",
        vec![
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(2.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 1.0),
            Vec3::new(1.0, 1.0, 1.0 + 1e-7),
            Vec3::new(2.0, 1.0, 1.0),
        ],
        None,
        None,
        vec![[0, 1, 2], [3, 4, 5], [0, 3, 1]],
        vec![0, 0, 0],
    )
    .unwrap();
    let weird = b.mesh(weird);
    b.object("weird", weird, Affine3A::IDENTITY, vec![white]);
    // A closed box with a light inside, away from the rest.
    let closed = b.mesh(box_mesh("closed", Vec3::splat(0.5), false));
    b.object(
        "closed",
        closed,
        Affine3A::from_translation(Vec3::new(-2.0, 0.55, -2.0)),
        vec![white],
    );
    b.light(point(Vec3::new(-2.0, 0.55, -2.0), 1e4));
    // Zero-size area light and a zero-power one, plus a normal light.
    b.light(Light {
        range: None,
        name: "zero_size".into(),
        position: Vec3::new(1.0, 2.0, -1.0),
        rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: 0.0,
            height: 0.0,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Candela(50.0),
        color: Vec3::ONE,
    });
    b.light(Light {
        intensity: Intensity::Lumens(0.0),
        name: "dark".into(),
        ..point(Vec3::new(0.0, 2.0, 2.0), 0.0)
    });
    b.light(point(Vec3::new(0.5, 2.5, 0.5), 200.0));
    let scene = b.finish();
    let points = [
        (Vec3::new(0.5, 0.0, 0.5), Vec3::Y),
        (Vec3::new(1.0, 0.0, -1.0), Vec3::Y),
        (Vec3::new(-2.0, 0.0, -1.7), Vec3::Y),
    ];
    let state = scene.current().clone();
    // The default paths and budget: the light shut in the box takes 98% of the paths (they
    // are shared by flux), and the bounce these points get (up to a quarter of their light)
    // needs the rest to be more than a few dozen.
    let mut s = settings(2.0);
    s.paths.paths = BakeSettings::default().paths.paths;
    s.clusters.budget = BakeSettings::default().clusters.budget;
    let e = bake(scene, s);
    assert_sane(&e, &points, "degenerate");
    // The zero-size panel acts as the point it shrank to (cosine profile, Φ = π·I): 50 cd
    // straight down onto the floor 2 m below, plus the 200 cd light and bounces.
    let got = e.probe_lights(&points);
    assert!(
        got[1].y >= 50.0 / 4.0 * 0.999,
        "zero-size panel: {}",
        got[1].y
    );
    // Converged, the degenerate scene agrees with the Monte Carlo reference, which shares
    // only the ray queries. The first point's ray to the 200 cd light grazes the edge of
    // the triangle over it (x + z = 1 at y = 1): both count it blocked, so the point sees
    // only the zero-size panel and bounces. The third sits under the closed box, 5 cm above
    // the floor: lit through the gap, not by the light inside.
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    for (k, ((p, n), g)) in points.iter().zip(&got).enumerate() {
        let r = reference.irradiance(*p, *n, Part::Total, 4_000, 40 + k as u64);
        println!(
            "degenerate {p}: pipeline {:.3} lx, reference {:.3} ± {:.3} lx",
            g.y, r.mean.y, r.std_error.y
        );
        assert!(
            (g.y - r.mean.y).abs() < 0.05 * r.mean.y + 4.0 * r.std_error.y,
            "{p}: {} vs reference {} ± {}",
            g.y,
            r.mean.y,
            r.std_error.y
        );
    }
}

/// A light shut inside a closed box lights nothing outside it: no path leaves a closed box,
/// so every probe on the floor around and under it, and every floor texel, must be dark.
/// (Cluster polygons grown past their VPLs used to overhang the box's edges and shine out:
/// ~800 lx 5 cm beside a box around 10⁴ cd.)
#[test]
fn a_light_shut_in_a_box_lights_nothing_outside() {
    let (mut b, _) = black_floor();
    let white = b.material(Material::diffuse("white", Vec3::splat(0.8)));
    let closed = b.mesh(box_mesh("closed", Vec3::splat(0.5), false));
    let centre = Vec3::new(0.0, 0.55, 0.0);
    b.object(
        "closed",
        closed,
        Affine3A::from_translation(centre),
        vec![white],
    );
    b.light(point(centre, 1e4));
    let e = bake(b.finish(), settings(8.0));
    let mut outside = Vec::new();
    for i in -6..=6 {
        for j in -6..=6 {
            let p = Vec3::new(i as f32 * 0.1, 0.0, j as f32 * 0.1);
            outside.push((p, Vec3::Y));
        }
    }
    // Just outside the walls, facing them.
    for (p, n) in [
        (Vec3::new(0.27, 0.55, 0.0), Vec3::NEG_X),
        (Vec3::new(0.0, 0.82, 0.0), Vec3::NEG_Y),
        (Vec3::new(0.0, 0.55, -0.27), Vec3::Z),
    ] {
        outside.push((p, n));
    }
    assert_sane(&e, &outside, "shut light");
    // Inside, the walls are lit (a sanity check that the light is there).
    let inside = e.probe_lights(&[(Vec3::new(0.0, 0.31, 0.0), Vec3::Y)])[0].y;
    assert!(inside > 1e4 / 0.0625 * 0.9, "inside: {inside}");
    let lit: Vec<(Vec3, f32)> = e
        .probe_lights(&outside)
        .iter()
        .zip(&outside)
        .filter(|(v, _)| v.max_element() > 0.0)
        .map(|(v, (p, _))| (*p, v.max_element()))
        .collect();
    assert!(lit.is_empty(), "light leaks out of the box: {lit:?}");
    // The floor's lightmap: every texel dark.
    let floor_texels: f64 = e
        .lightmap()
        .pages
        .iter()
        .enumerate()
        .map(|(p, _)| {
            kiln::lightmap::export::page_view(e.lightmap(), e.atlas(), p)
                .iter()
                .zip(&e.atlas().pages[p].texels)
                .filter(|(_, t)| t.as_ref().is_some_and(|t| t.object.0 == 0))
                .map(|(v, _)| v[1] as f64)
                .sum::<f64>()
        })
        .sum();
    assert_eq!(floor_texels, 0.0, "the floor outside the box is lit");
}

/// VPLs touching receivers: a grey floor lit by a point light meets a black wall. The floor's
/// clustered light touches the wall's receivers, yet the wall's irradiance stays finite and
/// smooth down to 10 µm from the corner (Lambert's contour integral has no 1/d² term) and
/// under the physical bound: direct + ρ·E_floor,max/2 (a floor of radiance at most
/// ρ·E_floor,max/π filling the lower half of a vertical receiver's hemisphere).
#[test]
fn vpls_touching_receivers_stay_finite_and_bounded() {
    let (mut b, _) = floor_of(0.5);
    let black = b.material(Material::diffuse("black", Vec3::ZERO));
    let wall = b.mesh(box_mesh("wall", Vec3::new(0.1, 2.0, 6.0), false));
    b.object(
        "wall",
        wall,
        Affine3A::from_translation(Vec3::new(3.05, 1.0, 0.0)),
        vec![black],
    );
    let light = Vec3::new(2.0, 1.0, 0.0);
    b.light(point(light, 1000.0));
    let heights = [0.1f32, 1e-3, 1e-5];
    let points: Vec<(Vec3, Vec3)> = heights
        .iter()
        .map(|&y| (Vec3::new(3.0, y, 0.0), Vec3::NEG_X))
        .collect();
    let e = bake(b.finish(), settings(4.0));
    assert_sane(&e, &points, "touching");
    let got = e.probe_lights(&points);
    let e_floor_max = 1000.0; // 1000 cd at 1 m, straight down
    for (k, (p, _)) in points.iter().enumerate() {
        let d = light - p.to_owned();
        let direct = 1000.0 * d.x.abs() / d.length().powi(3);
        let bound = direct + 0.5 * e_floor_max / 2.0;
        assert!(
            got[k].y >= direct * 0.999 && got[k].y <= bound,
            "{} m above the floor: {} outside [{direct}, {bound}]",
            heights[k],
            got[k].y
        );
    }
    // Approaching the corner converges: 1 mm and 10 µm above the floor agree to 2%.
    assert!(
        (got[2].y - got[1].y).abs() < 0.02 * got[1].y,
        "spike towards the corner: {} at 1 mm, {} at 10 µm",
        got[1].y,
        got[2].y
    );
}

/// VPLs just behind receivers: a 1 mm plate lit from above over a black floor. Its top carries
/// VPLs a millimetre from the receivers of its underside, which nothing lights: they stay 0.
#[test]
fn vpls_just_behind_receivers_light_nothing() {
    let (mut b, _) = black_floor();
    let white = b.material(Material::diffuse("white", Vec3::splat(0.8)));
    let plate = b.mesh(box_mesh("plate", Vec3::new(2.0, 0.001, 2.0), false));
    b.object(
        "plate",
        plate,
        Affine3A::from_translation(Vec3::new(0.0, 1.0, 0.0)),
        vec![white],
    );
    b.light(point(Vec3::new(0.0, 2.0, 0.0), 1000.0));
    let under: Vec<(Vec3, Vec3)> = (-4..=4)
        .map(|i| (Vec3::new(i as f32 * 0.2, 0.9995, 0.1), Vec3::NEG_Y))
        .collect();
    let e = bake(b.finish(), settings(8.0));
    assert_sane(&e, &under, "behind");
    let top = e.probe_lights(&[(Vec3::new(0.0, 1.0005, 0.0), Vec3::Y)])[0].y;
    assert!(top >= 1000.0 * 0.999, "top of the plate: {top}");
    let got = e.probe_lights(&under);
    assert!(
        got.iter().all(|v| *v == Vec3::ZERO),
        "the plate's underside is lit: {got:?}"
    );
    // Every underside texel of the plate (object 1, normal −Y) is dark.
    for p in 0..e.atlas().pages.len() {
        let view = kiln::lightmap::export::page_view(e.lightmap(), e.atlas(), p);
        for (v, t) in view.iter().zip(&e.atlas().pages[p].texels) {
            if let Some(t) = t {
                if t.object.0 == 1 && t.normal.y < -0.9 {
                    assert_eq!(v[1], 0.0, "underside texel at {} is lit", t.position);
                }
            }
        }
    }
}

/// A million adds and subtracts of real quantized contributions, in random order, return
/// the accumulators to zero bit for bit (a float sum of the same history drifts); and a
/// history of mixed batches through the accumulation ends equal to one fresh accumulation.
#[test]
fn a_million_step_add_subtract_history_is_exact() {
    let scene = kiln::scene::demo::cornell();
    let state = scene.current().clone();
    let atlas = kiln::atlas::Atlas::build(
        &state,
        &kiln::atlas::AtlasSettings {
            texels_per_metre: 3.0,
            ..Default::default()
        },
        None,
    )
    .unwrap();
    let epoch = Epoch::of_state(state);
    let scale = kiln::lightmap::scale_for_flux(1e4);
    let settings = AccumulateSettings {
        shadow_samples: 2,
        ..Default::default()
    };
    let mut seed = 0x1234_5678_9abc_def0u64;
    let mut rand = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    // 24 lights over nine decades of intensity.
    let lights: Vec<VirtualLight> = (0..24)
        .map(|k| {
            let p = Vec3::new(
                rand() as f32 * 1.6 - 0.8,
                0.3 + rand() as f32 * 1.5,
                rand() as f32 * 1.6 - 0.8,
            );
            let i = 10f32.powf(-3.0 + 9.0 * (k as f32 / 23.0));
            VirtualLight::Point {
                position: p,
                rotation: Quat::IDENTITY,
                profile: EmissionProfile::Isotropic,
                intensity: Vec3::new(1.0, 0.6, 0.3) * i,
                min_distance: 0.0,
                range: None,
            }
        })
        .collect();
    let single = |l: &VirtualLight| {
        let mut lm = Lightmap::new(&atlas, scale);
        accumulate(
            &mut lm,
            &atlas,
            &[BatchEntry {
                light: l.clone(),
                sign: 1,
                epoch: epoch.clone(),
            }],
            &settings,
        );
        lm.pages[0].sums.clone()
    };
    let deltas: Vec<Vec<[i64; 3]>> = lights.iter().map(single).collect();
    let texels = deltas[0].len();
    // The history, on 64 texels spread over the page (all texels would only be slower).
    let picks: Vec<usize> = (0..64).map(|i| i * texels / 64).collect();
    let mut acc = vec![[0i64; 3]; picks.len()];
    let mut float = vec![[0f64; 3]; picks.len()];
    let mut count = vec![0i64; lights.len()];
    for _ in 0..1_000_000 {
        let l = (rand() * lights.len() as f64) as usize % lights.len();
        let sign = if count[l] > 0 && rand() < 0.5 { -1 } else { 1 };
        count[l] += sign;
        for (slot, &t) in picks.iter().enumerate() {
            for c in 0..3 {
                let d = deltas[l][t][c];
                acc[slot][c] = acc[slot][c].wrapping_add(d * sign);
                float[slot][c] += sign as f64 * d as f64 / scale as f64;
            }
        }
    }
    for (l, n) in count.iter().enumerate() {
        for (slot, &t) in picks.iter().enumerate() {
            for c in 0..3 {
                acc[slot][c] = acc[slot][c].wrapping_sub(deltas[l][t][c] * n);
                float[slot][c] -= *n as f64 * deltas[l][t][c] as f64 / scale as f64;
            }
        }
    }
    assert!(
        acc.iter().all(|a| *a == [0; 3]),
        "the fixed-point history did not cancel"
    );
    // The same history in floating point leaves residue (what fixed point is for).
    assert!(float.iter().flatten().any(|x| *x != 0.0));

    // Through the accumulation: 2,000 random ops in batches of random size and sign mix.
    let mut lm = Lightmap::new(&atlas, scale);
    let mut count = vec![0i64; lights.len()];
    let mut batch = Vec::new();
    for step in 0..2_000 {
        let l = (rand() * lights.len() as f64) as usize % lights.len();
        let sign: i8 = if count[l] > 0 && rand() < 0.5 { -1 } else { 1 };
        count[l] += sign as i64;
        batch.push(BatchEntry {
            light: lights[l].clone(),
            sign,
            epoch: epoch.clone(),
        });
        if rand() < 0.05 || step == 1_999 {
            accumulate(&mut lm, &atlas, &batch, &settings);
            batch.clear();
        }
    }
    let mut fresh = Lightmap::new(&atlas, scale);
    let net: Vec<BatchEntry> = count
        .iter()
        .enumerate()
        .flat_map(|(l, &n)| (0..n).map(move |_| l))
        .map(|l| BatchEntry {
            light: lights[l].clone(),
            sign: 1,
            epoch: epoch.clone(),
        })
        .collect();
    accumulate(&mut fresh, &atlas, &net, &settings);
    assert!(
        lm.pages[0].sums == fresh.pages[0].sums,
        "mixed batches differ from a fresh accumulation"
    );
}
