//! Accuracy against independent references, in the spirit of the CIE 171:2006 test cases:
//! analytic values where they exist (point source over a plane, a rectangular Lambertian
//! source, the integrating sphere), the Monte Carlo reference ([`kiln::reference`]) where
//! they do not (a box with occluders). The reference is checked against the analytic values
//! too, so it earns its place as the judge of the rest.

use glam::{Affine3A, Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::reference::{Part, Reference};
use kiln::scene::demo::{self, quad_mesh, SceneBuilder};
use kiln::scene::{Aperture, EmissionProfile, Intensity, Light, Material, Scene};
use kiln::settings::BakeSettings;
use kiln::trace::SceneBvh;

/// A 40 m black floor at y = 0 facing up, and one light.
fn floor_with(light: Light) -> Scene {
    let mut b = ground(0.0);
    b.light(light);
    b.finish()
}

/// A builder holding a 40 m floor of albedo `albedo` at y = 0, facing up.
fn ground(albedo: f32) -> SceneBuilder {
    let mut b = SceneBuilder::default();
    let material = b.material(Material::diffuse("ground", Vec3::splat(albedo)));
    b.floor(40.0, material);
    b
}

fn bake(scene: Scene, settings: BakeSettings) -> Engine {
    let mut e = Engine::new(scene, settings, Backend::Cpu).unwrap();
    e.run_to_convergence(StepBudget::default(), 100_000)
        .unwrap();
    e
}

fn rel(a: f32, b: f32) -> f32 {
    (a - b).abs() / b.abs().max(1e-30)
}

/// Small settings for what does not depend on them (direct light is exact per virtual light).
/// The default bake settings (the bar: the analytic cases at the defaults), with a
/// coarse lightmap: the probes read the baked lights, which texel density does not change.
fn defaults() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = 0.5;
    s
}

#[test]
fn point_source_over_a_plane() {
    let (h, intensity) = (2.0f32, 100.0f32);
    let scene = floor_with(Light {
        range: None,
        name: "bulb".into(),
        position: Vec3::new(0.0, h, 0.0),
        rotation: Quat::IDENTITY,
        aperture: Aperture::Point,
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Candela(intensity),
        color: Vec3::ONE,
    });
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let engine = bake(scene, defaults());
    let points: Vec<(Vec3, Vec3)> = [0.0f32, 1.0, 2.0, 4.0, 8.0]
        .iter()
        .map(|&x| (Vec3::new(x, 0.0, 0.0), Vec3::Y))
        .collect();
    let probes = engine.probe_lights(&points);
    for ((p, n), got) in points.iter().zip(&probes) {
        let exact = intensity * h / (h * h + p.x * p.x).powf(1.5);
        let r = reference.irradiance(*p, *n, Part::Direct, 16, 1).mean.y;
        assert!(
            rel(r, exact) < 1e-4,
            "reference at x={}: {r} vs {exact}",
            p.x
        );
        println!(
            "point source x = {} m: pipeline {:.4} lx, exact {exact:.4} lx ({:+.3}%)",
            p.x,
            got.y,
            100.0 * (got.y / exact - 1.0)
        );
        assert!(
            rel(got.y, exact) < 0.01,
            "pipeline at x={}: {} vs {exact}",
            p.x,
            got.y
        );
    }
}

/// Irradiance under the corner of an a×b Lambertian rectangle of luminance `l` at height c,
/// parallel to the receiver (the configuration factor of the classic tables, times π·L).
fn corner(a: f32, b: f32, c: f32, l: f32) -> f32 {
    let (x, y) = ((a / c) as f64, (b / c) as f64);
    let (sx, sy) = ((1.0 + x * x).sqrt(), (1.0 + y * y).sqrt());
    (l as f64 * 0.5 * (x / sx * (y / sx).atan() + y / sy * (x / sy).atan())) as f32
}

#[test]
fn rectangular_lambertian_source() {
    let (w, d, h, lumens) = (1.2f32, 0.6f32, 1.5f32, 3000.0f32);
    let scene = floor_with(Light {
        range: None,
        name: "panel".into(),
        position: Vec3::new(0.0, h, 0.0),
        // Local −Z (emission) turned to −Y.
        rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: w,
            height: d,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Lumens(lumens),
        color: Vec3::ONE,
    });
    // Luminance: Φ = π·L·A for a Lambertian emitter.
    let luminance = lumens / (std::f32::consts::PI * w * d);
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let engine = bake(scene, defaults());
    // Under the centre (four corner rectangles), under a corner, and outside (differences).
    let cases = [
        (
            Vec3::new(0.0, 0.0, 0.0),
            4.0 * corner(w / 2.0, d / 2.0, h, luminance),
        ),
        (Vec3::new(w / 2.0, 0.0, d / 2.0), corner(w, d, h, luminance)),
        (
            Vec3::new(w / 2.0 + 1.0, 0.0, d / 2.0),
            corner(w + 1.0, d, h, luminance) - corner(1.0, d, h, luminance),
        ),
    ];
    let points: Vec<(Vec3, Vec3)> = cases.iter().map(|(p, _)| (*p, Vec3::Y)).collect();
    let probes = engine.probe_lights(&points);
    for ((p, exact), got) in cases.iter().zip(&probes) {
        let r = reference.irradiance(*p, Vec3::Y, Part::Direct, 20_000, 7);
        assert!(
            (r.mean.y - exact).abs() < 4.0 * r.std_error.y + 1e-3 * exact,
            "reference at {p}: {} ± {} vs {exact}",
            r.mean.y,
            r.std_error.y
        );
        println!(
            "rectangle {p}: pipeline {:.3} lx, exact {exact:.3} lx ({:+.3}%), reference {:.3} ± {:.3}",
            got.y,
            100.0 * (got.y / exact - 1.0),
            r.mean.y,
            r.std_error.y
        );
        assert!(
            rel(got.y, *exact) < 0.01,
            "pipeline at {p}: {} vs {exact}",
            got.y
        );
    }
}

/// The integrating sphere: total irradiance on the wall is the direct one over 1 − ρ, held
/// to 2% at the default settings.
#[test]
fn integrating_sphere() {
    let (radius, albedo, candela) = (1.0f32, 0.5f32, 100.0f32);
    let scene = demo::furnace(radius, albedo, candela);
    let state = scene.current().clone();
    // A point on the tessellated wall (a facet's centre) and its inward normal.
    let object = state.objects.values().next().unwrap();
    let mesh = &state.meshes[&object.mesh];
    let [a, b, c] = mesh
        .triangle_positions(0)
        .map(|p| object.transform.transform_point3(p));
    let p = (a + b + c) / 3.0;
    let n = (b - a).cross(c - a).normalize();
    let n = if n.dot(-p) > 0.0 { n } else { -n };
    let direct = candela * n.dot(-p.normalize()) / p.length_squared();
    // The bounced light is uniform over the enclosure: ρ/(1−ρ) of the mean direct irradiance
    // Φ/A of the faceted wall.
    let area: f32 = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh
                .triangle_positions(t)
                .map(|p| object.transform.transform_point3(p));
            (b - a).cross(c - a).length() * 0.5
        })
        .sum();
    let flux = 4.0 * std::f32::consts::PI * candela;
    let total = direct + albedo / (1.0 - albedo) * flux / area;
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let r = reference.irradiance(p, n, Part::Total, 20_000, 3);
    assert!(
        (r.mean.y - total).abs() < 4.0 * r.std_error.y + 0.005 * total,
        "reference: {} ± {} vs {total}",
        r.mean.y,
        r.std_error.y
    );
    // At the defaults (N = 1024, 100,000 paths): −0.3% measured. Before shadow rays aimed
    // at the VPLs, disks on the curved wall sent them to points outside the sphere, and
    // the bake lost 13% here (N = 16,384 was needed to get within 2%).
    let engine = bake(scene, defaults());
    let got = engine.probe_lights(&[(p, n)])[0].y;
    println!(
        "integrating sphere: pipeline {got:.3} lx, analytic {total:.3} lx ({:+.3}%), reference {:.3} ± {:.3}",
        100.0 * (got / total - 1.0),
        r.mean.y,
        r.std_error.y
    );
    assert!(
        rel(got, total) < 0.02,
        "pipeline: {got} vs {total} (direct {direct})"
    );
}

/// A box with occluders (the cornell box), where only the reference can judge: total
/// irradiance at floor points in light and in the boxes' shadows.
#[test]
fn box_with_occluders_against_the_reference() {
    let scene = demo::cornell();
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let mut settings = BakeSettings::default();
    settings.atlas.texels_per_metre = 2.0;
    let engine = bake(scene, settings);
    let points: Vec<(Vec3, Vec3)> = [
        Vec3::new(0.0, 0.001, 0.0),
        Vec3::new(-0.8, 0.001, 0.6),
        Vec3::new(0.7, 0.001, -0.7),
        Vec3::new(0.4, 0.001, 0.8),
    ]
    .iter()
    .map(|&p| (p, Vec3::Y))
    .collect();
    let probes = engine.probe_lights(&points);
    for ((p, n), got) in points.iter().zip(&probes) {
        let r = reference.irradiance(*p, *n, Part::Total, 4_000, 11);
        eprintln!(
            "cornell floor {p}: pipeline {:.2} lx, reference {:.2} ± {:.2} lx ({:+.2}%)",
            got.y,
            r.mean.y,
            r.std_error.y,
            100.0 * (got.y - r.mean.y) / r.mean.y
        );
        assert!(
            (got.y - r.mean.y).abs() < 4.0 * r.std_error.y + 0.02 * r.mean.y,
            "pipeline at {p}: {} vs reference {} ± {}",
            got.y,
            r.mean.y,
            r.std_error.y
        );
    }
}

/// A sun over a grey ground beside a black wall whose faces it grazes: the ground gets the
/// sun alone (E_g = E⊥·sin elevation; it sees only the black wall and the sky), and points on
/// the wall low above the ground get the ground's bounce, ρ·E_g/2 for an unbounded ground (a
/// uniform Lambertian half-plane filling half of a vertical receiver's view), less the
/// little the finite ground misses, which the reference measures.
///
/// Two defects this case found, both fixed: shadow rays to a ground cluster's targets behind
/// a receiver's horizon counted as blocked (the wall got 52–71% of its bounce; S = 1:
/// 43–45%), and the sun's paths started on a disk up to 2.5× the scene's radius (89% of them
/// missed this scene, leaving 7 VPLs per m² of ground and noisy disks for clusters: points
/// scattered by ±15%). What is left: the cluster under the wall spans its footprint, which
/// holds no VPLs, so its radiance is spread over 10% too much area and the mean over the wall
/// is ~9% low (receivers 0.5 m from the wall: +3%). The test holds the mean to 12%.
#[test]
fn sun_over_a_ground_beside_a_wall() {
    let elevation = 60f32.to_radians();
    let (lux, albedo) = (2732.0f32, 0.5f32);
    let mut b = ground(albedo);
    let black = b.material(Material::diffuse("black", Vec3::ZERO));
    let wall = b.mesh(demo::box_mesh("wall", Vec3::new(0.1, 4.0, 10.0), false));
    b.object(
        "wall",
        wall,
        Affine3A::from_translation(Vec3::new(0.0, 2.0, 0.0)),
        vec![black],
    );
    // Travelling along (0, −sin e, −cos e): parallel to the wall's faces.
    let direction = Vec3::new(0.0, -elevation.sin(), -elevation.cos());
    b.light(Light {
        range: None,
        name: "sun".into(),
        position: Vec3::ZERO,
        rotation: Quat::from_rotation_arc(Vec3::NEG_Z, direction),
        aperture: Aperture::Directional {
            angular_radius: 0.0,
        },
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Lux(lux),
        color: Vec3::ONE,
    });
    let scene = b.finish();
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let engine = bake(scene, defaults());
    let e_ground = lux * elevation.sin();
    let ground = [(Vec3::new(3.0, 0.0, 2.0), Vec3::Y)];
    let got = engine.probe_lights(&ground)[0].y;
    assert!(rel(got, e_ground) < 0.01, "ground: {got} vs {e_ground}");
    let wall: Vec<(Vec3, Vec3)> = (0..16)
        .map(|i| {
            let side = if i % 2 == 0 { 1.0 } else { -1.0 };
            let z = -3.0 + 6.0 * (i / 2) as f32 / 7.0;
            (Vec3::new(0.05 * side, 0.2, z), Vec3::X * side)
        })
        .collect();
    let got = engine.probe_lights(&wall);
    let (mut pipeline, mut want, mut variance) = (0.0f32, 0.0f32, 0.0f32);
    for (k, ((p, n), g)) in wall.iter().zip(&got).enumerate() {
        let r = reference.irradiance(*p, *n, Part::Total, 2_000, 20 + k as u64);
        assert!(g.is_finite() && g.y > 0.0, "wall {p}: {g}");
        pipeline += g.y / 16.0;
        want += r.mean.y / 16.0;
        variance += (r.std_error.y / 16.0).powi(2);
    }
    let unbounded = albedo * e_ground / 2.0;
    println!(
        "sun beside a wall: mean over 16 wall points: pipeline {pipeline:.2} lx, reference {want:.2} ± {:.2} lx, unbounded-ground value {unbounded:.2} lx",
        variance.sqrt()
    );
    assert!(
        (want - unbounded).abs() < 4.0 * variance.sqrt() + 0.02 * unbounded,
        "reference {want} vs {unbounded}"
    );
    assert!(
        rel(pipeline, want) < 0.12 + 4.0 * variance.sqrt() / want,
        "pipeline {pipeline} vs reference {want}"
    );
}

/// A KHR_lights_punctual `range`: a point light 2 m over the floor with range 4 m gives
/// I·cosθ/d² · clamp(1 − (d/4)⁴, 0, 1), the spec's recommended window, and nothing from 4 m
/// on; the baked lightmap, the reference and that formula agree. Over a grey floor the
/// bounce stays within the range too: the reference and the bake agree there as well.
#[test]
fn a_ranged_light_follows_the_khr_window() {
    let (h, intensity, range) = (2.0f32, 100.0f32, 4.0f32);
    let bulb = Light {
        range: Some(range),
        name: "bulb".into(),
        position: Vec3::new(0.0, h, 0.0),
        rotation: Quat::IDENTITY,
        aperture: Aperture::Point,
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Candela(intensity),
        color: Vec3::ONE,
    };
    let points: Vec<(Vec3, Vec3)> = [0.0f32, 1.0, 2.0, 3.0, 3.4, 5.0]
        .iter()
        .map(|&x| (Vec3::new(x, 0.0, 0.0), Vec3::Y))
        .collect();
    let scene = floor_with(bulb.clone());
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let engine = bake(scene, defaults());
    let probes = engine.probe_lights(&points);
    for ((p, n), got) in points.iter().zip(&probes) {
        let d2 = h * h + p.x * p.x;
        let window = (1.0 - (d2 / (range * range)).powi(2)).clamp(0.0, 1.0);
        let exact = intensity * h / d2.powf(1.5) * window;
        let r = reference.irradiance(*p, *n, Part::Direct, 16, 1).mean.y;
        println!(
            "ranged point x = {} m: window {window:.4}, pipeline {:.4} lx, exact {exact:.4} lx",
            p.x, got.y
        );
        if exact == 0.0 {
            assert_eq!(got.y, 0.0, "pipeline beyond the range at x={}", p.x);
            assert_eq!(r, 0.0, "reference beyond the range at x={}", p.x);
            continue;
        }
        assert!(
            rel(r, exact) < 1e-4,
            "reference at x={}: {r} vs {exact}",
            p.x
        );
        assert!(
            rel(got.y, exact) < 0.01,
            "pipeline at x={}: {} vs {exact}",
            p.x,
            got.y
        );
    }
    // Over a grey floor with a grey wall 1 m beyond the range: the wall's foot gets no
    // direct light, only the floor's bounce from inside the range.
    let mut b = ground(0.5);
    let grey = b.material(Material::diffuse("wall", Vec3::splat(0.5)));
    let wall = b.mesh(quad_mesh(
        "wall",
        Vec3::new(5.0, 0.0, -3.0),
        Vec3::new(0.0, 0.0, 6.0),
        Vec3::new(0.0, 3.0, 0.0),
    ));
    b.object("wall", wall, Affine3A::IDENTITY, vec![grey]);
    b.light(bulb);
    let scene = b.finish();
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    let mut settings = BakeSettings::default();
    settings.atlas.texels_per_metre = 2.0;
    let engine = bake(scene, settings);
    let points = [
        (Vec3::new(1.0, 0.0, 0.0), Vec3::Y),
        (Vec3::new(4.999, 0.3, 0.0), Vec3::NEG_X),
    ];
    let probes = engine.probe_lights(&points);
    for ((p, n), got) in points.iter().zip(&probes) {
        let r = reference.irradiance(*p, *n, Part::Total, 4_000, 5);
        println!(
            "ranged light over grey {p}: pipeline {:.4} lx, reference {:.4} ± {:.4} lx",
            got.y, r.mean.y, r.std_error.y
        );
        assert!(r.mean.y > 0.0);
        assert!(
            (got.y - r.mean.y).abs() < 4.0 * r.std_error.y + 0.05 * r.mean.y,
            "pipeline at {p}: {} vs reference {} ± {}",
            got.y,
            r.mean.y,
            r.std_error.y
        );
    }
}
