use super::*;

/// Irradiance of a Lambertian emitter by quadrature in polar coordinates about the
/// receiver's foot point on the emitter plane, radial integral in closed form (so close
/// receivers are exact), angular by a fine midpoint rule. `range(u)` gives the interval
/// of distances from the foot point, along unit in-plane direction u, inside the emitter.
fn quadrature(
    plane_point: Vec3,
    normal: Vec3,
    x: Vec3,
    n: Vec3,
    range: &dyn Fn(glam::DVec3, glam::DVec3) -> Option<(f64, f64)>,
) -> f64 {
    let (ne, xd, nd) = (normal.as_dvec3(), x.as_dvec3(), n.as_dvec3());
    let h = ne.dot(xd - plane_point.as_dvec3());
    let foot = xd - ne * h;
    let (t, b) = crate::paths::qmc::orthonormal_basis(normal);
    let (t, b) = (t.as_dvec3(), b.as_dvec3());
    let steps = 200_000;
    let mut total = 0.0;
    // ∫ h (a + b s) s / (h² + s²)² ds in closed form.
    let prim = |s: f64, a: f64, bb: f64| {
        let q = h * h + s * s;
        a * (-0.5 / q) + bb * 0.5 * ((s / h).atan() / h - s / q)
    };
    for k in 0..steps {
        let phi = (k as f64 + 0.5) / steps as f64 * 2.0 * PI;
        let u = t * phi.cos() + b * phi.sin();
        let Some((mut s0, mut s1)) = range(foot, u) else {
            continue;
        };
        // Horizon: n·(foot + s u − x) = a + b s ≥ 0.
        let a = nd.dot(foot - xd);
        let bb = nd.dot(u);
        if bb.abs() < 1e-300 {
            if a < 0.0 {
                continue;
            }
        } else {
            let s_zero = -a / bb;
            if bb > 0.0 {
                s0 = s0.max(s_zero);
            } else {
                s1 = s1.min(s_zero);
            }
        }
        if s1 <= s0 {
            continue;
        }
        total += h * (prim(s1, a, bb) - prim(s0, a, bb)) * (2.0 * PI / steps as f64);
    }
    // E/L = ∫ cos_e cos_r / d² dA / 1 (L factored out), cos_e = h/d.
    total
}

fn disk_range(c: glam::DVec3, r: f64) -> impl Fn(glam::DVec3, glam::DVec3) -> Option<(f64, f64)> {
    move |foot, u| {
        let f = foot - c;
        let bq = f.dot(u);
        let cq = f.length_squared() - r * r;
        let disc = bq * bq - cq;
        if disc <= 0.0 {
            return None;
        }
        let sq = disc.sqrt();
        let (s0, s1) = (-bq - sq, -bq + sq);
        (s1 > 0.0).then_some((s0.max(0.0), s1))
    }
}

fn polygon_range(
    vertices: Vec<Vec3>,
    normal: Vec3,
) -> impl Fn(glam::DVec3, glam::DVec3) -> Option<(f64, f64)> {
    move |foot, u| {
        // Convex polygon: intersect the ray foot + s u with each edge's inner half-plane.
        let ne = normal.as_dvec3();
        let (mut s0, mut s1) = (0.0f64, f64::INFINITY);
        let m = vertices.len();
        let centroid: glam::DVec3 =
            vertices.iter().map(|v| v.as_dvec3()).sum::<glam::DVec3>() / m as f64;
        for i in 0..m {
            let a = vertices[i].as_dvec3();
            let b = vertices[(i + 1) % m].as_dvec3();
            let mut inward = ne.cross(b - a);
            if inward.dot(centroid - a) < 0.0 {
                inward = -inward;
            }
            let d0 = inward.dot(foot - a);
            let du = inward.dot(u);
            if du.abs() < 1e-300 {
                if d0 < 0.0 {
                    return None;
                }
                continue;
            }
            let s = -d0 / du;
            if du > 0.0 {
                s0 = s0.max(s);
            } else {
                s1 = s1.min(s);
            }
        }
        (s1 > s0).then_some((s0, s1))
    }
}

fn check(got: f64, want: f64, what: &str) {
    let rel = (got - want).abs() / want.abs().max(1e-12);
    assert!(
        rel < 1e-4,
        "{what}: {got} vs quadrature {want} (rel {rel:e})"
    );
}

#[test]
fn disk_matches_quadrature_including_grazing_and_touching() {
    let c = Vec3::new(0.3, 1.0, -0.2);
    let ne = Vec3::new(0.0, -1.0, 0.0);
    let r = 0.4f32;
    let range = disk_range(c.as_dvec3(), r as f64);
    let cases = [
        // (receiver, normal, what)
        (
            Vec3::new(0.3, 0.0, -0.2),
            Vec3::Y,
            "below the centre, facing up",
        ),
        (
            Vec3::new(1.5, 0.2, 0.5),
            Vec3::new(-0.3, 1.0, 0.1).normalize(),
            "off axis, tilted",
        ),
        (
            Vec3::new(1.0, 0.5, -0.2),
            Vec3::new(-1.0, 0.0, 0.0),
            "facing sideways",
        ),
        (
            Vec3::new(0.2, 0.6, -0.1),
            Vec3::new(1.0, 0.02, 0.0).normalize(),
            "straddling the horizon",
        ),
        (
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(-0.0017, 1.0, 0.0).normalize(),
            "grazing, 89.9°",
        ),
        (
            Vec3::new(0.35, 0.999, -0.2),
            Vec3::Y,
            "almost touching, 1 mm below",
        ),
        (
            Vec3::new(0.35, 0.99999, -0.2),
            Vec3::new(0.3, 1.0, 0.0).normalize(),
            "10 µm below, tilted",
        ),
        (
            Vec3::new(0.75, 0.999, -0.2),
            Vec3::Y,
            "1 mm below, just outside the rim",
        ),
    ];
    for (x, n, what) in cases {
        let got = disk_factor(c, ne, r, x, n);
        let want = quadrature(c, ne, x, n, &range);
        check(got, want, what);
    }
    // Behind the emitter and in its plane: nothing.
    assert_eq!(
        disk_factor(c, ne, r, Vec3::new(0.3, 1.5, -0.2), -Vec3::Y),
        0.0
    );
    assert_eq!(
        disk_factor(c, ne, r, Vec3::new(2.0, 1.0, -0.2), -Vec3::X),
        0.0
    );
}

#[test]
fn polygon_matches_quadrature_including_grazing_and_touching() {
    let vertices = vec![
        Vec3::new(-0.5, 2.0, -0.3),
        Vec3::new(0.6, 2.0, -0.4),
        Vec3::new(0.7, 2.0, 0.5),
        Vec3::new(0.1, 2.0, 0.8),
        Vec3::new(-0.6, 2.0, 0.4),
    ];
    let normal = Vec3::NEG_Y;
    let range = polygon_range(vertices.clone(), normal);
    let cases = [
        (Vec3::new(0.0, 0.0, 0.0), Vec3::Y, "below, facing up"),
        (
            Vec3::new(1.5, 1.0, 1.0),
            Vec3::new(-0.5, 1.0, -0.2).normalize(),
            "off to the side",
        ),
        (
            Vec3::new(0.1, 1.5, 0.1),
            Vec3::new(1.0, 0.1, 0.0).normalize(),
            "straddling the horizon",
        ),
        (
            Vec3::new(3.0, 0.0, 0.0),
            Vec3::new(-0.0017, 1.0, 0.0).normalize(),
            "grazing, 89.9°",
        ),
        (
            Vec3::new(0.0, 1.999, 0.0),
            Vec3::Y,
            "almost touching, 1 mm below",
        ),
        (
            Vec3::new(0.69, 1.9999, 0.45),
            Vec3::new(0.0, 1.0, 0.3).normalize(),
            "0.1 mm below, near an edge",
        ),
    ];
    for (x, n, what) in cases {
        let got = polygon_factor(&vertices, normal, x, n);
        let want = quadrature(vertices[0], normal, x, n, &range);
        check(got, want, what);
    }
    assert_eq!(
        polygon_factor(&vertices, normal, Vec3::new(0.0, 2.5, 0.0), -Vec3::Y),
        0.0
    );
}

/// A point light touching the receiver stays finite; a sphere light is evaluated no
/// closer than its radius.
#[test]
fn point_lights_are_clamped_near_the_receiver() {
    let light = VirtualLight::Point {
        position: Vec3::new(0.0, 1e-9, 0.0),
        rotation: Quat::IDENTITY,
        profile: EmissionProfile::Isotropic,
        intensity: Vec3::splat(100.0),
        min_distance: 0.0,
        range: None,
    };
    let e = light.irradiance(Vec3::ZERO, Vec3::Y);
    assert!(e.is_finite() && e.x > 0.0);
    let sphere = VirtualLight::Point {
        position: Vec3::new(0.0, 0.05, 0.0),
        rotation: Quat::IDENTITY,
        profile: EmissionProfile::Isotropic,
        intensity: Vec3::splat(100.0),
        min_distance: 0.1,
        range: None,
    };
    assert!((sphere.irradiance(Vec3::ZERO, Vec3::Y).x - 100.0 / 0.01).abs() < 1e-2);
}

/// Flux: a uniform field of receivers below a polygon collects its flux (checks the
/// radiance/flux convention π·L·A).
#[test]
fn flux_conventions() {
    let square = VirtualLight::Polygon {
        vertices: vec![
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 1.0),
            Vec3::new(0.0, 1.0, 1.0),
        ],
        normal: Vec3::NEG_Y,
        radiance: Vec3::ONE,
        shadow_points: Default::default(),
    };
    assert!((square.flux().x - std::f32::consts::PI).abs() < 1e-5);
    let disk = VirtualLight::Disk {
        center: Vec3::Y,
        normal: Vec3::NEG_Y,
        radius: 1.0,
        radiance: Vec3::ONE,
        shadow_points: Default::default(),
    };
    assert!((disk.flux().x - std::f32::consts::PI.powi(2)).abs() < 1e-4);
    // On the emitter's own surface the irradiance is at most π·L.
    let e = disk.irradiance(Vec3::new(0.2, 1.0 - 1e-6, 0.0), Vec3::Y);
    assert!(e.x <= std::f32::consts::PI * 1.0001 && e.x > 3.0);
}
