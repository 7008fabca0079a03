//! An exact penumbra (after CIE 171's test cases): a square Lambertian source, a receiver
//! floor and an opaque occluder between them, all black, so the lightmap is direct light
//! alone. The part of the source a floor point sees past the occluder is one or two
//! rectangles, clipped exactly, and its irradiance is Lambert's formula: a truth with no
//! sampling noise for the tests of soft shadows and for `kiln bench accuracy`.

use super::demo::{box_mesh, SceneBuilder};
use super::{Aperture, EmissionProfile, Intensity, Light, Material, Scene};
use glam::{Affine3A, Quat, Vec3};

/// Half the source's side (m); it hangs at y = 2 facing down.
pub const HALF: f32 = 0.25;
/// The source's flux (lm).
pub const LUMENS: f32 = 1000.0;
/// The plate's faces (m): it is a box, so the floor below sees its front faces.
pub const PLATE_BOTTOM: f32 = 0.995;
pub const PLATE_TOP: f32 = 1.005;

/// What stands between the source and the floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Occluder {
    /// A 1 cm plate at y = 1 over x ∈ [−2, 0]: a straight edge under the source's middle.
    Plate,
    /// A rod of square section `side` (m) along z at y = 1, x = 0: a sliver, whose shadow
    /// on the source is a strip twice as wide.
    Rod { side: f32 },
}

/// A 4 m black floor at y = 0, the occluder, the source above.
pub fn scene(occluder: Occluder) -> Scene {
    let mut b = SceneBuilder::default();
    let black = b.material(Material::diffuse("black", Vec3::ZERO));
    b.floor(4.0, black);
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

/// The source's part x ∈ [lo, hi] (its whole depth in z): its irradiance (lx) at point p
/// with unit normal n, clipped to p's horizon.
fn source_part(p: Vec3, n: Vec3, lo: f32, hi: f32) -> f64 {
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
    radiance as f64 * crate::virtual_light::polygon_factor(&corners, Vec3::NEG_Y, p, n)
}

/// Exact illuminance (lx) at point p below the occluder (y < its bottom) with unit normal
/// n, from the part of the source in view, and from the whole source.
///
/// A ray from p to a source point q (at y = 2) is at height y over x = p.x + (q.x −
/// p.x)·(y − p.y)/(2 − p.y). It passes the plate's edge (x = 0) where it is right of it at
/// both of the plate's faces; it misses the rod where its x over the rod's heights stays
/// off [−side/2, side/2]. Either is a condition q.x ≥ a or q.x ≤ b: the visible part is one
/// or two rectangles.
pub fn exact(occluder: Occluder, p: Vec3, n: Vec3) -> (f64, f64) {
    // The source point's q.x at which the ray at height y reaches x = edge.
    let through = |edge: f32, y: f32| {
        let s = (y - p.y) / (2.0 - p.y);
        (edge - p.x * (1.0 - s)) / s
    };
    let seen = match occluder {
        Occluder::Plate => source_part(
            p,
            n,
            through(0.0, PLATE_BOTTOM).max(through(0.0, PLATE_TOP)),
            HALF,
        ),
        Occluder::Rod { side } => {
            let (h, y0, y1) = (side / 2.0, 1.0 - side / 2.0, 1.0 + side / 2.0);
            let a = through(-h, y0).min(through(-h, y1));
            let b = through(h, y0).max(through(h, y1));
            source_part(p, n, -HALF, a) + source_part(p, n, b, HALF)
        }
    };
    (seen, source_part(p, n, -HALF, HALF))
}

/// Floor points across the plate's penumbra (x from −0.24 to 0.24 m), on and off the
/// source's axis, facing up.
pub fn penumbra_points() -> Vec<(Vec3, Vec3)> {
    let mut points = Vec::new();
    for z in [0.0f32, 0.17] {
        for k in -12..=12 {
            points.push((Vec3::new(k as f32 * 0.02, 0.0, z), Vec3::Y));
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In full light the truth is the whole source; under the plate's far side nothing; half
    /// way (x = 0 at the plate's mid-height) about half, the plate's thickness aside.
    #[test]
    fn the_truth_is_the_whole_source_or_none_of_it_outside_the_penumbra() {
        let lit = Vec3::new(0.6, 0.0, 0.0);
        let (seen, full) = exact(Occluder::Plate, lit, Vec3::Y);
        assert_eq!(seen, full);
        // Under its centre, nearly a point source: Φ/(πh²) = 79.6 lx, less the square's
        // spread over the hemisphere.
        let (_, axis) = exact(Occluder::Plate, Vec3::new(0.0, 0.0, 0.0), Vec3::Y);
        assert!(axis > 77.0 && axis < 79.6, "{axis}");
        assert_eq!(
            exact(Occluder::Plate, Vec3::new(-0.6, 0.0, 0.0), Vec3::Y).0,
            0.0
        );
        let (half, full) = exact(Occluder::Plate, Vec3::ZERO, Vec3::Y);
        assert!((half / full - 0.5).abs() < 0.01, "{}", half / full);
        // A 4 mm rod hides an 8 mm strip of the source from the point under it.
        let (seen, full) = exact(Occluder::Rod { side: 0.004 }, Vec3::ZERO, Vec3::Y);
        assert!(
            (1.0 - seen / full - 0.008 / 0.5).abs() < 0.002,
            "{}",
            seen / full
        );
    }
}
