//! Shadow cells: a stratification of an area light's aperture for its visibility.
//!
//! An area light's visibility from a receiver is the share of its irradiance that arrives
//! unoccluded. The kernel takes it as Σ over visible cells of the cell's exact (horizon
//! clipped) irradiance over Σ over all cells, one shadow ray per cell: each sample is
//! weighted by its part's share, so a sample near the emitter's edge seen at a grazing
//! angle counts for what little it sends. As the cells shrink this is the exact visible
//! irradiance at every point; fully lit receivers get exactly 1.
//!
//! Cells are the aperture (the polygon, or a disk's 32-gon as the kernel clips it) cut by
//! an nx × ny grid in the emitter's plane, aligned with its first edge, with cells as square
//! as the aperture's aspect allows and nx·ny ≤ n². The same cells for every receiver, so the
//! result is deterministic per texel.
//!
//! Each cell's ray aims at an N-rooks point of the grid: cell (i, j) at offsets
//! ((j + ½)/ny, (i + ½)/nx) within it, so the nx·ny points project to nx·ny distinct, evenly
//! spaced places along either axis. A shadow edge parallel to the grid (a box edge under a
//! rectangular light, the common case in buildings) then moves the result in steps of
//! 1/(nx·ny) of the cells it crosses, not 1/nx. A point the aperture's outline leaves outside
//! its cell falls back to the cell's centroid.

use super::VirtualLight;
use glam::{DVec2, DVec3, Vec3};

/// Most corners a cell keeps: a convex aperture of at most 32 corners cut by a grid cell.
pub const MAX_CELL_CORNERS: usize = 32;

/// Largest grid (per side) an area light's cells use: 16 × 16 cells.
pub const MAX_GRID: u32 = 16;

/// Largest grid a clustered light keeps shadow points for (its `levels`): 8 × 8.
pub const MAX_CLUSTER_GRID: u32 = 8;

/// The grids a clustered light keeps its shadow points for (2 × 2, 4 × 4, 8 × 8).
pub const CLUSTER_GRIDS: [u32; 3] = [2, 4, 8];

/// Most corner rays an aperture's detector traces besides its centre.
pub const MAX_DETECTOR_CORNERS: usize = 4;

/// One part of a light's aperture: a convex polygon on the emitter's plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShadowCell {
    corners: [Vec3; MAX_CELL_CORNERS],
    count: u8,
    /// Where the cell's shadow ray aims: its N-rooks point, inside the cell.
    pub sample: Vec3,
}

impl ShadowCell {
    pub fn corners(&self) -> &[Vec3] {
        &self.corners[..self.count as usize]
    }
}

/// The grid (cells per side) that `samples` shadow rays per light buy: the largest power of
/// two n ≤ [`MAX_GRID`] with n² ≤ samples (1: one ray, to the centre).
pub fn grid_for(samples: u32) -> u32 {
    let mut n = 1;
    while n * 2 <= MAX_GRID && (n * 2) * (n * 2) <= samples {
        n *= 2;
    }
    n
}

/// The aperture's outline with a frame on its plane: (origin, u, v, corners in (u, v)).
fn outline(light: &VirtualLight) -> Option<(DVec3, DVec3, DVec3, Vec<DVec2>)> {
    match light {
        VirtualLight::Polygon {
            vertices, normal, ..
        } => {
            if vertices.len() < 3 {
                return None;
            }
            let o = vertices[0].as_dvec3();
            let nd = normal.as_dvec3();
            let edge = vertices[1].as_dvec3() - o;
            let u = (edge - nd * nd.dot(edge)).try_normalize()?;
            let v = nd.cross(u);
            let pts = vertices
                .iter()
                .map(|p| {
                    let d = p.as_dvec3() - o;
                    DVec2::new(d.dot(u), d.dot(v))
                })
                .collect();
            Some((o, u, v, pts))
        }
        VirtualLight::Disk {
            center,
            normal,
            radius,
            ..
        } => {
            if *radius <= 0.0 {
                return None;
            }
            let (t, b) = crate::paths::qmc::orthonormal_basis(*normal);
            let r = (*radius * crate::accumulate::abi::DISK_AREA_SCALE) as f64;
            let pts = crate::accumulate::abi::DISK_CORNERS
                .iter()
                .map(|c| DVec2::new(c[0] as f64 * r, c[1] as f64 * r))
                .collect();
            Some((center.as_dvec3(), t.as_dvec3(), b.as_dvec3(), pts))
        }
        _ => None,
    }
}

/// Keeps the part of a convex polygon where `side(p) ≥ 0` for the affine function `side`.
fn clip(poly: &[DVec2], side: impl Fn(DVec2) -> f64) -> Vec<DVec2> {
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let (da, db) = (side(a), side(b));
        if da >= 0.0 {
            out.push(a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            out.push(a + (b - a) * (da / (da - db)));
        }
    }
    out
}

/// Whether `p` lies in the convex polygon (either winding).
fn inside(poly: &[DVec2], p: DVec2) -> bool {
    let (mut pos, mut neg) = (false, false);
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let side = (b - a).perp_dot(p - a);
        pos |= side > 0.0;
        neg |= side < 0.0;
    }
    !(pos && neg)
}

/// Signed area and area centroid of a 2-D polygon.
fn area_centroid(poly: &[DVec2]) -> (f64, DVec2) {
    let (mut a, mut c) = (0.0, DVec2::ZERO);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let w = p.perp_dot(q);
        a += w;
        c += (p + q) * w;
    }
    if a == 0.0 {
        return (0.0, DVec2::ZERO);
    }
    (0.5 * a, c / (3.0 * a))
}

impl VirtualLight {
    /// The points an area light's penumbra detector aims at: its aperture's corners (at most
    /// [`MAX_DETECTOR_CORNERS`]: the outermost along its frame's axes where it has more),
    /// drawn 0.1% towards its centroid, then the centroid; nothing for point lights and suns.
    ///
    /// A straight shadow edge that crosses a convex aperture leaves corners on both sides of
    /// it, so where these rays all agree no such edge crosses the light: the receiver sees
    /// all of it or none of it, and the fine cells need not be traced. The centre catches a
    /// thin occluder whose shadow passes between the corners.
    pub fn shadow_corners(&self) -> Vec<Vec3> {
        let Some((o, u, v, pts)) = outline(self) else {
            return Vec::new();
        };
        let (area, centroid) = area_centroid(&pts);
        if area == 0.0 || area.is_nan() {
            return Vec::new();
        }
        let mut chosen: Vec<DVec2> = if pts.len() <= MAX_DETECTOR_CORNERS {
            pts.clone()
        } else {
            let extreme = |key: &dyn Fn(DVec2) -> f64| {
                *pts.iter()
                    .max_by(|a, b| key(**a).total_cmp(&key(**b)))
                    .expect("an outline has corners")
            };
            let mut c = vec![
                extreme(&|p| p.x),
                extreme(&|p| p.y),
                extreme(&|p| -p.x),
                extreme(&|p| -p.y),
            ];
            c.dedup();
            if c.len() > 1 && c[0] == c[c.len() - 1] {
                c.pop();
            }
            c
        };
        for p in &mut chosen {
            *p += (centroid - *p) * 1e-3;
        }
        chosen.push(centroid);
        chosen
            .into_iter()
            .map(|p| (o + u * p.x + v * p.y).as_vec3())
            .collect()
    }

    /// The cells of an area light's aperture for a `grid` × `grid` stratification (row by
    /// row along its frame's v, then u), leaving out cells the aperture does not cover;
    /// nothing for point lights and suns.
    pub fn shadow_cells(&self, grid: u32) -> Vec<ShadowCell> {
        let Some((o, u, v, pts)) = outline(self) else {
            return Vec::new();
        };
        let (lo, hi) = pts.iter().fold(
            (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let ext = hi - lo;
        let (total, _) = area_centroid(&pts);
        if total == 0.0 || total.is_nan() || ext.x <= 0.0 || ext.y <= 0.0 {
            return Vec::new();
        }
        let n = grid.clamp(1, MAX_GRID) as f64;
        let cells = n * n;
        let nx = (n * (ext.x / ext.y).sqrt()).round().clamp(1.0, cells);
        let ny = (cells / nx).floor().max(1.0);
        let (sx, sy) = (ext.x / nx, ext.y / ny);
        let mut out = Vec::with_capacity((nx * ny) as usize);
        for j in 0..ny as usize {
            for i in 0..nx as usize {
                let (x0, y0) = (lo.x + sx * i as f64, lo.y + sy * j as f64);
                let (x1, y1) = (x0 + sx, y0 + sy);
                let mut poly = clip(&pts, |p| p.x - x0);
                poly = clip(&poly, |p| x1 - p.x);
                poly = clip(&poly, |p| p.y - y0);
                poly = clip(&poly, |p| y1 - p.y);
                let (area, centroid) = area_centroid(&poly);
                if poly.len() < 3 || area.abs() <= 1e-9 * total.abs() {
                    continue;
                }
                let rook = DVec2::new(
                    x0 + sx * ((j as f64 + 0.5) / ny),
                    y0 + sy * ((i as f64 + 0.5) / nx),
                );
                let sample = if inside(&poly, rook) { rook } else { centroid };
                debug_assert!(poly.len() <= MAX_CELL_CORNERS);
                let world = |p: DVec2| (o + u * p.x + v * p.y).as_vec3();
                let mut corners = [Vec3::ZERO; MAX_CELL_CORNERS];
                let count = poly.len().min(MAX_CELL_CORNERS);
                for (k, p) in poly.iter().take(count).enumerate() {
                    corners[k] = world(*p);
                }
                out.push(ShadowCell {
                    corners,
                    count: count as u8,
                    sample: world(sample),
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(side: f32) -> VirtualLight {
        let h = side * 0.5;
        VirtualLight::Polygon {
            vertices: vec![
                Vec3::new(-h, 1.0, -h),
                Vec3::new(h, 1.0, -h),
                Vec3::new(h, 1.0, h),
                Vec3::new(-h, 1.0, h),
            ],
            normal: Vec3::NEG_Y,
            radiance: Vec3::ONE,
            shadow_points: Default::default(),
        }
    }

    fn cell_area(c: &ShadowCell) -> f64 {
        super::super::polygon_area(c.corners())
    }

    #[test]
    fn the_detector_aims_at_corners_then_the_centre() {
        let c = square(0.5).shadow_corners();
        assert_eq!(c.len(), 5);
        assert!((c[4] - Vec3::new(0.0, 1.0, 0.0)).length() < 1e-6);
        for p in &c[..4] {
            assert!(
                (p.x.abs() - 0.25 * 0.999).abs() < 1e-6 && (p.z.abs() - 0.25 * 0.999).abs() < 1e-6
            );
        }
        let disk = VirtualLight::Disk {
            center: Vec3::ZERO,
            normal: Vec3::Y,
            radius: 1.0,
            radiance: Vec3::ONE,
            shadow_points: Default::default(),
        };
        let c = disk.shadow_corners();
        assert_eq!(c.len(), 5);
        for p in &c[..4] {
            assert!((p.length() - 0.999 * crate::accumulate::abi::DISK_AREA_SCALE).abs() < 1e-5);
        }
    }

    #[test]
    fn samples_buy_square_grids() {
        let grids: Vec<u32> = [0, 1, 3, 4, 15, 16, 63, 64, 255, 256, 10_000]
            .iter()
            .map(|&s| grid_for(s))
            .collect();
        assert_eq!(grids, [1, 1, 1, 2, 2, 4, 4, 8, 8, 16, 16]);
    }

    #[test]
    fn cells_tile_the_aperture() {
        for light in [
            square(0.5),
            VirtualLight::Disk {
                center: Vec3::new(0.2, 2.0, 0.1),
                normal: Vec3::new(0.3, -1.0, 0.2).normalize(),
                radius: 0.3,
                radiance: Vec3::ONE,
                shadow_points: Default::default(),
            },
            VirtualLight::Polygon {
                vertices: vec![
                    Vec3::ZERO,
                    Vec3::new(2.0, 0.0, 0.0),
                    Vec3::new(0.0, 0.0, 0.1),
                ],
                normal: Vec3::NEG_Y,
                radiance: Vec3::ONE,
                shadow_points: Default::default(),
            },
        ] {
            let whole = match &light {
                VirtualLight::Disk { radius, .. } => {
                    let r = (*radius * crate::accumulate::abi::DISK_AREA_SCALE) as f64;
                    // The 32-gon's area.
                    16.0 * r * r * (std::f64::consts::PI / 16.0).sin()
                }
                VirtualLight::Polygon { vertices, .. } => super::super::polygon_area(vertices),
                _ => unreachable!(),
            };
            for grid in [2, 4, 8, 16] {
                let cells = light.shadow_cells(grid);
                assert!(!cells.is_empty() && cells.len() <= (grid * grid) as usize);
                let sum: f64 = cells.iter().map(cell_area).sum();
                assert!(
                    (sum / whole - 1.0).abs() < 1e-5,
                    "grid {grid}: {sum} of {whole}"
                );
                for c in &cells {
                    assert!(c.corners().len() >= 3);
                }
            }
        }
        assert_eq!(square(0.5).shadow_cells(4).len(), 16);
        // A 20:1 strip is cut along its length only.
        let strip = &VirtualLight::Polygon {
            vertices: vec![
                Vec3::ZERO,
                Vec3::new(2.0, 0.0, 0.0),
                Vec3::new(2.0, 0.0, 0.1),
                Vec3::new(0.0, 0.0, 0.1),
            ],
            normal: Vec3::NEG_Y,
            radiance: Vec3::ONE,
            shadow_points: Default::default(),
        };
        let cells = strip.shadow_cells(2);
        assert_eq!(cells.len(), 4);
        let mut along: Vec<f32> = cells.iter().map(|c| c.sample.x).collect();
        along.sort_by(f32::total_cmp);
        assert_eq!(along, [0.25, 0.75, 1.25, 1.75]);
    }
}
