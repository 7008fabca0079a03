//! Chart generation: which triangles of an object share a lightmap island, and where each
//! triangle corner lands in the island's texel rectangle.

use super::AtlasSettings;
use crate::scene::{Mesh, Object, ObjectId};
use glam::{Vec2, Vec3};
use std::collections::HashMap;

/// One island of texels before packing. Corner coordinates are in texels from the top-left
/// of the chart's rectangle, padding included.
#[derive(Clone, Debug)]
pub struct Chart {
    pub object: ObjectId,
    pub triangles: Vec<u32>,
    pub corners: Vec<[Vec2; 3]>,
    pub size: [u32; 2],
    pub from_asset_uvs: bool,
}

/// The charts of one object plus what the report needs.
pub struct ObjectCharts {
    pub charts: Vec<Chart>,
    pub seam_edges: u64,
    pub downscaled: u32,
}

fn tri_area2(a: Vec2, b: Vec2, c: Vec2) -> f32 {
    (b - a).perp_dot(c - a)
}

/// Builds the charts of one object.
pub fn charts_for_object(
    id: ObjectId,
    object: &Object,
    mesh: &Mesh,
    s: &AtlasSettings,
) -> ObjectCharts {
    let world: Vec<[Vec3; 3]> = (0..mesh.triangles.len())
        .map(|t| {
            mesh.triangle_positions(t)
                .map(|p| object.transform.transform_point3(p))
        })
        .collect();
    let limit = (s.page_size - 2 * s.padding - 2) as f32;
    let mut out = match &mesh.lightmap_uvs {
        Some(uvs) => asset_uv_chart(id, mesh, uvs, &world, s, limit),
        None => None,
    }
    .unwrap_or_else(|| grown_charts(id, mesh, &world, s, limit));
    out.seam_edges = count_seams(mesh, &out.charts);
    out
}

/// One chart from the asset's own lightmap UVs, scaled to the requested mean density.
fn asset_uv_chart(
    id: ObjectId,
    mesh: &Mesh,
    uvs: &[Vec2],
    world: &[[Vec3; 3]],
    s: &AtlasSettings,
    limit: f32,
) -> Option<ObjectCharts> {
    let world_area: f32 = world
        .iter()
        .map(|[a, b, c]| 0.5 * (*b - *a).cross(*c - *a).length())
        .sum();
    let uv_area: f32 = mesh
        .triangles
        .iter()
        .map(|&[a, b, c]| 0.5 * tri_area2(uvs[a as usize], uvs[b as usize], uvs[c as usize]).abs())
        .sum();
    if uv_area < 1e-9 || world_area <= 0.0 {
        return None;
    }
    let mut res = ((world_area / uv_area).sqrt() * s.texels_per_metre)
        .ceil()
        .max(4.0);
    let mut downscaled = 0;
    if res > limit {
        res = limit;
        downscaled = 1;
    }
    let pad = s.padding as f32;
    let corners = mesh
        .triangles
        .iter()
        .map(|tri| {
            tri.map(|i| Vec2::new(uvs[i as usize].x, uvs[i as usize].y) * res + Vec2::splat(pad))
        })
        .collect();
    let side = res as u32 + 1 + 2 * s.padding;
    Some(ObjectCharts {
        charts: vec![Chart {
            object: id,
            triangles: (0..mesh.triangles.len() as u32).collect(),
            corners,
            size: [side, side],
            from_asset_uvs: true,
        }],
        seam_edges: 0,
        downscaled,
    })
}

/// Key of a mesh edge by the object-space positions of its ends (order-independent), so
/// that vertices duplicated for normals or UVs still connect.
type EdgeKey = ([u32; 3], [u32; 3]);

/// One side of an edge for the seam count: triangle, the edge's UVs end to end, chart.
type EdgeSide = (u32, Vec2, Vec2, usize);

fn edge_key(mesh: &Mesh, a: u32, b: u32) -> EdgeKey {
    let k = |i: u32| mesh.positions[i as usize].to_array().map(f32::to_bits);
    let (ka, kb) = (k(a), k(b));
    if ka <= kb {
        (ka, kb)
    } else {
        (kb, ka)
    }
}

fn adjacency(mesh: &Mesh) -> Vec<Vec<u32>> {
    // Ordered: the neighbour lists' order decides how charts grow, and a hash map's order
    // differs from run to run (two bakes of one scene laid out different texels).
    let mut edges: std::collections::BTreeMap<EdgeKey, Vec<u32>> = Default::default();
    for (t, &[a, b, c]) in mesh.triangles.iter().enumerate() {
        for (x, y) in [(a, b), (b, c), (c, a)] {
            edges
                .entry(edge_key(mesh, x, y))
                .or_default()
                .push(t as u32);
        }
    }
    let mut adj = vec![Vec::new(); mesh.triangles.len()];
    for tris in edges.values() {
        for &p in tris {
            for &q in tris {
                if p != q {
                    adj[p as usize].push(q);
                }
            }
        }
    }
    adj
}

/// A chart being grown: projection axis and basis, and a grid of its projected triangles for
/// the fold-over test.
struct Growing {
    axis: Vec3,
    u: Vec3,
    v: Vec3,
    tris: Vec<u32>,
    proj: Vec<[Vec2; 3]>,
    min: Vec2,
    max: Vec2,
    grid: HashMap<(i32, i32), Vec<usize>>,
}

const CELL: f32 = 8.0;

impl Growing {
    fn new(axis: Vec3) -> Growing {
        let (u, v) = axis.any_orthonormal_pair();
        Growing {
            axis,
            u,
            v,
            tris: Vec::new(),
            proj: Vec::new(),
            min: Vec2::splat(f32::INFINITY),
            max: Vec2::splat(f32::NEG_INFINITY),
            grid: HashMap::new(),
        }
    }

    fn project(&self, tri: &[Vec3; 3], density: f32) -> [Vec2; 3] {
        tri.map(|p| Vec2::new(p.dot(self.u), p.dot(self.v)) * density)
    }

    fn cells(q: &[Vec2; 3]) -> impl Iterator<Item = (i32, i32)> {
        let mn = q[0].min(q[1]).min(q[2]);
        let mx = q[0].max(q[1]).max(q[2]);
        let (x0, y0, x1, y1) = (
            (mn.x / CELL).floor() as i32,
            (mn.y / CELL).floor() as i32,
            (mx.x / CELL).floor() as i32,
            (mx.y / CELL).floor() as i32,
        );
        (x0..=x1).flat_map(move |x| (y0..=y1).map(move |y| (x, y)))
    }

    fn overlaps(&self, q: &[Vec2; 3]) -> bool {
        let mut seen = std::collections::HashSet::new();
        for cell in Self::cells(q) {
            if let Some(list) = self.grid.get(&cell) {
                for &k in list {
                    if seen.insert(k) && triangles_overlap(&self.proj[k], q) {
                        return true;
                    }
                }
            }
        }
        false
    }

    fn fits(&self, q: &[Vec2; 3], limit: f32) -> bool {
        let mn = self.min.min(q[0].min(q[1]).min(q[2]));
        let mx = self.max.max(q[0].max(q[1]).max(q[2]));
        (mx - mn).max_element() <= limit
    }

    fn add(&mut self, t: u32, q: [Vec2; 3]) {
        let k = self.proj.len();
        for cell in Self::cells(&q) {
            self.grid.entry(cell).or_default().push(k);
        }
        self.min = self.min.min(q[0].min(q[1]).min(q[2]));
        self.max = self.max.max(q[0].max(q[1]).max(q[2]));
        self.tris.push(t);
        self.proj.push(q);
    }
}

/// Whether two projected triangles overlap by more than touching (separating axis test on
/// the six edge normals, with a small tolerance so shared edges do not count).
pub fn triangles_overlap(a: &[Vec2; 3], b: &[Vec2; 3]) -> bool {
    let scale = (a[0].abs().max(a[1].abs()).max(a[2].abs()))
        .max_element()
        .max(1.0);
    let eps = 1e-4 * scale;
    for tri in [a, b] {
        for i in 0..3 {
            let e = tri[(i + 1) % 3] - tri[i];
            let n = Vec2::new(-e.y, e.x);
            if n.length_squared() == 0.0 {
                continue;
            }
            let n = n.normalize();
            let (amin, amax) = a
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(p.dot(n)), hi.max(p.dot(n)))
                });
            let (bmin, bmax) = b
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(p.dot(n)), hi.max(p.dot(n)))
                });
            if amax <= bmin + eps || bmax <= amin + eps {
                return false;
            }
        }
    }
    true
}

/// Grows charts over edge-connected triangles whose normals stay within the angle limit of
/// the seed's, rejecting triangles that would fold over the chart or overflow a page.
fn grown_charts(
    id: ObjectId,
    mesh: &Mesh,
    world: &[[Vec3; 3]],
    s: &AtlasSettings,
    limit: f32,
) -> ObjectCharts {
    let n_tris = world.len();
    let normals: Vec<Vec3> = world
        .iter()
        .map(|[a, b, c]| (*b - *a).cross(*c - *a))
        .collect();
    let areas: Vec<f32> = normals.iter().map(|n| 0.5 * n.length()).collect();
    let unit: Vec<Vec3> = normals.iter().map(|n| n.normalize_or_zero()).collect();
    let adj = adjacency(mesh);
    let cos_max = s.chart_max_angle_deg.to_radians().cos();
    let density = s.texels_per_metre;
    let mut order: Vec<u32> = (0..n_tris as u32).collect();
    order.sort_by(|&a, &b| {
        areas[b as usize]
            .total_cmp(&areas[a as usize])
            .then(a.cmp(&b))
    });
    let mut assigned = vec![false; n_tris];
    let mut charts = Vec::new();
    let mut downscaled = 0;
    for &seed in &order {
        if assigned[seed as usize] {
            continue;
        }
        let axis = if unit[seed as usize] == Vec3::ZERO {
            Vec3::Y
        } else {
            unit[seed as usize]
        };
        let mut g = Growing::new(axis);
        let q = g.project(&world[seed as usize], density);
        g.add(seed, q);
        assigned[seed as usize] = true;
        let mut queue = std::collections::VecDeque::from([seed]);
        while let Some(t) = queue.pop_front() {
            for &nb in &adj[t as usize] {
                if assigned[nb as usize] {
                    continue;
                }
                let degenerate = unit[nb as usize] == Vec3::ZERO;
                if !degenerate && unit[nb as usize].dot(g.axis) < cos_max {
                    continue;
                }
                let q = g.project(&world[nb as usize], density);
                if !g.fits(&q, limit) || (!degenerate && g.overlaps(&q)) {
                    continue;
                }
                g.add(nb, q);
                assigned[nb as usize] = true;
                queue.push_back(nb);
            }
        }
        // A single triangle larger than a page is scaled down to fit.
        let extent = (g.max - g.min).max_element();
        let scale = if extent > limit {
            downscaled += 1;
            limit / extent
        } else {
            1.0
        };
        let pad = Vec2::splat(s.padding as f32);
        let corners: Vec<[Vec2; 3]> = g
            .proj
            .iter()
            .map(|q| q.map(|p| (p - g.min) * scale + pad))
            .collect();
        let ext = (g.max - g.min) * scale;
        let size = [
            ext.x.ceil() as u32 + 1 + 2 * s.padding,
            ext.y.ceil() as u32 + 1 + 2 * s.padding,
        ];
        charts.push(Chart {
            object: id,
            triangles: g.tris,
            corners,
            size,
            from_asset_uvs: false,
        });
    }
    ObjectCharts {
        charts,
        seam_edges: 0,
        downscaled,
    }
}

/// Edges shared by two triangles whose lightmap coordinates differ along the edge.
fn count_seams(mesh: &Mesh, charts: &[Chart]) -> u64 {
    let mut where_: HashMap<u32, (usize, usize)> = HashMap::new();
    for (ci, c) in charts.iter().enumerate() {
        for (k, &t) in c.triangles.iter().enumerate() {
            where_.insert(t, (ci, k));
        }
    }
    let mut edges: HashMap<EdgeKey, Vec<EdgeSide>> = HashMap::new();
    for (t, &[a, b, c]) in mesh.triangles.iter().enumerate() {
        let Some(&(ci, k)) = where_.get(&(t as u32)) else {
            continue;
        };
        let uv = charts[ci].corners[k];
        for (i, (x, y)) in [(a, b), (b, c), (c, a)].into_iter().enumerate() {
            let (ux, uy) = (uv[i], uv[(i + 1) % 3]);
            let key = edge_key(mesh, x, y);
            // Orient the UV pair like the key so both sides compare end to end.
            let swapped = key.0 != mesh.positions[x as usize].to_array().map(f32::to_bits);
            let (u0, u1) = if swapped { (uy, ux) } else { (ux, uy) };
            edges.entry(key).or_default().push((t as u32, u0, u1, ci));
        }
    }
    edges
        .values()
        .filter(|sides| {
            sides.len() == 2
                && (sides[0].3 != sides[1].3
                    || sides[0].1.distance(sides[1].1) > 1e-3
                    || sides[0].2.distance(sides[1].2) > 1e-3)
        })
        .count() as u64
}
