//! The engine's picture of its own remaining error, per lightmap tile, and the samples the
//! visible weight that orders its updates is taken on.
//!
//! Every tile keeps sample texels, one per block of it (object-space, placed with the
//! current epoch; each weighs the texels of its block). A node's *footprint* is the
//! illuminance (luminance, lx) its virtual lights give each sample without visibility:
//! cheap closed forms (point and directional lights exactly; polygons and disks as a
//! Lambertian patch at their centroid with the distance softened by the patch's own size,
//! so nothing diverges at contact). What a pending update changes at a sample
//! (`engine::weights`):
//! - lights changed (invalid flux): the footprint of the current lights less that of what
//!   was baked;
//! - visibility changed (same lights, older epoch): the footprint where a sample's segment to
//!   the light meets a changed object's box (old or new) or the sample lies on a changed
//!   object, zero elsewhere (the texels differential re-evaluation would touch), of unknown
//!   sign;
//! - queued structure changes: the footprint of what enters less that of what leaves; power
//!   changes of an emitter: footprint · (Φ_new/Φ_old − 1); Refine, Merge and a new cut from
//!   the roots (the same VPLs, another approximation of their light): the footprint of what
//!   enters less that of what leaves (near the cells they change, a finer or coarser cut
//!   lights texels differently, and the converged state holds the new cut).
//!
//! The estimate sums the changes of known sign with their signs and adds the visibility
//! changes as magnitudes, scaled by the share measured to change (`engine::between`).

use crate::accumulate::{ChangedGeometry, Epoch};
use crate::atlas::{Atlas, Texel};
use crate::lightmap::{TileRef, TILE_SIZE};
use crate::paths::emitter::luminance;
use crate::virtual_light::VirtualLight;
use glam::Vec3;

/// Sample texels the estimate's sampling aims at over the whole atlas: small scenes get up
/// to 1,024 per tile (one per 2 × 2 block), large ones no fewer than 4 per tile (one per
/// 32 × 32 block), so a footprint costs about the same per node at any size.
pub const SAMPLE_TARGET: usize = 1 << 10;

/// A sample texel and the valid texels of its block it stands for.
#[derive(Clone, Copy, Debug)]
struct Sample {
    texel: Texel,
    weight: f32,
    /// Where it lies in the lightmap: page and index in the page.
    page: u32,
    index: u32,
}

/// A tile with lightmapped texels and the range of its samples.
#[derive(Clone, Debug)]
pub struct TileSamples {
    pub tile: TileRef,
    /// Valid texels in the tile.
    pub texels: u32,
    samples: std::ops::Range<usize>,
}

/// Sample texels spread over every tile of an atlas that holds lightmapped texels, one per
/// block of the tile: a footprint is a value per sample, and a sample weighs the texels of
/// its block, so the RMS over texels sees how light varies inside a tile (a chart of a few
/// blocks, a shadow across one), not only the tile's mean.
#[derive(Clone, Debug, Default)]
pub struct Tiles {
    pub tiles: Vec<TileSamples>,
    samples: Vec<Sample>,
    pub total_texels: u64,
}

impl Tiles {
    /// Samples for an atlas aiming at `target` in all (at least 4 a tile).
    pub fn new(atlas: &Atlas, target: usize) -> Tiles {
        let tile_count: usize = atlas
            .pages
            .iter()
            .map(|p| (p.width.div_ceil(TILE_SIZE) * p.height.div_ceil(TILE_SIZE)) as usize)
            .sum();
        let per_tile = (target / tile_count.max(1)).clamp(4, 1024);
        // The block side: 2 (1024 a tile), 4 (256), 8 (64), 16 (16) or 32 (4).
        let block = if per_tile >= 1024 {
            2
        } else if per_tile >= 256 {
            4
        } else if per_tile >= 64 {
            8
        } else if per_tile >= 16 {
            16
        } else {
            32
        };
        let mut tiles = Vec::new();
        let mut samples = Vec::new();
        for (p, page) in atlas.pages.iter().enumerate() {
            for ty in 0..page.height.div_ceil(TILE_SIZE) {
                for tx in 0..page.width.div_ceil(TILE_SIZE) {
                    let first = samples.len();
                    let mut texels = 0u32;
                    for by in (ty * TILE_SIZE..((ty + 1) * TILE_SIZE).min(page.height))
                        .step_by(block as usize)
                    {
                        for bx in (tx * TILE_SIZE..((tx + 1) * TILE_SIZE).min(page.width))
                            .step_by(block as usize)
                        {
                            let mut valid = Vec::new();
                            for y in by..(by + block).min(page.height) {
                                for x in bx..(bx + block).min(page.width) {
                                    let index = y * page.width + x;
                                    if let Some(t) = &page.texels[index as usize] {
                                        if !t.invalid {
                                            valid.push((*t, index));
                                        }
                                    }
                                }
                            }
                            if valid.is_empty() {
                                continue;
                            }
                            texels += valid.len() as u32;
                            // The middle of the block's valid texels in scan order.
                            let (texel, index) = valid[valid.len() / 2];
                            samples.push(Sample {
                                texel,
                                weight: valid.len() as f32,
                                page: p as u32,
                                index,
                            });
                        }
                    }
                    if texels == 0 {
                        continue;
                    }
                    tiles.push(TileSamples {
                        tile: TileRef {
                            page: p as u32,
                            x: tx,
                            y: ty,
                        },
                        texels,
                        samples: first..samples.len(),
                    });
                }
            }
        }
        let total_texels = tiles.iter().map(|t| t.texels as u64).sum();
        Tiles {
            tiles,
            samples,
            total_texels,
        }
    }

    /// Sample texels (the length of every footprint).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The texels each sample stands for.
    pub fn weights(&self) -> Vec<f32> {
        self.samples.iter().map(|s| s.weight).collect()
    }

    /// The lightmap's luminance at each sample (lx).
    pub fn values(&self, lightmap: &crate::lightmap::Lightmap) -> Vec<f32> {
        self.samples
            .iter()
            .map(|s| {
                luminance(Vec3::from(
                    lightmap.texel(s.page as usize, s.index as usize),
                ))
            })
            .collect()
    }

    /// Illuminance (lx, luminance, no visibility) `lights` give each sample, in the placement
    /// of `epoch`.
    pub fn footprint(&self, lights: &[VirtualLight], epoch: &Epoch) -> Vec<f32> {
        let lights: Vec<Approximated> = lights.iter().map(Approximated::new).collect();
        self.samples
            .iter()
            .map(|s| match epoch.place(&s.texel) {
                Some((x, n)) => lights.iter().map(|l| l.at(x, n)).sum::<f32>(),
                None => 0.0,
            })
            .collect()
    }

    /// Like [`Tiles::footprint`], counting only samples whose light can differ between two
    /// epochs: on a changed object (unless `on_moved` is false: that part is shown already),
    /// or with the segment to a light meeting a changed box.
    pub fn changed_footprint(
        &self,
        lights: &[VirtualLight],
        epoch: &Epoch,
        changed: &ChangedGeometry,
        on_moved: bool,
    ) -> Vec<f32> {
        let lights: Vec<(Approximated, ShadowTarget)> = lights
            .iter()
            .map(|l| {
                let a = Approximated::new(l);
                let target = a.shadow_target();
                (a, target)
            })
            .collect();
        self.samples
            .iter()
            .map(|s| {
                let Some((x, n)) = epoch.place(&s.texel) else {
                    return 0.0;
                };
                let on_changed = changed.object_changed(s.texel.object);
                if on_changed && !on_moved {
                    return 0.0;
                }
                lights
                    .iter()
                    .filter(|(_, t)| on_changed || t.meets(x, &changed.boxes))
                    .map(|(l, _)| l.at(x, n))
                    .sum()
            })
            .collect()
    }

    /// Σ over samples of the texels they stand for · their values: the error mass of a
    /// footprint (lx · texels).
    pub fn mass(&self, per_sample: &[f32]) -> f64 {
        self.samples
            .iter()
            .zip(per_sample)
            .map(|(s, &e)| s.weight as f64 * e as f64)
            .sum()
    }

    /// RMS over texels of per-sample values.
    pub fn rms(&self, per_sample: &[f32]) -> f64 {
        let sq: f64 = self
            .samples
            .iter()
            .zip(per_sample)
            .map(|(s, &e)| s.weight as f64 * (e as f64).powi(2))
            .sum();
        (sq / self.total_texels.max(1) as f64).sqrt()
    }

    /// Per tile, the RMS over its texels of per-sample values (lx).
    pub fn per_tile(&self, per_sample: &[f32]) -> Vec<f32> {
        self.tiles
            .iter()
            .map(|t| {
                let sq: f64 = self.samples[t.samples.clone()]
                    .iter()
                    .zip(&per_sample[t.samples.clone()])
                    .map(|(s, &e)| s.weight as f64 * (e as f64).powi(2))
                    .sum();
                (sq / t.texels.max(1) as f64).sqrt() as f32
            })
            .collect()
    }
}

/// A light as the footprints approximate it, with what does not depend on the sample
/// (an area light's centroid, area and luminance) worked out once per footprint instead of
/// at every sample: the same operations in the same order per sample, so the same bits.
enum Approximated<'a> {
    /// Point and directional lights: their own irradiance.
    Exact(&'a VirtualLight),
    /// An area light as a patch at its centroid.
    Patch {
        centre: Vec3,
        normal: Vec3,
        /// Area / π.
        spread: f32,
        /// Luminous flux / π: L·A, since Φ = π·L·A.
        radiance_area: f32,
        /// Touching the patch: the radiance's full hemisphere, π·L = Φ/A.
        contact: f32,
    },
}

impl Approximated<'_> {
    fn new(light: &VirtualLight) -> Approximated<'_> {
        match light {
            VirtualLight::Point { .. } | VirtualLight::Directional { .. } => {
                Approximated::Exact(light)
            }
            VirtualLight::Polygon { .. } | VirtualLight::Disk { .. } => {
                let (centre, normal, area) = patch(light);
                let flux = luminance(light.flux());
                Approximated::Patch {
                    centre,
                    normal,
                    spread: area / std::f32::consts::PI,
                    radiance_area: flux / std::f32::consts::PI,
                    contact: flux / area.max(f32::MIN_POSITIVE),
                }
            }
        }
    }

    /// Where a sample's shadow segment to the light ends (an area light's is its centroid,
    /// worked out already).
    fn shadow_target(&self) -> ShadowTarget {
        match *self {
            Approximated::Exact(VirtualLight::Directional { direction, .. }) => {
                ShadowTarget::Direction(-*direction)
            }
            Approximated::Exact(VirtualLight::Point { position, .. }) => {
                ShadowTarget::Point(*position)
            }
            Approximated::Exact(light) => ShadowTarget::Point(patch(light).0),
            Approximated::Patch { centre, .. } => ShadowTarget::Point(centre),
        }
    }

    /// Illuminance (luminance, lx) at `x` with normal `n`.
    fn at(&self, x: Vec3, n: Vec3) -> f32 {
        match *self {
            Approximated::Exact(light) => luminance(light.irradiance(x, n)),
            Approximated::Patch {
                centre,
                normal,
                spread,
                radiance_area,
                contact,
            } => {
                let d = centre - x;
                let len2 = d.length_squared();
                let len = len2.sqrt();
                if len == 0.0 {
                    return contact;
                }
                let cos_r = n.dot(d) / len;
                let cos_e = -normal.dot(d) / len;
                if cos_r <= 0.0 || cos_e <= 0.0 {
                    return 0.0;
                }
                radiance_area * cos_r * cos_e / (len2 + spread)
            }
        }
    }
}

/// Centroid, normal and area of an area light.
fn patch(light: &VirtualLight) -> (Vec3, Vec3, f32) {
    match light {
        VirtualLight::Polygon {
            vertices, normal, ..
        } => {
            let centre = vertices.iter().copied().sum::<Vec3>() / vertices.len().max(1) as f32;
            let area = crate::virtual_light::polygon_area(vertices) as f32;
            (centre, *normal, area)
        }
        VirtualLight::Disk {
            center,
            normal,
            radius,
            ..
        } => (*center, *normal, std::f32::consts::PI * radius * radius),
        _ => (Vec3::ZERO, Vec3::Z, 0.0),
    }
}

/// Where a sample's shadow segment to a light ends: its centre (for an area light, the
/// centroid), or for a directional light a long ray against its direction.
enum ShadowTarget {
    Point(Vec3),
    Direction(Vec3),
}

impl ShadowTarget {
    /// Whether the segment from `x` meets one of the boxes.
    fn meets(&self, x: Vec3, boxes: &[[f32; 6]]) -> bool {
        let (dir, t_max) = match *self {
            ShadowTarget::Point(p) => (p - x, 1.0),
            ShadowTarget::Direction(d) => (d, f32::INFINITY),
        };
        boxes.iter().any(|b| segment_meets(x, dir, t_max, b))
    }
}

fn segment_meets(o: Vec3, d: Vec3, t_max: f32, b: &[f32; 6]) -> bool {
    let (mut t0, mut t1) = (0.0f32, t_max);
    for a in 0..3 {
        let inv = 1.0 / d[a];
        let (mut near, mut far) = ((b[a] - o[a]) * inv, (b[a + 3] - o[a]) * inv);
        if near > far {
            std::mem::swap(&mut near, &mut far);
        }
        // NaN (origin on a slab plane along a zero component) keeps the interval.
        if near > t0 {
            t0 = near;
        }
        if far < t1 {
            t1 = far;
        }
        if t0 > t1 {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_and_boxes() {
        let b = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let o = Vec3::new(-1.0, 0.5, 0.5);
        assert!(segment_meets(o, Vec3::new(2.0, 0.0, 0.0), 1.0, &b));
        assert!(!segment_meets(o, Vec3::new(0.5, 0.0, 0.0), 1.0, &b));
        assert!(!segment_meets(o, Vec3::new(0.0, 1.0, 0.0), 1.0, &b));
        assert!(segment_meets(o, Vec3::X, f32::INFINITY, &b));
    }

    #[test]
    fn area_light_approximation_matches_far_field_and_stays_finite_at_contact() {
        let disk = VirtualLight::Disk {
            center: Vec3::new(0.0, 0.0, 2.0),
            normal: -Vec3::Z,
            radius: 0.05,
            radiance: Vec3::splat(1000.0),
            shadow_points: Default::default(),
        };
        let x = Vec3::ZERO;
        let exact = luminance(disk.irradiance(x, Vec3::Z));
        let approx = Approximated::new(&disk).at(x, Vec3::Z);
        assert!((approx / exact - 1.0).abs() < 0.01, "{approx} vs {exact}");
        let touching = Approximated::new(&disk).at(Vec3::new(0.0, 0.0, 2.0), Vec3::Z);
        assert!(touching.is_finite() && touching > 0.0);
        let below = Approximated::new(&disk).at(Vec3::new(0.0, 0.0, 3.0), Vec3::Z);
        assert_eq!(below, 0.0);
    }
}
