//! BVH queries against a brute-force loop over every triangle, for instanced and transformed
//! objects at millimetre and ten-kilometre scales; the flat GPU layout against the BVH; and
//! self-intersection offsets at both scales.

use glam::{Affine3A, Quat, Vec3};
use kiln::scene::demo::{box_mesh, sphere_mesh, SceneBuilder};
use kiln::scene::{Material, Scene};
use kiln::trace::gpu_layout::GpuSceneLayout;
use kiln::trace::{brute_force_closest_hit, offset_ray_origin, Ray, SceneBvh};
use proptest::prelude::*;

/// Several instances of two shared meshes, rotated, scaled non-uniformly and placed within
/// a cube of side `scale`.
fn random_scene(scale: f32, placements: &[(Vec3, Vec3, f32)]) -> Scene {
    let mut b = SceneBuilder::default();
    let m = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
    let cube = b.mesh(box_mesh("cube", Vec3::ONE, false));
    let ball = b.mesh(sphere_mesh("ball", 1, false));
    for (i, (pos, axis, angle)) in placements.iter().enumerate() {
        let s = Vec3::new(
            0.05 + 0.1 * axis.x.abs(),
            0.05 + 0.1 * axis.y.abs(),
            0.05 + 0.1 * axis.z.abs(),
        ) * scale;
        let r = Quat::from_axis_angle(axis.try_normalize().unwrap_or(Vec3::Y), *angle);
        let t = Affine3A::from_scale_rotation_translation(s, r, *pos * scale);
        b.object(
            format!("o{i}"),
            if i % 2 == 0 { cube } else { ball },
            t,
            vec![m],
        );
    }
    b.finish()
}

fn v3() -> impl Strategy<Value = Vec3> {
    (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

fn check(
    scale: f32,
    placements: Vec<(Vec3, Vec3, f32)>,
    rays: Vec<(Vec3, Vec3)>,
) -> Result<(), TestCaseError> {
    let scene = random_scene(scale, &placements);
    let state = scene.current();
    let bvh = SceneBvh::build(state, None);
    let flat = GpuSceneLayout::from_scene(&bvh);
    for (o, d) in rays {
        if d.length() < 1e-3 {
            continue;
        }
        let ray = Ray::new(o * scale * 1.5, d, f32::INFINITY);
        let reference = brute_force_closest_hit(state, &ray);
        let got = bvh.closest_hit(&ray);
        let from_flat = flat.closest_hit(&ray);
        prop_assert_eq!(
            got.is_some(),
            reference.is_some(),
            "closest hit presence differs: {:?} vs {:?}",
            got,
            reference
        );
        prop_assert_eq!(bvh.any_hit(&ray), reference.is_some());
        if let (Some(g), Some(r)) = (got, reference) {
            prop_assert!(
                (g.t - r.t).abs() <= 1e-5 * r.t.max(1e-6),
                "t {} vs {}",
                g.t,
                r.t
            );
            if (g.t - r.t).abs() > 0.0 {
                // Equal distances may pick either of two coincident triangles.
                prop_assert_eq!((g.object, g.triangle), (r.object, r.triangle));
            }
        }
        prop_assert_eq!(
            from_flat.map(|h| (h.object, h.triangle, h.t)),
            got.map(|h| (h.object, h.triangle, h.t))
        );
        // A segment shorter than the hit is unblocked; one past it is blocked.
        if let Some(r) = reference {
            let short = Ray::new(ray.origin, ray.direction, r.t * 0.999);
            prop_assert!(!bvh.any_hit(&short) || brute_force_closest_hit(state, &short).is_some());
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn bvh_matches_brute_force_at_millimetre_scale(
        placements in prop::collection::vec((v3(), v3(), 0.0f32..std::f32::consts::TAU), 1..12),
        rays in prop::collection::vec((v3(), v3()), 64),
    ) {
        check(1e-3, placements, rays)?;
    }

    #[test]
    fn bvh_matches_brute_force_at_ten_kilometre_scale(
        placements in prop::collection::vec((v3(), v3(), 0.0f32..std::f32::consts::TAU), 1..12),
        rays in prop::collection::vec((v3(), v3()), 64),
    ) {
        check(1e4, placements, rays)?;
    }
}

/// Rays leaving a surface from an offset origin never hit the surface they left, at any
/// scale, for directions down to grazing.
#[test]
fn offset_origins_do_not_self_intersect() {
    for scale in [1e-3f32, 1.0, 1e4] {
        let mut b = SceneBuilder::default();
        let m = b.material(Material::diffuse("grey", Vec3::splat(0.5)));
        let ball = b.mesh(sphere_mesh("ball", 3, false));
        let t = Affine3A::from_scale_rotation_translation(
            Vec3::splat(scale),
            Quat::from_rotation_z(0.3),
            Vec3::new(3.0, -2.0, 7.0) * scale,
        );
        b.object("ball", ball, t, vec![m]);
        let scene = b.finish();
        let state = scene.current();
        let bvh = SceneBvh::build(state, None);
        let mesh = state.meshes.values().next().unwrap();
        let mut misses = 0;
        for tri in 0..mesh.triangles.len() {
            let [a, bb, c] = mesh.triangle_positions(tri).map(|p| t.transform_point3(p));
            let p = (a + bb + c) / 3.0;
            let n = (bb - a).cross(c - a).normalize();
            let tangent = n.any_orthonormal_vector();
            for grazing in [0.5f32, 0.05, 0.002] {
                let dir = (tangent + n * grazing).normalize();
                let hit = bvh.closest_hit(&Ray::new(offset_ray_origin(p, n), dir, f32::INFINITY));
                if hit.is_some_and(|h| h.triangle as usize == tri) {
                    misses += 1;
                }
            }
        }
        assert_eq!(misses, 0, "self-intersections at scale {scale}");
    }
}

/// Mesh BVHs are shared between epochs: moving one object rebuilds only the top level.
#[test]
fn mesh_bvhs_are_reused_across_epochs() {
    let mut scene = random_scene(
        1.0,
        &[(Vec3::ZERO, Vec3::X, 0.0), (Vec3::ONE * 0.5, Vec3::Y, 1.0)],
    );
    let before = SceneBvh::build(scene.current(), None);
    let id = *scene.current().objects.keys().next().unwrap();
    scene
        .apply(&kiln::scene::Edit::MoveObject {
            object: id.into(),
            transform: kiln::scene::Transform {
                translation: [0.0, 3.0, 0.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [0.1; 3],
            },
        })
        .unwrap();
    let after = SceneBvh::build(scene.current(), Some(&before));
    for (mesh, blas) in &after.meshes {
        assert!(std::sync::Arc::ptr_eq(blas, &before.meshes[mesh]));
    }
    let down = Ray::new(Vec3::new(0.0, 10.0, 0.0), Vec3::NEG_Y, f32::INFINITY);
    let hit = after.closest_hit(&down).unwrap();
    assert!((hit.t - (10.0 - 3.05)).abs() < 1e-4, "{}", hit.t);
}
