//! Lux probes: illuminance at points, from the baked virtual lights (the kernel's own
//! arithmetic and visibility, no lightmap resolution) or from the lightmap (the surface under
//! the point, its lightmap UV, a bilinear sample of the dilated page).

use super::Engine;
use crate::accumulate;
use crate::bake::sample_bilinear;
use crate::trace::Ray;
use glam::Vec3;

impl Engine {
    /// Illuminance (lx per channel) at points with normals, from the baked virtual lights
    /// evaluated directly with the kernel's arithmetic and visibility.
    pub fn probe_lights(&self, points: &[(Vec3, Vec3)]) -> Vec<Vec3> {
        use rayon::prelude::*;
        // Each light with the epoch it was baked under: the probe sees what the lightmap holds.
        let batch = self.baked_lights();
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
