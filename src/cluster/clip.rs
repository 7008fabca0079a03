//! Sutherland–Hodgman clipping of a convex polygon against an axis-aligned bound, in 2-D
//! (aperture regions) or 3-D (octree cells).

use std::ops::{Add, Index, IndexMut, Mul, Sub};

/// Keeps the part of `poly` with `sign · (p[axis] − bound) ≥ 0`; new corners lie exactly on
/// the bound.
pub fn clip_axis<P>(poly: &[P], axis: usize, bound: f32, sign: f32) -> Vec<P>
where
    P: Copy
        + Index<usize, Output = f32>
        + IndexMut<usize>
        + Add<Output = P>
        + Sub<Output = P>
        + Mul<f32, Output = P>,
{
    let inside = |p: &P| sign * (p[axis] - bound) >= 0.0;
    let mut next = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if inside(&a) {
            next.push(a);
        }
        if inside(&a) != inside(&b) {
            let t = (bound - a[axis]) / (b[axis] - a[axis]);
            let mut q = a + (b - a) * t;
            q[axis] = bound;
            next.push(q);
        }
    }
    next
}

/// Clips against `min ≤ p[axis] ≤ max` for each listed axis (fewer than 3 corners: empty).
pub fn clip_box<P>(
    mut poly: Vec<P>,
    axes: impl IntoIterator<Item = usize>,
    min: &P,
    max: &P,
) -> Vec<P>
where
    P: Copy
        + Index<usize, Output = f32>
        + IndexMut<usize>
        + Add<Output = P>
        + Sub<Output = P>
        + Mul<f32, Output = P>,
{
    for axis in axes {
        for (sign, bound) in [(1.0f32, min[axis]), (-1.0, max[axis])] {
            poly = clip_axis(&poly, axis, bound, sign);
            if poly.len() < 3 {
                return poly;
            }
        }
    }
    poly
}
