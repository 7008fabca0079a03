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

/// Warehouse 2, its atlas and epoch, and 24 point lights on a grid through the halls (some
/// behind walls from any block), packed.
fn warehouse_lights() -> (
    crate::accumulate::Epoch,
    crate::atlas::Atlas,
    crate::accumulate::kernel::PackedBatch,
) {
    use crate::virtual_light::VirtualLight;
    let state = crate::scene::demo::warehouse(2).current().clone();
    let epoch = crate::accumulate::Epoch::of_state(state.clone());
    let atlas = crate::atlas::Atlas::build(&state, &Default::default(), None).unwrap();
    let b = state.bounds();
    let lights: Vec<VirtualLight> = (0..24)
        .map(|k| {
            let f = |i: u32, n: u32| (i as f32 + 0.5) / n as f32;
            let t = Vec3::new(f(k % 4, 4), f((k / 4) % 2, 2) * 0.8, f(k / 8, 3));
            VirtualLight::Point {
                position: b.min + (b.max - b.min) * t,
                rotation: glam::Quat::IDENTITY,
                profile: crate::scene::light::EmissionProfile::Isotropic,
                intensity: Vec3::ONE,
                min_distance: 0.0,
                range: None,
            }
        })
        .collect();
    let settings = crate::accumulate::AccumulateSettings::default();
    let targets: Vec<_> = lights
        .iter()
        .map(|l| crate::accumulate::shadow_targets(l, &settings))
        .collect();
    let entries: Vec<_> = lights
        .iter()
        .zip(&targets)
        .map(|(l, t)| (l, false, &t[..]))
        .collect();
    let packed = crate::accumulate::kernel::pack(&entries);
    (epoch, atlas, packed)
}

/// The separation masks and the occluders' boxes decide each pair as trying every occluder
/// does: blocked where some occluder's plane has the block's box on one side and every
/// target on the other and every crossing lies inside it.
#[test]
fn the_masks_and_boxes_decide_as_every_occluder_tried() {
    let (epoch, atlas, packed) = warehouse_lights();
    let cull = BatchCull::new(epoch.occluders(), &packed, true);
    let occ = &epoch.occluders().list;
    let (mut blocked, mut separated_only, mut pairs) = (0, 0, 0);
    for block in atlas.pages.iter().flat_map(|p| &p.blocks) {
        let Some(place) = epoch.block_place(block) else {
            continue;
        };
        let sides = cull.block_sides(&place);
        let mut last_hit = usize::MAX;
        let (centre, half) = ((place.min + place.max) * 0.5, (place.max - place.min) * 0.5);
        for l in 0..packed.lights.len() {
            let targets = cull.targets[l];
            let reference = occ.iter().any(|o| {
                let (c, r) = (o.normal.dot(centre) - o.offset, o.normal.abs().dot(half));
                let heights = targets
                    .iter()
                    .map(|t| o.normal.dot(Vec3::new(t[0], t[1], t[2])) - o.offset);
                let (lo, hi) = heights.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), h| {
                    (a.min(h), b.max(h))
                });
                let m = o.plane_margin;
                let separated = (c + r < -m && lo > m) || (c - r > m && hi < -m);
                let proved = separated && cull.crossings_inside(o, place.min, place.max, targets);
                separated_only += (separated && !proved) as u32;
                proved
            });
            assert_eq!(cull.blocked(l, &sides, &place, &mut last_hit), reference);
            blocked += reference as u32;
            pairs += 1;
        }
    }
    assert!(
        blocked > 0 && blocked < pairs,
        "{blocked} of {pairs} pairs blocked"
    );
    assert!(separated_only > 0, "no separated occluder failed the proof");
}

/// Culling a subset of a batch's lights (`BatchCull::among`, `reaching_among`) decides each
/// of them as culling the whole batch does: the moved-object preview culls, per epoch, only
/// the lights it evaluates there.
#[test]
fn culling_some_lights_decides_them_as_culling_all() {
    let (epoch, atlas, packed) = warehouse_lights();
    let count = packed.lights.len();
    let wanted: Vec<bool> = (0..count).map(|l| l % 3 != 1).collect();
    let some: Vec<u32> = (0..count as u32).filter(|&l| wanted[l as usize]).collect();
    let all = BatchCull::new(epoch.occluders(), &packed, true);
    let part = BatchCull::among(epoch.occluders(), &packed, true, Some(&wanted));
    let (mut whole, mut subset) = (Vec::new(), Vec::new());
    let (mut culled, mut compared) = (0u64, 0usize);
    for block in atlas.pages.iter().flat_map(|p| &p.blocks) {
        let Some(place) = epoch.block_place(block) else {
            continue;
        };
        all.reaching(&place, &mut whole, &mut culled);
        let (mut skipped, mut expected) = (0, 0);
        part.reaching_among(&place, some.iter().copied(), &mut subset, &mut skipped);
        whole.retain(|l| wanted[*l as usize]);
        assert_eq!(subset, whole);
        expected += some.len() as u64 - whole.len() as u64;
        assert_eq!(skipped, expected);
        compared += 1;
    }
    assert!(compared > 10, "{compared} blocks");
    assert!(culled > 0, "nothing was culled: the test proves nothing");
}
