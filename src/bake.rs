//! A full bake of one scene state: atlas, particle paths, clusters balanced to the budget,
//! and every selected node's virtual lights accumulated into the lightmap; plus lux probes.
//! The update engine keeps this same state incremental across edits.

use crate::accumulate::{self, AccumulateSettings, AccumulateStats, BatchEntry, Epoch};
use crate::atlas::{Atlas, AtlasSettings};
use crate::cluster::{ClusterSettings, ClusteredLight, Clusters, NodeRef};
use crate::lightmap::{scale_for_flux, Lightmap};
use crate::paths::{PathSettings, PathStore};
use crate::scene::SceneState;
use crate::trace::{Ray, SceneBvh};
use glam::{Vec2, Vec3};
use std::sync::Arc;
use std::time::Instant;

/// Everything that decides a bake's result.
#[derive(Clone, Debug, Default)]
pub struct BakeSettings {
    pub atlas: AtlasSettings,
    pub paths: PathSettings,
    pub clusters: ClusterSettings,
    pub accumulate: AccumulateSettings,
}

/// Progress of a bake, for a progress bar: (stage, done, total).
pub type Progress<'a> = &'a mut dyn FnMut(&str, u64, u64);

/// Time spent per stage and work counters.
#[derive(Clone, Debug, Default)]
pub struct BakeReport {
    pub atlas_s: f64,
    pub paths_s: f64,
    pub clusters_s: f64,
    pub accumulate_s: f64,
    pub texels: usize,
    pub paths: u64,
    pub vpls: u64,
    pub selected_nodes: usize,
    pub virtual_lights: usize,
    pub accumulate: AccumulateStats,
}

/// A baked scene.
pub struct Bake {
    pub settings: BakeSettings,
    pub epoch: Epoch,
    pub atlas: Atlas,
    pub store: PathStore,
    pub clusters: Clusters,
    pub lightmap: Lightmap,
    /// The virtual lights in the lightmap, by the node they came from.
    pub baked: Vec<(NodeRef, Vec<ClusteredLight>)>,
    pub report: BakeReport,
}

impl Bake {
    /// Bakes `state` from scratch.
    pub fn run(
        state: Arc<SceneState>,
        settings: BakeSettings,
        backend: &accumulate::Backend,
        progress: Progress,
    ) -> Result<Bake, String> {
        let mut report = BakeReport::default();
        let t = Instant::now();
        progress("atlas", 0, 1);
        let bvh = Arc::new(SceneBvh::build(&state, None));
        let atlas = Atlas::build(&state, &settings.atlas, Some(&bvh))?;
        report.atlas_s = t.elapsed().as_secs_f64();
        report.texels = atlas
            .pages
            .iter()
            .map(|p| p.texels.iter().filter(|t| t.is_some()).count())
            .sum();
        progress("atlas", 1, 1);

        let t = Instant::now();
        progress("paths", 0, 1);
        let store = PathStore::trace(state.clone(), bvh.clone(), settings.paths);
        report.paths_s = t.elapsed().as_secs_f64();
        report.paths = store.path_count();
        progress("paths", 1, 1);

        let t = Instant::now();
        let mut clusters =
            Clusters::from_store(&store, settings.clusters).map_err(|e| e.to_string())?;
        clusters.balance(usize::MAX);
        report.vpls = clusters.octree().node(0).aggregate.count;
        let selected: Vec<NodeRef> = clusters.selected().iter().copied().collect();
        let baked: Vec<(NodeRef, Vec<ClusteredLight>)> = {
            use rayon::prelude::*;
            selected
                .par_iter()
                .map(|&n| (n, clusters.lights(n)))
                .collect()
        };
        report.clusters_s = t.elapsed().as_secs_f64();
        report.selected_nodes = selected.len();
        report.virtual_lights = baked.iter().map(|(_, l)| l.len()).sum();

        let total_flux: f64 = store
            .emitter_ids()
            .filter_map(|id| store.emitter(id))
            .map(|e| e.flux)
            .sum();
        let mut lightmap = Lightmap::new(&atlas, scale_for_flux(total_flux));
        let epoch = Epoch::new(state, bvh);
        let t = Instant::now();
        let lights: Vec<&ClusteredLight> = baked.iter().flat_map(|(_, l)| l).collect();
        let total = lights.len() as u64;
        // Batches of lights: each one atomic, progress between them.
        for (k, chunk) in lights.chunks(16).enumerate() {
            let batch: Vec<BatchEntry> = chunk
                .iter()
                .map(|l| BatchEntry {
                    light: l.light.clone(),
                    sign: 1,
                    epoch: epoch.clone(),
                })
                .collect();
            let s = backend.accumulate(&mut lightmap, &atlas, &batch, &settings.accumulate)?;
            report.accumulate.evaluations += s.evaluations;
            progress("lights", ((k + 1) * 16).min(lights.len()) as u64, total);
        }
        report.accumulate_s = t.elapsed().as_secs_f64();
        Ok(Bake {
            settings,
            epoch,
            atlas,
            store,
            clusters,
            lightmap,
            baked,
            report,
        })
    }

    /// Illuminance (lx per channel) at points with normals, from the baked virtual lights
    /// evaluated directly with the kernel's arithmetic and visibility.
    pub fn probe_lights(&self, points: &[(Vec3, Vec3)]) -> Vec<Vec3> {
        use rayon::prelude::*;
        let batch: Vec<BatchEntry> = self
            .baked
            .iter()
            .flat_map(|(_, l)| l)
            .map(|l| BatchEntry {
                light: l.light.clone(),
                sign: 1,
                epoch: self.epoch.clone(),
            })
            .collect();
        let groups = accumulate::pack_by_epoch(&batch, &self.settings.accumulate);
        points
            .par_iter()
            .map(|&(p, n)| {
                let n = n.normalize_or_zero();
                groups
                    .iter()
                    .map(|(epoch, packed)| {
                        accumulate::kernel::point_irradiance(p, n, packed, &epoch.layout)
                    })
                    .sum()
            })
            .collect()
    }

    /// Illuminance at points from the lightmap: the surface under each point (along −n,
    /// then +n, within 1% of the scene size) is found, its lightmap UV interpolated from the
    /// hit's barycentrics, and the dilated view sampled bilinearly. None where no lightmapped
    /// surface is found.
    pub fn probe_lightmap(&self, points: &[(Vec3, Vec3)]) -> Vec<Option<Vec3>> {
        let views: Vec<Vec<[f32; 3]>> = (0..self.atlas.pages.len())
            .map(|p| crate::lightmap::export::page_view(&self.lightmap, &self.atlas, p))
            .collect();
        let reach = self.epoch.state.bounds().diagonal().length().max(1e-3) * 0.01;
        points
            .iter()
            .map(|&(p, n)| {
                let n = n.normalize_or_zero();
                let hit = [-n, n].iter().find_map(|&d| {
                    let origin = p + n * (reach * 1e-3);
                    let ray = Ray::new(origin, d, reach);
                    self.epoch.bvh.closest_hit(&ray)
                })?;
                let uvs = self.atlas.corner_uvs.get(&hit.object)?;
                let tri = uvs.get(hit.triangle as usize)?;
                let uv = tri[0] * (1.0 - hit.u - hit.v) + tri[1] * hit.u + tri[2] * hit.v;
                let page = self.page_of(hit.object, hit.triangle)?;
                Some(sample_bilinear(
                    &views[page],
                    self.atlas.pages[page].width,
                    self.atlas.pages[page].height,
                    uv,
                ))
            })
            .collect()
    }

    fn page_of(&self, object: crate::scene::ObjectId, triangle: u32) -> Option<usize> {
        self.atlas
            .charts
            .iter()
            .find(|c| c.object == object && c.triangles.contains(&triangle))
            .map(|c| c.page as usize)
    }
}

/// Bilinear sample of a page view at texel-space `uv` (texel centres at +0.5).
fn sample_bilinear(view: &[[f32; 3]], w: u32, h: u32, uv: Vec2) -> Vec3 {
    let x = (uv.x - 0.5).clamp(0.0, w as f32 - 1.0);
    let y = (uv.y - 0.5).clamp(0.0, h as f32 - 1.0);
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |x: u32, y: u32| Vec3::from_array(view[(y * w + x) as usize]);
    at(x0, y0) * (1.0 - fx) * (1.0 - fy)
        + at(x1, y0) * fx * (1.0 - fy)
        + at(x0, y1) * (1.0 - fx) * fy
        + at(x1, y1) * fx * fy
}

/// Parses probe points: one `x y z nx ny nz` per line (blank lines and `#` comments
/// skipped). Errors name the line.
pub fn parse_probe_points(text: &str) -> Result<Vec<(Vec3, Vec3)>, String> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let values: Vec<f32> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<f32>()
                    .map_err(|_| format!("line {}: '{s}' is not a number", i + 1))
            })
            .collect::<Result<_, _>>()?;
        if values.len() != 6 {
            return Err(format!(
                "line {}: expected 6 numbers (x y z nx ny nz), found {}",
                i + 1,
                values.len()
            ));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(format!("line {}: non-finite value", i + 1));
        }
        let n = Vec3::new(values[3], values[4], values[5]);
        if n.length_squared() == 0.0 {
            return Err(format!("line {}: the normal is zero", i + 1));
        }
        out.push((Vec3::new(values[0], values[1], values[2]), n.normalize()));
    }
    Ok(out)
}
