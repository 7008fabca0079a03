//! Texel assignment by rasterization. Pass 1 gives each texel whose centre lies inside a
//! triangle to that triangle (the first one wins on shared edges). Pass 2 is conservative:
//! a still-empty texel that a triangle overlaps at all goes to it, sampled at the point of
//! the triangle nearest the texel centre — so thin and sliver triangles get texels too.

use super::chart::Chart;
use super::{AtlasPage, Texel};
use crate::scene::{Mesh, ObjectId};
use glam::{Vec2, Vec3};

/// Writes one placed chart into its page.
pub fn rasterize_chart(
    page: &mut AtlasPage,
    chart_index: u32,
    chart: &Chart,
    offset: Vec2,
    object: ObjectId,
    mesh: &Mesh,
) {
    for conservative in [false, true] {
        for (k, &t) in chart.triangles.iter().enumerate() {
            let q = chart.corners[k].map(|p| p + offset);
            rasterize_triangle(
                page,
                chart_index,
                &q,
                conservative,
                |bary, centre_covered| sample(mesh, object, t, bary, centre_covered),
            );
        }
    }
    // A narrow triangle can lie between texel centres with every texel it touches already
    // taken by its neighbours. It takes one texel from a neighbour that owns several, so
    // every triangle is represented and each texel still has exactly one owner.
    let mut owned: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    let (size, height) = (page.width, page.height);
    let bounds = |q: &[Vec2; 3]| {
        let mn = q[0].min(q[1]).min(q[2]);
        let mx = q[0].max(q[1]).max(q[2]);
        (
            mn.x.floor().max(0.0) as u32,
            mn.y.floor().max(0.0) as u32,
            (mx.x.ceil() as u32).min(size - 1),
            (mx.y.ceil() as u32).min(height - 1),
        )
    };
    for (k, &t) in chart.triangles.iter().enumerate() {
        let q = chart.corners[k].map(|p| p + offset);
        let (x0, y0, x1, y1) = bounds(&q);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let i = (y * size + x) as usize;
                if let Some(tx) = &page.texels[i] {
                    if page.chart_of[i] == chart_index && tx.triangle == t {
                        *owned.entry(t).or_default() += 1;
                    }
                }
            }
        }
    }
    for (k, &t) in chart.triangles.iter().enumerate() {
        if owned.get(&t).copied().unwrap_or(0) > 0 {
            continue;
        }
        let q = chart.corners[k].map(|p| p + offset);
        let (x0, y0, x1, y1) = bounds(&q);
        'search: for y in y0..=y1 {
            for x in x0..=x1 {
                let i = (y * size + x) as usize;
                let Some(current) = page.texels[i] else {
                    continue;
                };
                if page.chart_of[i] != chart_index
                    || !(overlaps_texel(&q, x, y) || degenerate_touches(&q, x, y))
                {
                    continue;
                }
                let donor = owned.entry(current.triangle).or_default();
                if *donor >= 2 {
                    *donor -= 1;
                    let centre = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                    page.texels[i] = Some(sample(
                        mesh,
                        object,
                        t,
                        nearest_barycentric(&q, centre),
                        false,
                    ));
                    owned.insert(t, 1);
                    break 'search;
                }
            }
        }
    }
}

fn sample(
    mesh: &Mesh,
    object: ObjectId,
    t: u32,
    (u, v): (f32, f32),
    centre_covered: bool,
) -> Texel {
    let [a, b, c] = mesh.triangles[t as usize];
    let w = 1.0 - u - v;
    let p = mesh.positions[a as usize] * w
        + mesh.positions[b as usize] * u
        + mesh.positions[c as usize] * v;
    let n =
        mesh.normals[a as usize] * w + mesh.normals[b as usize] * u + mesh.normals[c as usize] * v;
    let [pa, pb, pc] = mesh.triangle_positions(t as usize);
    let geometric = (pb - pa).cross(pc - pa).normalize_or_zero();
    let normal = n.try_normalize().unwrap_or(if geometric == Vec3::ZERO {
        Vec3::Y
    } else {
        geometric
    });
    Texel {
        object,
        triangle: t,
        position: p,
        normal,
        centre_covered,
        invalid: false,
    }
}

/// Barycentrics (u, v) of `p` in triangle `q` (weights of q[1] and q[2]); None if degenerate.
fn barycentric(q: &[Vec2; 3], p: Vec2) -> Option<(f32, f32)> {
    let d = (q[1] - q[0]).perp_dot(q[2] - q[0]);
    if d.abs() < 1e-12 {
        return None;
    }
    let u = (p - q[0]).perp_dot(q[2] - q[0]) / d;
    let v = (q[1] - q[0]).perp_dot(p - q[0]) / d;
    Some((u, v))
}

fn closest_on_segment(a: Vec2, b: Vec2, p: Vec2) -> Vec2 {
    let ab = b - a;
    let l = ab.length_squared();
    if l == 0.0 {
        return a;
    }
    a + ab * ((p - a).dot(ab) / l).clamp(0.0, 1.0)
}

/// Barycentrics of the point of triangle `q` nearest `p` (centroid for a degenerate one).
fn nearest_barycentric(q: &[Vec2; 3], p: Vec2) -> (f32, f32) {
    match barycentric(q, p) {
        Some((u, v)) if u >= 0.0 && v >= 0.0 && u + v <= 1.0 => (u, v),
        Some(_) => {
            let candidates = [
                closest_on_segment(q[0], q[1], p),
                closest_on_segment(q[1], q[2], p),
                closest_on_segment(q[2], q[0], p),
            ];
            let best = candidates
                .into_iter()
                .min_by(|a, b| a.distance_squared(p).total_cmp(&b.distance_squared(p)))
                .unwrap();
            let (u, v) = barycentric(q, best).unwrap_or((1.0 / 3.0, 1.0 / 3.0));
            (u.clamp(0.0, 1.0), v.clamp(0.0, 1.0 - u.clamp(0.0, 1.0)))
        }
        None => (1.0 / 3.0, 1.0 / 3.0),
    }
}

/// Whether triangle `q` overlaps the unit texel square at (x, y) (separating axes: the
/// square's two axes and the triangle's three edge normals).
pub fn overlaps_texel(q: &[Vec2; 3], x: u32, y: u32) -> bool {
    let (lo, hi) = (
        Vec2::new(x as f32, y as f32),
        Vec2::new(x as f32 + 1.0, y as f32 + 1.0),
    );
    let mn = q[0].min(q[1]).min(q[2]);
    let mx = q[0].max(q[1]).max(q[2]);
    if mx.x <= lo.x || mn.x >= hi.x || mx.y <= lo.y || mn.y >= hi.y {
        return false;
    }
    let corners = [lo, Vec2::new(hi.x, lo.y), hi, Vec2::new(lo.x, hi.y)];
    for i in 0..3 {
        let e = q[(i + 1) % 3] - q[i];
        let n = Vec2::new(-e.y, e.x);
        if n == Vec2::ZERO {
            continue;
        }
        let tri = q.iter().map(|p| p.dot(n));
        let (tmin, tmax) = tri.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let sq = corners.iter().map(|p| p.dot(n));
        let (smin, smax) = sq.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        if smax <= tmin || smin >= tmax {
            return false;
        }
    }
    true
}

fn rasterize_triangle(
    page: &mut AtlasPage,
    chart_index: u32,
    q: &[Vec2; 3],
    conservative: bool,
    mut make: impl FnMut((f32, f32), bool) -> Texel,
) {
    let (size, height) = (page.width, page.height);
    let mn = q[0].min(q[1]).min(q[2]);
    let mx = q[0].max(q[1]).max(q[2]);
    let x0 = mn.x.floor().max(0.0) as u32;
    let y0 = mn.y.floor().max(0.0) as u32;
    let x1 = (mx.x.ceil() as u32).min(size - 1);
    let y1 = (mx.y.ceil() as u32).min(height - 1);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let i = (y * size + x) as usize;
            if page.texels[i].is_some() {
                continue;
            }
            let centre = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
            if !conservative {
                if let Some((u, v)) = barycentric(q, centre) {
                    if u >= 0.0 && v >= 0.0 && u + v <= 1.0 {
                        page.texels[i] = Some(make((u, v), true));
                        page.chart_of[i] = chart_index;
                    }
                }
            } else if overlaps_texel(q, x, y) || degenerate_touches(q, x, y) {
                page.texels[i] = Some(make(nearest_barycentric(q, centre), false));
                page.chart_of[i] = chart_index;
            }
        }
    }
}

/// A zero-area triangle (a segment or point in UV space) has no interior for the SAT test;
/// it claims the texels its segment passes through.
fn degenerate_touches(q: &[Vec2; 3], x: u32, y: u32) -> bool {
    if (q[1] - q[0]).perp_dot(q[2] - q[0]).abs() > 1e-9 {
        return false;
    }
    let centre = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
    let d = [
        closest_on_segment(q[0], q[1], centre),
        closest_on_segment(q[1], q[2], centre),
        closest_on_segment(q[2], q[0], centre),
    ]
    .into_iter()
    .map(|p| (p - centre).abs().max_element())
    .fold(f32::INFINITY, f32::min);
    d <= 0.5
}
