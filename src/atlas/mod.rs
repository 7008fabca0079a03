//! The lightmap atlas (paper Section 3.1): every lightmapped object's surface laid out in
//! texel pages at a given density, and per texel the surface sample the baker lights.
//!
//! - Objects whose mesh has lightmap UVs (glTF TEXCOORD_1) keep them: the object becomes one
//!   chart, its square sized so that the mean density matches the setting.
//! - Otherwise triangles are grown into charts ([`chart`]): connected across shared edges,
//!   normals within [`AtlasSettings::chart_max_angle_deg`] of the chart's, no fold-over in the
//!   projection, extent bounded by the page. A chart is projected onto the plane normal to
//!   its seed triangle at the texel density (density varies by at most 1/cos of the angle
//!   limit).
//! - Charts are packed into pages with a skyline packer ([`pack`]), `padding` texels apart;
//!   pages are cropped to the charts they hold.
//! - Texels are assigned by rasterization ([`raster`]): a texel whose centre lies in a
//!   triangle belongs to it; texels that a triangle only partly covers go to it when no
//!   triangle claims them (conservative rasterization: thin triangles still get texels); a
//!   triangle left with none takes one from a neighbour that has several.
//! - Validity: a texel whose hemisphere rays meet back faces more often than
//!   [`AtlasSettings::backface_threshold`] lies inside geometry or behind a surface and is
//!   marked invalid, as production bakers do.

pub mod chart;
pub mod dynamic;
pub mod pack;
pub mod raster;
pub mod shard;

use crate::scene::{ObjectId, SceneState};
use crate::trace::{offset_ray_origin, Ray, SceneBvh};
use glam::{Vec2, Vec3};
use rayon::prelude::*;
use serde::Serialize;

/// How the atlas is laid out. Every field is a user setting with a documented default.
#[derive(Clone, Debug, Serialize)]
pub struct AtlasSettings {
    /// Texels per metre of world-space surface (default 16: a 6.25 cm texel).
    pub texels_per_metre: f32,
    /// Empty texels kept around every chart (default 2), so filtering and dilation of one
    /// chart never reads another.
    pub padding: u32,
    /// Width and height of a page in texels (default 1024).
    pub page_size: u32,
    /// Largest angle between a triangle's normal and its chart's (default 50°).
    pub chart_max_angle_deg: f32,
    /// Rays per texel for the validity test (default 16; 0 skips it).
    pub validity_rays: u32,
    /// Fraction of back-face hits above which a texel is invalid (default 0.3).
    pub backface_threshold: f32,
    /// Most texels (over all pages) an atlas may allocate (default 64 M, about 2.8 GB of
    /// texel records): beyond it the build fails with the count it would need instead of
    /// exhausting memory.
    pub max_texels: u64,
}

impl Default for AtlasSettings {
    fn default() -> Self {
        AtlasSettings {
            texels_per_metre: 16.0,
            padding: 2,
            page_size: 1024,
            chart_max_angle_deg: 50.0,
            validity_rays: 16,
            backface_threshold: 0.3,
            max_texels: 64 << 20,
        }
    }
}

/// Why an atlas cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AtlasError {
    /// A setting out of its range (named in the message).
    #[error("{0}")]
    Settings(String),
    /// More texels than `max_texels` allows.
    #[error("the atlas would need {needed} texels in {pages} pages, more than the limit of {max}; lower texels_per_metre (now {texels_per_metre}) or raise max_texels")]
    TooManyTexels {
        needed: u64,
        pages: usize,
        max: u64,
        texels_per_metre: f32,
    },
    /// A chart larger than a page.
    #[error(transparent)]
    Pack(#[from] pack::PackError),
}

impl AtlasSettings {
    /// Checks the settings, naming the bad one.
    pub fn validate(&self) -> Result<(), AtlasError> {
        let bad = |m: String| Err(AtlasError::Settings(m));
        if !(self.texels_per_metre.is_finite()
            && self.texels_per_metre > 0.0
            && self.texels_per_metre <= 1e5)
        {
            return bad(format!(
                "texels_per_metre must be in (0, 1e5], got {}",
                self.texels_per_metre
            ));
        }
        if !(16..=16384).contains(&self.page_size) {
            return bad(format!(
                "page_size must be 16..16384, got {}",
                self.page_size
            ));
        }
        if self.padding > self.page_size / 8 {
            return bad(format!(
                "padding {} is too large for page size {}",
                self.padding, self.page_size
            ));
        }
        if !(1.0..=89.0).contains(&self.chart_max_angle_deg) {
            return bad("chart_max_angle_deg must be in 1..89".into());
        }
        if !(0.0..=1.0).contains(&self.backface_threshold) {
            return bad("backface_threshold must be in 0..1".into());
        }
        Ok(())
    }
}

/// What a texel holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Texel {
    pub object: ObjectId,
    /// Triangle index within the object's mesh.
    pub triangle: u32,
    /// Sample position and shading normal in object space.
    pub position: Vec3,
    pub normal: Vec3,
    /// The texel centre lies inside the triangle (false: claimed by conservative coverage).
    pub centre_covered: bool,
    /// The sample is inside geometry or sees mostly back faces.
    pub invalid: bool,
}

/// One page of texels, row-major.
#[derive(Clone, Debug)]
pub struct AtlasPage {
    pub width: u32,
    pub height: u32,
    pub texels: Vec<Option<Texel>>,
    /// Chart index of each texel (u32::MAX where empty), for padding and seam checks.
    pub chart_of: Vec<u32>,
    /// The page's valid texels in small groups that lie close together on one object
    /// ([`TexelBlock`]): the unit the accumulation culls lights for.
    pub blocks: Vec<TexelBlock>,
}

/// Side of the square of texels a [`TexelBlock`] is cut from.
pub const BLOCK_SIDE: u32 = 8;

/// The valid texels of one chart within one 8 × 8 square of a page, with the object-space
/// box around their sample positions. A chart is a connected patch of one object's surface,
/// so a block is a small piece of surface whose box, placed by the object's transform in an
/// epoch, bounds every texel's position: what a light can be proven not to reach there it
/// reaches at no texel of the block.
#[derive(Clone, Debug)]
pub struct TexelBlock {
    pub object: ObjectId,
    /// Indices into the page's texels, increasing.
    pub texels: Vec<u32>,
    /// Object-space box of the texels' sample positions.
    pub min: Vec3,
    pub max: Vec3,
    /// Object-space unit axis of the texels' normals, and the largest distance of a texel's
    /// unit normal from it (0 for a flat block): every normal n has |n − normal| ≤ spread.
    pub normal: Vec3,
    pub spread: f32,
}

impl AtlasPage {
    /// Cuts the page's valid texels into [`TexelBlock`]s (row-major by square, then by chart).
    pub(crate) fn cut_blocks(&self) -> Vec<TexelBlock> {
        let mut blocks = Vec::new();
        let (w, h) = (self.width, self.height);
        for by in (0..h).step_by(BLOCK_SIDE as usize) {
            for bx in (0..w).step_by(BLOCK_SIDE as usize) {
                let mut by_chart: std::collections::BTreeMap<u32, TexelBlock> = Default::default();
                for y in by..(by + BLOCK_SIDE).min(h) {
                    for x in bx..(bx + BLOCK_SIDE).min(w) {
                        let i = (y * w + x) as usize;
                        let Some(t) = self.texels[i].as_ref().filter(|t| !t.invalid) else {
                            continue;
                        };
                        let b = by_chart.entry(self.chart_of[i]).or_insert(TexelBlock {
                            object: t.object,
                            texels: Vec::new(),
                            min: t.position,
                            max: t.position,
                            normal: Vec3::ZERO,
                            spread: 0.0,
                        });
                        b.texels.push(i as u32);
                        b.min = b.min.min(t.position);
                        b.max = b.max.max(t.position);
                    }
                }
                blocks.extend(by_chart.into_values());
            }
        }
        for b in &mut blocks {
            let normals = b.texels.iter().filter_map(|&i| {
                let n = self.texels[i as usize].as_ref()?.normal.normalize_or_zero();
                (n != Vec3::ZERO).then_some(n)
            });
            let axis = normals.clone().sum::<Vec3>().normalize_or_zero();
            b.normal = axis;
            b.spread = if axis == Vec3::ZERO {
                2.0
            } else {
                normals.map(|n| (n - axis).length()).fold(0.0, f32::max) * (1.0 + 1e-4) + 1e-6
            };
        }
        blocks
    }
}

/// Where a chart sits.
#[derive(Clone, Debug)]
pub struct PlacedChart {
    pub object: ObjectId,
    /// Triangles of the object's mesh in this chart.
    pub triangles: Vec<u32>,
    pub page: u32,
    /// Top-left texel of the chart's rectangle (padding included) and its size.
    pub origin: [u32; 2],
    pub size: [u32; 2],
    /// True when the chart came from the asset's own lightmap UVs.
    pub from_asset_uvs: bool,
}

/// Summary numbers for reports and `kiln inspect`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct AtlasStats {
    pub pages: u32,
    /// The largest page side allowed (pages are cropped to their charts below it).
    pub page_size: u32,
    pub used_texels: u64,
    /// Used texels over all page texels.
    pub utilization: f64,
    pub charts: u32,
    /// Mesh edges whose two triangles sit in different charts (seams in the lightmap).
    pub seam_edges: u64,
    pub invalid_texels: u64,
    pub conservative_texels: u64,
    /// Charts that had to be scaled below the requested density to fit a page.
    pub downscaled_charts: u32,
    pub lightmapped_objects: u32,
}

/// The lightmap layout of one scene state.
#[derive(Clone, Debug)]
pub struct Atlas {
    pub settings: AtlasSettings,
    pub pages: Vec<AtlasPage>,
    pub charts: Vec<PlacedChart>,
    /// Texel-space UVs (page pixels) of each triangle corner, per object: for export.
    pub corner_uvs: std::collections::BTreeMap<ObjectId, Vec<[Vec2; 3]>>,
    pub stats: AtlasStats,
    /// The number the next placed chart gets in `chart_of` (charts placed after the build
    /// and freed ones keep theirs unique).
    pub next_chart: u32,
}

impl Atlas {
    /// Lays out every lightmapped object of `state`. `bvh` enables the validity test.
    pub fn build(
        state: &SceneState,
        settings: &AtlasSettings,
        bvh: Option<&SceneBvh>,
    ) -> Result<Atlas, AtlasError> {
        settings.validate()?;
        let mut charts = Vec::new();
        let mut seam_edges = 0;
        let mut downscaled = 0;
        let mut lightmapped = 0;
        for (&id, object) in state.objects.iter() {
            if !object.receives_lightmap {
                continue;
            }
            let Some(mesh) = state.meshes.get(&object.mesh) else {
                continue;
            };
            lightmapped += 1;
            let out = chart::charts_for_object(id, object, mesh, settings);
            seam_edges += out.seam_edges;
            downscaled += out.downscaled;
            charts.extend(out.charts);
        }
        let sizes: Vec<[u32; 2]> = charts.iter().map(|c| c.size).collect();
        let placements = pack_compact(&sizes, settings.page_size)?;
        let page_count = placements.iter().map(|p| p.page + 1).max().unwrap_or(0);
        // Pages are cropped to what their charts use: a small scene gets a small page
        // instead of a mostly empty 1024², and the last rows of a full page are not kept.
        let mut extents = vec![[1u32, 1u32]; page_count as usize];
        for (c, p) in charts.iter().zip(&placements) {
            let e = &mut extents[p.page as usize];
            e[0] = e[0].max(p.origin[0] + c.size[0]);
            e[1] = e[1].max(p.origin[1] + c.size[1]);
        }
        let needed: u64 = extents.iter().map(|e| e[0] as u64 * e[1] as u64).sum();
        if needed > settings.max_texels {
            return Err(AtlasError::TooManyTexels {
                needed,
                pages: page_count as usize,
                max: settings.max_texels,
                texels_per_metre: settings.texels_per_metre,
            });
        }
        let mut pages: Vec<AtlasPage> = extents
            .iter()
            .map(|&[width, height]| {
                let n = (width * height) as usize;
                AtlasPage {
                    width,
                    height,
                    texels: vec![None; n],
                    chart_of: vec![u32::MAX; n],
                    blocks: Vec::new(),
                }
            })
            .collect();
        let mut corner_uvs: std::collections::BTreeMap<ObjectId, Vec<[Vec2; 3]>> =
            std::collections::BTreeMap::new();
        let mut placed = Vec::with_capacity(charts.len());
        for (ci, (c, p)) in charts.iter().zip(&placements).enumerate() {
            let object = &state.objects[&c.object];
            let mesh = &state.meshes[&object.mesh];
            let offset = Vec2::new(p.origin[0] as f32, p.origin[1] as f32);
            raster::rasterize_chart(
                &mut pages[p.page as usize],
                ci as u32,
                c,
                offset,
                c.object,
                mesh,
            );
            let uvs = corner_uvs
                .entry(c.object)
                .or_insert_with(|| vec![[Vec2::ZERO; 3]; mesh.triangles.len()]);
            for (k, &t) in c.triangles.iter().enumerate() {
                uvs[t as usize] = c.corners[k].map(|q| q + offset);
            }
            placed.push(PlacedChart {
                object: c.object,
                triangles: c.triangles.clone(),
                page: p.page,
                origin: p.origin,
                size: c.size,
                from_asset_uvs: c.from_asset_uvs,
            });
        }
        if let Some(bvh) = bvh {
            if settings.validity_rays > 0 {
                let normals = NormalMatrices::of(state);
                for page in &mut pages {
                    mark_invalid(page, state, bvh, settings, &normals, |_| true);
                }
            }
        }
        for page in &mut pages {
            page.blocks = page.cut_blocks();
        }
        let mut atlas = Atlas {
            settings: settings.clone(),
            pages,
            next_chart: placed.len() as u32,
            charts: placed,
            corner_uvs,
            stats: AtlasStats {
                seam_edges,
                downscaled_charts: downscaled,
                lightmapped_objects: lightmapped,
                ..AtlasStats::default()
            },
        };
        atlas.count_stats();
        Ok(atlas)
    }

    /// Recounts the texel statistics from the pages and charts (seams and downscaled charts
    /// are counted where charts are made).
    pub(crate) fn count_stats(&mut self) {
        let s = &mut self.stats;
        s.pages = self.pages.len() as u32;
        s.page_size = self.settings.page_size;
        s.charts = self.charts.len() as u32;
        s.used_texels = 0;
        s.invalid_texels = 0;
        s.conservative_texels = 0;
        for page in &self.pages {
            for t in page.texels.iter().flatten() {
                s.used_texels += 1;
                s.invalid_texels += t.invalid as u64;
                s.conservative_texels += !t.centre_covered as u64;
            }
        }
        let total: f64 = self
            .pages
            .iter()
            .map(|p| p.width as f64 * p.height as f64)
            .sum();
        s.utilization = if total > 0.0 {
            s.used_texels as f64 / total
        } else {
            0.0
        };
    }

    /// Draws a page: each chart in its own colour (darker where only conservatively covered),
    /// invalid texels white, empty texels black.
    pub fn page_image(&self, page: usize) -> image::RgbImage {
        let p = &self.pages[page];
        image::RgbImage::from_fn(p.width, p.height, |x, y| {
            let i = (y * p.width + x) as usize;
            match (&p.texels[i], p.chart_of[i]) {
                (Some(t), _) if t.invalid => image::Rgb([255, 255, 255]),
                (Some(t), c) => {
                    let h = (c.wrapping_mul(2654435761) >> 8) as u8;
                    let shade = if t.centre_covered { 1.0 } else { 0.6 };
                    let col = hue(h as f32 / 255.0);
                    image::Rgb(col.map(|v| (v * shade * 230.0) as u8 + 20))
                }
                _ => image::Rgb([0, 0, 0]),
            }
        })
    }
}

/// Packs everything into one page when it fits, trying every power-of-two width up to the
/// page size and keeping the one whose page, cropped to its used rows, is smallest; scenes
/// too large for one page fill as many full-width pages as needed.
fn pack_compact(
    sizes: &[[u32; 2]],
    page_size: u32,
) -> Result<Vec<pack::Placement>, pack::PackError> {
    let area: u64 = sizes.iter().map(|s| s[0] as u64 * s[1] as u64).sum();
    let widest = sizes.iter().map(|s| s[0]).max().unwrap_or(1);
    let mut best: Option<(u64, Vec<pack::Placement>)> = None;
    if area <= page_size as u64 * page_size as u64 {
        let mut width = widest.max(16).next_power_of_two();
        while width <= page_size {
            let p = pack::pack(sizes, width, page_size)?;
            if p.iter().all(|p| p.page == 0) {
                let used = p
                    .iter()
                    .zip(sizes)
                    .map(|(p, s)| p.origin[1] + s[1])
                    .max()
                    .unwrap_or(0);
                let cost = width as u64 * used as u64;
                if best.as_ref().is_none_or(|b| cost < b.0) {
                    best = Some((cost, p));
                }
            }
            width *= 2;
        }
    }
    match best {
        Some((_, p)) => Ok(p),
        None => pack::pack(sizes, page_size, page_size),
    }
}

fn hue(h: f32) -> [f32; 3] {
    let f = |n: f32| {
        let k = (n + h * 6.0) % 6.0;
        1.0 - (k.min(4.0 - k).clamp(0.0, 1.0))
    };
    [f(5.0), f(3.0), f(1.0)]
}

/// Directions spread evenly over the hemisphere around +Z (a Fibonacci spiral).
pub fn hemisphere_directions(n: u32) -> Vec<Vec3> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - (i as f32 + 0.5) / n as f32;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f32;
            Vec3::new(r * phi.cos(), r * phi.sin(), z)
        })
        .collect()
}

/// Marks texels whose sample sees back faces in more than `backface_threshold` of its
/// hemisphere rays: the sample is inside a closed object or behind another surface, and
/// lighting it would bleed dark or light through.
fn mark_invalid(
    page: &mut AtlasPage,
    state: &SceneState,
    bvh: &SceneBvh,
    s: &AtlasSettings,
    normals: &NormalMatrices,
    chosen: impl Fn(u32) -> bool + Sync,
) {
    let dirs = hemisphere_directions(s.validity_rays);
    let threshold = (s.backface_threshold * s.validity_rays as f32).floor() as u32;
    let chart_of = &page.chart_of;
    page.texels
        .par_iter_mut()
        .zip(chart_of.par_iter())
        .for_each(|(slot, &chart)| {
            let Some(t) = slot else { return };
            if !chosen(chart) {
                return;
            }
            let Some(object) = state.objects.get(&t.object) else {
                return;
            };
            let world_p = object.transform.transform_point3(t.position);
            let Some(m) = normals.get(&t.object) else {
                return;
            };
            let n = (*m * glam::Vec3A::from(t.normal)).normalize_or_zero();
            let n = Vec3::from(n);
            if n == Vec3::ZERO {
                t.invalid = true;
                return;
            }
            t.invalid = sees_back_faces(state, bvh, normals, (world_p, n), &dirs, threshold);
        });
}

/// Whether more than `threshold` of the hemisphere rays (`dirs` around +Z, turned to the
/// normal) from a world point meet back faces: the point is inside a closed object or
/// behind another surface. The test texels are marked invalid by, and probes refused by.
pub fn sees_back_faces(
    state: &SceneState,
    bvh: &SceneBvh,
    normals: &NormalMatrices,
    (p, n): (Vec3, Vec3),
    dirs: &[Vec3],
    threshold: u32,
) -> bool {
    let origin = offset_ray_origin(p, n);
    let basis = glam::Quat::from_rotation_arc(Vec3::Z, n);
    let mut back = 0;
    for d in dirs {
        let dir = basis * *d;
        if let Some(hit) = bvh.closest_hit(&Ray::new(origin, dir, f32::INFINITY)) {
            if hit_is_back_face(state, normals, &hit, dir) {
                back += 1;
                if back > threshold {
                    return true;
                }
            }
        }
    }
    false
}

/// Whether a ray travelling along `dir` met the back of the surface it hit. The front is the
/// side the vertex normals point to (not the winding), so inconsistently wound assets still
/// work.
pub fn hit_is_back_face(
    state: &SceneState,
    normals: &NormalMatrices,
    hit: &crate::trace::Hit,
    dir: Vec3,
) -> bool {
    let Some(object) = state.objects.get(&hit.object) else {
        return false;
    };
    let Some(mesh) = state.meshes.get(&object.mesh) else {
        return false;
    };
    let [a, b, c] = mesh.triangles[hit.triangle as usize];
    let w = 1.0 - hit.u - hit.v;
    let n_obj = mesh.normals[a as usize] * w
        + mesh.normals[b as usize] * hit.u
        + mesh.normals[c as usize] * hit.v;
    let Some(m) = normals.get(&hit.object) else {
        return false;
    };
    let n = *m * glam::Vec3A::from(n_obj);
    Vec3::from(n).dot(dir) > 0.0
}

/// Object-to-world normal matrices (inverse transpose of each object's linear part),
/// computed once per atlas instead of once per texel and ray; indexed by object id.
pub struct NormalMatrices(Vec<Option<glam::Mat3A>>);

impl NormalMatrices {
    /// The normal matrix of every object in `state`.
    pub fn of(state: &SceneState) -> NormalMatrices {
        let len = state
            .objects
            .keys()
            .last()
            .map_or(0, |id| id.0 as usize + 1);
        let mut m = vec![None; len];
        for (id, o) in state.objects.iter() {
            m[id.0 as usize] = Some(o.transform.matrix3.inverse().transpose());
        }
        NormalMatrices(m)
    }

    pub fn get(&self, id: &ObjectId) -> Option<&glam::Mat3A> {
        self.0.get(id.0 as usize).and_then(Option::as_ref)
    }
}
