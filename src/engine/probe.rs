//! Lux probes: illuminance at points, from the baked virtual lights (the kernel's own
//! arithmetic and visibility, no lightmap resolution) or from the lightmap (the surface under
//! the point, its lightmap UV, a bilinear sample of the dilated page).

use super::Engine;
use crate::accumulate;
use crate::lightmap::sample_bilinear;
use crate::trace::Ray;
use glam::Vec3;

/// What a probe of the baked lights reads, taken from the engine (packing its lights, a
/// copy per probe) and evaluated on any thread: each light with the epoch it was baked
/// under, so the probe sees what the lightmap holds.
pub struct LightProbe {
    groups: Vec<(accumulate::Epoch, accumulate::kernel::PackedBatch)>,
}

impl LightProbe {
    /// Illuminance (lx per channel) at a point with a normal.
    pub fn at(&self, p: Vec3, n: Vec3) -> Vec3 {
        let n = n.normalize_or_zero();
        self.groups
            .iter()
            .map(|(epoch, packed)| {
                accumulate::kernel::point_irradiance(p, n, packed, &epoch.layout)
            })
            .sum()
    }
}

/// What a probe of the lightmap reads: the dilated page views, the atlas and the epoch whose
/// surfaces are looked up; evaluated on any thread.
pub struct LightmapProbe {
    views: Vec<Vec<[f32; 3]>>,
    atlas: std::sync::Arc<crate::atlas::Atlas>,
    epoch: accumulate::Epoch,
}

impl LightmapProbe {
    pub fn new(
        views: Vec<Vec<[f32; 3]>>,
        atlas: std::sync::Arc<crate::atlas::Atlas>,
        epoch: accumulate::Epoch,
    ) -> LightmapProbe {
        LightmapProbe {
            views,
            atlas,
            epoch,
        }
    }

    /// Illuminance at a point from the lightmap: the surface under it (along −n, then +n,
    /// within 1% of the scene size) is found, its lightmap UV interpolated from the hit's
    /// barycentrics, and the dilated view sampled bilinearly. None where no lightmapped
    /// surface is found.
    pub fn at(&self, p: Vec3, n: Vec3) -> Option<Vec3> {
        let reach = self.epoch.state.bounds().diagonal().length().max(1e-3) * 0.01;
        let n = n.normalize_or_zero();
        let hit = [-n, n].iter().find_map(|&d| {
            let origin = p + n * (reach * 1e-3);
            let ray = Ray::new(origin, d, reach);
            self.epoch.bvh.closest_hit(&ray)
        })?;
        let uvs = self.atlas.corner_uvs.get(&hit.object)?;
        let tri = uvs.get(hit.triangle as usize)?;
        let uv = tri[0] * (1.0 - hit.u - hit.v) + tri[1] * hit.u + tri[2] * hit.v;
        let page = self
            .atlas
            .charts
            .iter()
            .find(|c| c.object == hit.object && c.triangles.contains(&hit.triangle))
            .map(|c| c.page as usize)?;
        Some(sample_bilinear(
            self.views.get(page)?,
            self.atlas.pages[page].width,
            self.atlas.pages[page].height,
            uv,
        ))
    }
}

impl Engine {
    /// Illuminance (lx per channel) at points with normals, from the baked virtual lights
    /// evaluated directly with the kernel's arithmetic and visibility.
    pub fn probe_lights(&self, points: &[(Vec3, Vec3)]) -> Vec<Vec3> {
        use rayon::prelude::*;
        let probe = self.light_probe();
        points.par_iter().map(|&(p, n)| probe.at(p, n)).collect()
    }

    /// The baked lights, packed for probing elsewhere ([`LightProbe`]).
    pub fn light_probe(&self) -> LightProbe {
        LightProbe {
            groups: accumulate::pack_by_epoch(&self.baked_lights(), &self.settings.accumulate),
        }
    }

    /// Illuminance at points from the lightmap ([`LightmapProbe::at`]).
    pub fn probe_lightmap(&self, points: &[(Vec3, Vec3)]) -> Vec<Option<Vec3>> {
        let views: Vec<Vec<[f32; 3]>> = (0..self.atlas.pages.len())
            .map(|p| crate::lightmap::export::page_view(&self.lightmap, &self.atlas, p))
            .collect();
        let probe = LightmapProbe::new(
            views,
            std::sync::Arc::new(self.atlas.clone()),
            self.epoch.clone(),
        );
        points.iter().map(|&(p, n)| probe.at(p, n)).collect()
    }
}
