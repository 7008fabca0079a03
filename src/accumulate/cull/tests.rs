use super::*;

#[test]
fn a_convex_quad_holds_its_inside_and_not_its_edge() {
    let d = DVec3::new;
    let o = Occluder::new(&[
        d(0.0, 0.0, 0.0),
        d(2.0, 0.0, 0.0),
        d(2.0, 1.0, 0.0),
        d(0.0, 1.0, 0.0),
    ])
    .unwrap();
    assert!(o.holds(d(1.0, 0.5, 0.0)));
    assert!(!o.holds(d(2.0, 0.5, 0.0)));
    assert!(!o.holds(d(-0.1, 0.5, 0.0)));
    // Reversed winding: the same polygon.
    let r = Occluder::new(&[
        d(0.0, 1.0, 0.0),
        d(2.0, 1.0, 0.0),
        d(2.0, 0.0, 0.0),
        d(0.0, 0.0, 0.0),
    ])
    .unwrap();
    assert!(r.holds(d(1.0, 0.5, 0.0)));
    // A dart (non-convex), a bent quad and a line are refused.
    assert!(Occluder::new(&[
        d(0.0, 0.0, 0.0),
        d(2.0, 0.0, 0.0),
        d(0.5, 0.5, 0.0),
        d(0.0, 2.0, 0.0),
    ])
    .is_none());
    assert!(Occluder::new(&[
        d(0.0, 0.0, 0.0),
        d(2.0, 0.0, 0.0),
        d(2.0, 1.0, 0.1),
        d(0.0, 1.0, 0.0),
    ])
    .is_none());
    assert!(Occluder::new(&[DVec3::ZERO, DVec3::X, DVec3::X * 2.0]).is_none());
}

#[test]
fn a_shaft_meets_only_the_boxes_near_it() {
    let target = [[10.0, 0.0, 0.0, 0.0]];
    let (min, max) = (Vec3::new(-0.1, -0.1, -0.1), Vec3::new(0.1, 0.1, 0.1));
    let on_the_way = [[4.0, -0.5, -0.5, 5.0, 0.5, 0.5]];
    let beside = [[4.0, 2.0, -0.5, 5.0, 3.0, 0.5]];
    let beyond = [[11.0, -0.5, -0.5, 12.0, 0.5, 0.5]];
    assert!(shaft_meets_boxes(min, max, &target, &on_the_way));
    assert!(!shaft_meets_boxes(min, max, &target, &beside));
    assert!(!shaft_meets_boxes(min, max, &target, &beyond));
    // Towards infinity along +x, the box beyond is met too.
    let sun = [[1.0, 0.0, 0.0, 1.0]];
    assert!(shaft_meets_boxes(min, max, &sun, &beyond));
    // A box grazing the shaft's edge (within the block's radius) counts.
    let grazing = [[4.0, 0.15, -0.5, 5.0, 1.0, 0.5]];
    assert!(shaft_meets_boxes(min, max, &target, &grazing));
}

#[test]
fn a_box_face_pairs_into_one_quad() {
    let mesh = crate::scene::demo::box_mesh("b", Vec3::ONE, false);
    let faces = planar_faces(&mesh);
    assert_eq!(faces.len(), 6);
    assert!(faces.iter().all(|f| f.len() == 4));
}
