//! Direct virtual lights (paper Section 4.1): each emitter's aperture as a kd-tree whose
//! every node is a virtual light at its level of detail, so direct light is balanced with
//! the same metric as the clustered indirect light.
//!
//! - Points, spheres and directional lights are one leaf.
//! - Planar apertures split their local bounding rectangle along its major extent (to depth
//!   [`MAX_PLANAR_DEPTH`]); a node's region is the aperture inside its rectangle. With a
//!   Lambertian profile the region is emitted exactly as polygons (a disk aperture's root is
//!   the exact disk; its sub-regions clip an equal-area 64-gon); with any other profile the
//!   region is a point at its centroid carrying its share of the intensity (an approximation
//!   that refinement shrinks).
//! - Emissive meshes split their emitting triangle sides at the median centroid along the
//!   major extent; a node with at most K sides emits them exactly as polygons, a larger one
//!   as one disk of the same area at its area-weighted centroid (refinement makes it exact).
//!
//! Node flux is the node's exact share of the emitter's flux (area or area × luminance), and
//! each path is linked to the leaf its emission point lies in for the balancing statistics.

use crate::paths::emitter::{luminance, EmissionShape, Emitter, PlanarAperture};
use crate::paths::qmc::PathSampler;
use crate::paths::{EmitterId, PathRef, PathStore};
use crate::virtual_light::{polygon_area, VirtualLight};
use glam::{DVec3, Vec2, Vec3};
use std::f64::consts::PI;

/// Depth of the kd-tree over a planar aperture (up to 2^8 leaves).
pub const MAX_PLANAR_DEPTH: u8 = 8;

#[derive(Clone, Debug)]
pub enum Region {
    Whole,
    /// A rectangle of the aperture's local plane.
    Rect {
        min: Vec2,
        max: Vec2,
    },
    /// Indices of emitting sides of a surface emitter.
    Sides(Vec<u32>),
}

/// Balancing statistics of the paths that left a node.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EmissionStats {
    pub paths: u64,
    pub hits: u64,
    pub hit_albedo: f64,
    pub hit_distance: f64,
}

#[derive(Clone, Debug)]
pub struct DirectNode {
    pub parent: u32,
    pub children: Option<[u32; 2]>,
    pub depth: u8,
    pub region: Region,
    /// Exact share of the emitter's flux (lm per channel).
    pub flux: DVec3,
    /// Equivalent radius of the region (m): √(area/π); 0 for points and suns.
    pub radius: f32,
    pub stats: EmissionStats,
}

/// The kd-tree of one emitter.
#[derive(Clone, Debug)]
pub struct DirectTree {
    pub emitter: Emitter,
    pub nodes: Vec<DirectNode>,
    max_sides: usize,
}

impl DirectTree {
    pub fn new(emitter: &Emitter, max_lights: usize) -> DirectTree {
        let mut tree = DirectTree {
            emitter: emitter.clone(),
            nodes: Vec::new(),
            max_sides: max_lights.max(1),
        };
        let flux_rgb = emitter.chroma.as_dvec3() * emitter.flux;
        match &emitter.shape {
            EmissionShape::Planar { aperture, .. } => {
                let (min, max) = aperture_bounds(aperture);
                let total = region_area(aperture, min, max);
                tree.build_planar(u32::MAX, 0, min, max, total, emitter.flux);
            }
            EmissionShape::Surface(surface) => {
                let sides: Vec<u32> = (0..surface.sides.len() as u32).collect();
                tree.build_surface(u32::MAX, 0, sides);
            }
            _ => tree.nodes.push(DirectNode {
                parent: u32::MAX,
                children: None,
                depth: 0,
                region: Region::Whole,
                flux: flux_rgb,
                radius: 0.0,
                stats: EmissionStats::default(),
            }),
        }
        tree
    }

    /// Builds the node for the aperture inside [min, max] carrying `share` lm; the children
    /// split it in proportion to their areas (the second gets the remainder, so the leaves
    /// add up to the root's flux to f64 rounding).
    fn build_planar(
        &mut self,
        parent: u32,
        depth: u8,
        min: Vec2,
        max: Vec2,
        area: f64,
        share: f64,
    ) -> u32 {
        let EmissionShape::Planar { aperture, .. } = &self.emitter.shape else {
            unreachable!()
        };
        let aperture = aperture.clone();
        let id = self.nodes.len() as u32;
        self.nodes.push(DirectNode {
            parent,
            children: None,
            depth,
            region: if depth == 0 {
                Region::Whole
            } else {
                Region::Rect { min, max }
            },
            flux: self.emitter.chroma.as_dvec3() * share,
            radius: (area / PI).sqrt() as f32,
            stats: EmissionStats::default(),
        });
        if depth >= MAX_PLANAR_DEPTH {
            return id;
        }
        let ext = max - min;
        let (a_max, b_min) = if ext.x >= ext.y {
            let mid = (min.x + max.x) * 0.5;
            (Vec2::new(mid, max.y), Vec2::new(mid, min.y))
        } else {
            let mid = (min.y + max.y) * 0.5;
            (Vec2::new(max.x, mid), Vec2::new(min.x, mid))
        };
        let (area_a, area_b) = (
            region_area(&aperture, min, a_max),
            region_area(&aperture, b_min, max),
        );
        if area_a <= 0.0 || area_b <= 0.0 {
            // One half holds all the aperture: splitting would not refine anything.
            return id;
        }
        let share_a = share * area_a / (area_a + area_b);
        let a = self.build_planar(id, depth + 1, min, a_max, area_a, share_a);
        let b = self.build_planar(id, depth + 1, b_min, max, area_b, share - share_a);
        self.nodes[id as usize].children = Some([a, b]);
        id
    }

    fn build_surface(&mut self, parent: u32, depth: u8, sides: Vec<u32>) -> u32 {
        let EmissionShape::Surface(surface) = &self.emitter.shape else {
            unreachable!()
        };
        let weight = |s: u32| {
            let i = s as usize;
            surface.cdf[i] - if i == 0 { 0.0 } else { surface.cdf[i - 1] }
        };
        let flux: DVec3 = sides
            .iter()
            .map(|&s| surface.sides[s as usize].chroma.as_dvec3() * weight(s) * self.emitter.flux)
            .sum();
        let area: f64 = sides
            .iter()
            .map(|&s| polygon_area(&surface.sides[s as usize].corners))
            .sum();
        let id = self.nodes.len() as u32;
        let centroids: Vec<Vec3> = sides
            .iter()
            .map(|&s| surface.sides[s as usize].corners.iter().sum::<Vec3>() / 3.0)
            .collect();
        self.nodes.push(DirectNode {
            parent,
            children: None,
            depth,
            region: Region::Sides(sides.clone()),
            flux,
            radius: (area / PI).sqrt() as f32,
            stats: EmissionStats::default(),
        });
        if sides.len() > 1 {
            let (lo, hi) = centroids.iter().fold(
                (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
                |(lo, hi), c| (lo.min(*c), hi.max(*c)),
            );
            let axis = (hi - lo).max_position();
            let mut order: Vec<usize> = (0..sides.len()).collect();
            order.sort_by(|&a, &b| {
                centroids[a][axis]
                    .total_cmp(&centroids[b][axis])
                    .then(sides[a].cmp(&sides[b]))
            });
            let half = order.len() / 2;
            let left: Vec<u32> = order[..half].iter().map(|&i| sides[i]).collect();
            let right: Vec<u32> = order[half..].iter().map(|&i| sides[i]).collect();
            let a = self.build_surface(id, depth + 1, left);
            let b = self.build_surface(id, depth + 1, right);
            self.nodes[id as usize].children = Some([a, b]);
        }
        id
    }

    pub fn id(&self) -> EmitterId {
        self.emitter.id
    }

    /// The virtual lights of a node.
    pub fn lights(&self, node: u32) -> Vec<VirtualLight> {
        let n = &self.nodes[node as usize];
        let flux_rgb = self.emitter.chroma.as_dvec3() * self.emitter.flux;
        match &self.emitter.shape {
            EmissionShape::Point {
                position,
                rotation,
                range,
                ..
            }
            | EmissionShape::Sphere {
                center: position,
                rotation,
                range,
                ..
            } => {
                let profile = self.profile();
                let omega = profile.solid_angle_integral();
                let min_distance = match self.emitter.shape {
                    EmissionShape::Sphere { radius, .. } => radius,
                    _ => 0.0,
                };
                vec![VirtualLight::Point {
                    position: *position,
                    rotation: *rotation,
                    profile,
                    intensity: (n.flux / omega.max(f64::MIN_POSITIVE)).as_vec3(),
                    min_distance,
                    range: *range,
                }]
            }
            EmissionShape::Directional {
                direction,
                disk_radius,
                ..
            } => {
                let area = PI * (*disk_radius as f64).powi(2);
                vec![VirtualLight::Directional {
                    direction: *direction,
                    illuminance: (flux_rgb / area).as_vec3(),
                    flux: flux_rgb.as_vec3(),
                }]
            }
            EmissionShape::Planar {
                position,
                rotation,
                aperture,
                ..
            } => {
                let profile = self.profile();
                let (min, max) = match n.region {
                    Region::Rect { min, max } => (min, max),
                    _ => aperture_bounds(aperture),
                };
                let to_world = |p: Vec2| *position + *rotation * p.extend(0.0);
                let normal = *rotation * Vec3::NEG_Z;
                let polygons =
                    region_polygons(aperture, min, max, matches!(n.region, Region::Whole));
                if matches!(profile, crate::scene::light::EmissionProfile::Lambertian) {
                    let total = region_area(
                        aperture,
                        aperture_bounds(aperture).0,
                        aperture_bounds(aperture).1,
                    );
                    if total <= 0.0 {
                        // A vanishing Lambertian aperture is a point with a cosine profile
                        // (Φ = π·I_peak); dividing by its zero area would make NaN light.
                        return vec![VirtualLight::Point {
                            position: *position,
                            rotation: *rotation,
                            profile,
                            intensity: (flux_rgb / PI).as_vec3(),
                            min_distance: 0.0,
                            range: None,
                        }];
                    }
                    let radiance = (flux_rgb / (PI * total)).as_vec3();
                    if let (Region::Whole, PlanarAperture::Disk { radius }) = (&n.region, aperture)
                    {
                        return vec![VirtualLight::Disk {
                            center: *position,
                            normal,
                            radius: *radius,
                            radiance,
                            shadow_points: Default::default(),
                        }];
                    }
                    polygons
                        .into_iter()
                        .map(|poly| VirtualLight::Polygon {
                            vertices: poly.into_iter().map(to_world).collect(),
                            normal,
                            radiance,
                            shadow_points: Default::default(),
                        })
                        .collect()
                } else {
                    let mut centroid = Vec2::ZERO;
                    let mut area = 0.0f32;
                    for poly in &polygons {
                        let a = polygon_area_2d(poly);
                        centroid += poly.iter().sum::<Vec2>() / poly.len() as f32 * a;
                        area += a;
                    }
                    let centroid = if area > 0.0 {
                        centroid / area
                    } else {
                        (min + max) * 0.5
                    };
                    let omega = profile.solid_angle_integral();
                    vec![VirtualLight::Point {
                        position: to_world(centroid),
                        rotation: *rotation,
                        profile,
                        intensity: (n.flux / omega.max(f64::MIN_POSITIVE)).as_vec3(),
                        min_distance: n.radius,
                        range: None,
                    }]
                }
            }
            EmissionShape::Surface(surface) => {
                let Region::Sides(sides) = &n.region else {
                    return Vec::new();
                };
                let weight = |s: u32| {
                    let i = s as usize;
                    surface.cdf[i] - if i == 0 { 0.0 } else { surface.cdf[i - 1] }
                };
                if sides.len() <= self.max_sides {
                    return sides
                        .iter()
                        .map(|&s| {
                            let side = &surface.sides[s as usize];
                            let area = polygon_area(&side.corners);
                            let lum = weight(s) * self.emitter.flux / (PI * area);
                            VirtualLight::Polygon {
                                vertices: side.corners.to_vec(),
                                normal: side.normal,
                                radiance: side.chroma * lum as f32,
                                shadow_points: Default::default(),
                            }
                        })
                        .collect();
                }
                let mut centroid = DVec3::ZERO;
                let mut normal = DVec3::ZERO;
                let mut area = 0.0;
                for &s in sides {
                    let side = &surface.sides[s as usize];
                    let a = polygon_area(&side.corners);
                    centroid += (side.corners.iter().sum::<Vec3>() / 3.0).as_dvec3() * a;
                    normal += side.normal.as_dvec3() * a;
                    area += a;
                }
                if area <= 0.0 {
                    // Degenerate emissive triangles emit nothing (their flux is zero).
                    return Vec::new();
                }
                let radius = (area / PI).sqrt();
                vec![VirtualLight::Disk {
                    center: (centroid / area).as_vec3(),
                    normal: normal.normalize_or(DVec3::Y).as_vec3(),
                    radius: radius as f32,
                    radiance: (n.flux / (PI * PI * radius * radius)).as_vec3(),
                    shadow_points: Default::default(),
                }]
            }
        }
    }

    fn profile(&self) -> crate::scene::light::EmissionProfile {
        self.emitter.profile.clone()
    }

    /// The leaf path `path` leaves from.
    pub fn leaf_of(&self, path: u32) -> u32 {
        let sampler = PathSampler::new(self.emitter.id.seed(), path);
        let mut id = 0u32;
        loop {
            let Some([a, b]) = self.nodes[id as usize].children else {
                return id;
            };
            let inside = |n: u32| match &self.nodes[n as usize].region {
                Region::Rect { min, max } => {
                    let EmissionShape::Planar {
                        position, rotation, ..
                    } = &self.emitter.shape
                    else {
                        return false;
                    };
                    let o = self.emitter.emit(&sampler).origin;
                    let local = (rotation.inverse() * (o - *position)).truncate();
                    local.cmpge(*min).all() && local.cmple(*max).all()
                }
                Region::Sides(sides) => self
                    .emitter
                    .surface_side(&sampler)
                    .is_some_and(|s| sides.contains(&(s as u32))),
                Region::Whole => true,
            };
            id = if inside(a) { a } else { b };
        }
    }

    /// Recomputes every node's emission statistics from the emitter's stored paths.
    pub fn collect_stats(&mut self, store: &PathStore) {
        for n in &mut self.nodes {
            n.stats = EmissionStats::default();
        }
        let id = self.emitter.id;
        let Some((count, _)) = store.paths_of(id) else {
            return;
        };
        for path in 0..count {
            let leaf = self.leaf_of(path);
            let Some((vertices, _)) = store.path(PathRef { emitter: id, path }) else {
                continue;
            };
            let mut node = leaf;
            loop {
                let s = &mut self.nodes[node as usize].stats;
                s.paths += 1;
                if let Some(v) = vertices.first() {
                    s.hits += 1;
                    s.hit_albedo += v.albedo as f64;
                    s.hit_distance += v.t as f64;
                }
                let parent = self.nodes[node as usize].parent;
                if parent == u32::MAX {
                    break;
                }
                node = parent;
            }
        }
    }

    /// I_max / Φ of the emitter's profile (the directionality term D of the metric).
    pub fn directionality(&self) -> f64 {
        match &self.emitter.shape {
            EmissionShape::Directional { .. } | EmissionShape::Surface(_) => 1.0 / PI,
            _ => 1.0 / self.profile().solid_angle_integral().max(f64::MIN_POSITIVE),
        }
    }

    /// Luminous flux of a node (lm).
    pub fn luminous_flux(&self, node: u32) -> f64 {
        luminance(self.nodes[node as usize].flux.as_vec3()) as f64
    }
}

fn polygon_area_2d(p: &[Vec2]) -> f32 {
    crate::scene::light::polygon_area(p).abs()
}

/// Local bounding rectangle of a planar aperture.
pub fn aperture_bounds(a: &PlanarAperture) -> (Vec2, Vec2) {
    match a {
        PlanarAperture::Rectangle { width, height } => {
            let h = Vec2::new(*width, *height) * 0.5;
            (-h, h)
        }
        PlanarAperture::Disk { radius } => (Vec2::splat(-radius), Vec2::splat(*radius)),
        PlanarAperture::Triangles { triangles, .. } => triangles.iter().flatten().fold(
            (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        ),
    }
}

/// The aperture inside a rectangle as convex polygons (local 2-D).
fn region_polygons(a: &PlanarAperture, min: Vec2, max: Vec2, whole: bool) -> Vec<Vec<Vec2>> {
    let pieces: Vec<Vec<Vec2>> = match a {
        PlanarAperture::Rectangle { width, height } => {
            let h = Vec2::new(*width, *height) * 0.5;
            vec![vec![
                Vec2::new(-h.x, -h.y),
                Vec2::new(h.x, -h.y),
                Vec2::new(h.x, h.y),
                Vec2::new(-h.x, h.y),
            ]]
        }
        PlanarAperture::Disk { radius } => {
            // Equal-area 64-gon: R' = R·√(2π / (n·sin(2π/n))).
            let n = 64;
            let scale = (2.0 * std::f32::consts::PI
                / (n as f32 * (2.0 * std::f32::consts::PI / n as f32).sin()))
            .sqrt();
            vec![(0..n)
                .map(|k| {
                    let phi = k as f32 / n as f32 * 2.0 * std::f32::consts::PI;
                    Vec2::new(phi.cos(), phi.sin()) * radius * scale
                })
                .collect()]
        }
        PlanarAperture::Triangles { triangles, .. } => {
            triangles.iter().map(|t| t.to_vec()).collect()
        }
    };
    if whole {
        return pieces;
    }
    pieces
        .into_iter()
        .map(|p| super::clip::clip_box(p, 0..2, &min, &max))
        .filter(|p| p.len() >= 3 && polygon_area_2d(p) > 0.0)
        .collect()
}

fn region_area(a: &PlanarAperture, min: Vec2, max: Vec2) -> f64 {
    region_polygons(a, min, max, false)
        .iter()
        .map(|p| polygon_area_2d(p) as f64)
        .sum()
}
