//! Lux probes: illuminance at points, from the baked virtual lights (the kernel's own
//! arithmetic and visibility, no lightmap resolution) or from the lightmap (the surface under
//! the point, its lightmap UV, a bilinear sample of the dilated page).
//!
//! A reading ([`LightProbe::read`], [`LightmapProbe::read`]) first checks where the point
//! is ([`Placement`]): a point inside geometry (its hemisphere rays meet back faces, the
//! test that marks lightmap texels invalid) or on the back of a surface gets no value but
//! the reason, not a number read through a wall or dilated from outside a box.

use super::Engine;
use crate::accumulate;
use crate::atlas::{hemisphere_directions, hit_is_back_face, sees_back_faces, NormalMatrices};
use crate::lightmap::sample_bilinear;
use crate::trace::Ray;
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Why a probe point gets no reading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbeRefusal {
    /// Its hemisphere rays meet back faces: inside a closed object or under one (a point on
    /// the floor beneath a box).
    InsideGeometry,
    /// The surface it lies on faces away from its normal: its back.
    BackOfSurface,
    /// `lightmap`: no lightmapped surface under the point.
    NoSurface,
}

impl ProbeRefusal {
    pub fn as_str(self) -> &'static str {
        match self {
            ProbeRefusal::InsideGeometry => "inside_geometry",
            ProbeRefusal::BackOfSurface => "back_of_surface",
            ProbeRefusal::NoSurface => "no_surface",
        }
    }
}

/// Where probe points lie, in one epoch's geometry.
pub struct Placement {
    epoch: accumulate::Epoch,
    normals: NormalMatrices,
    dirs: Vec<Vec3>,
    threshold: u32,
}

impl Placement {
    /// With the atlas's validity test (its rays and back-face threshold).
    pub fn new(epoch: accumulate::Epoch, atlas: &crate::atlas::AtlasSettings) -> Placement {
        Placement {
            normals: NormalMatrices::of(&epoch.state),
            dirs: hemisphere_directions(atlas.validity_rays.max(1)),
            threshold: (atlas.backface_threshold * atlas.validity_rays.max(1) as f32).floor()
                as u32,
            epoch,
        }
    }

    /// How far under a point its surface is looked for: 1% of the scene's size.
    fn reach(&self) -> f32 {
        self.epoch.state.bounds().diagonal().length().max(1e-3) * 0.01
    }

    /// Why the point (with its unit normal) cannot be read, if it cannot.
    pub fn check(&self, p: Vec3, n: Vec3) -> Option<ProbeRefusal> {
        if n == Vec3::ZERO {
            return Some(ProbeRefusal::BackOfSurface);
        }
        let (state, bvh) = (&self.epoch.state, &self.epoch.bvh);
        // Enclosed first: a point on the floor under a box also sits on the box's bottom
        // face from behind, but it is inside the box.
        if sees_back_faces(
            state,
            bvh,
            &self.normals,
            (p, n),
            &self.dirs,
            self.threshold,
        ) {
            return Some(ProbeRefusal::InsideGeometry);
        }
        // The surface right under the point, met from its back.
        let reach = self.reach();
        let under = Ray::new(p + n * (reach * 1e-3), -n, reach);
        let hit = bvh.closest_hit(&under)?;
        hit_is_back_face(state, &self.normals, &hit, -n).then_some(ProbeRefusal::BackOfSurface)
    }
}

/// How finely a probe of the baked lights samples shadows: a calculation point is read to
/// a stated tolerance, since probes are few and accuracy is cheap there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeSettings {
    /// A reading is refined (S × 4 each time, from the bake's S) until two successive
    /// readings differ by at most this share of the last (luminance); ≥ 1 reads at the
    /// bake's own S, exactly what the lightmap holds.
    pub tolerance: f32,
    /// The most shadow samples a reading refines to.
    pub max_samples: u32,
}

impl Default for ProbeSettings {
    fn default() -> Self {
        // From tests/penumbra.rs: at S = 256 the exact penumbra's worst probe is 0.07%, at
        // S = 64 0.25%; a 0.2% step between them stops there.
        ProbeSettings {
            tolerance: 0.002,
            max_samples: 256,
        }
    }
}

/// The baked lights packed for one shadow-sample count.
type Packed = Vec<(accumulate::Epoch, accumulate::kernel::PackedBatch)>;

/// What a probe of the baked lights reads, taken from the engine and evaluated on any
/// thread: each light with the epoch it was baked under, so the probe sees what the
/// lightmap holds, with shadows refined to the probe tolerance ([`ProbeSettings`]).
pub struct LightProbe {
    /// The baked lights (a copy per probe), packed at each count of shadow samples when a
    /// reading first needs it.
    lights: Vec<accumulate::BatchEntry>,
    accumulate: accumulate::AccumulateSettings,
    /// S of each refinement, the bake's first.
    samples: Vec<u32>,
    levels: Vec<std::sync::OnceLock<Packed>>,
    tolerance: f32,
    /// Where points lie in the current epoch.
    placement: Placement,
}

impl LightProbe {
    /// The illuminance at a point, or why the point cannot be read ([`Placement`]).
    pub fn read(&self, p: Vec3, n: Vec3) -> Result<Vec3, ProbeRefusal> {
        let n = n.normalize_or_zero();
        match self.placement.check(p, n) {
            Some(why) => Err(why),
            None => Ok(self.at(p, n)),
        }
    }

    /// Illuminance (lx per channel) at a point with a normal, refined to the tolerance.
    pub fn at(&self, p: Vec3, n: Vec3) -> Vec3 {
        let n = n.normalize_or_zero();
        let mut last = self.at_level(0, p, n);
        for level in 1..self.levels.len() {
            let next = self.at_level(level, p, n);
            let (a, b) = (luminance(last), luminance(next));
            last = next;
            if (b - a).abs() <= self.tolerance * b.abs() {
                break;
            }
        }
        last
    }

    /// The shadow samples of each refinement a reading may take, the bake's first.
    pub fn samples(&self) -> &[u32] {
        &self.samples
    }

    /// Illuminance at a point at one refinement's shadow samples.
    pub fn at_level(&self, level: usize, p: Vec3, n: Vec3) -> Vec3 {
        let packed = self.levels[level].get_or_init(|| {
            // The bake's own reading first; refinements trace every cell, so an occluder
            // thinner than the penumbra detector's spacing is caught.
            let settings = accumulate::AccumulateSettings {
                shadow_samples: self.samples[level],
                penumbra_detector: self.accumulate.penumbra_detector && level == 0,
                ..self.accumulate
            };
            accumulate::pack_by_epoch(&self.lights, &settings)
        });
        packed
            .iter()
            .map(|(epoch, packed)| {
                accumulate::kernel::point_irradiance(p, n, packed, &epoch.layout)
            })
            .sum()
    }
}

fn luminance(e: Vec3) -> f32 {
    e.dot(crate::scene::LUMINANCE_WEIGHTS)
}

/// What a probe of the lightmap reads: the dilated page views, the atlas and the epoch whose
/// surfaces are looked up; evaluated on any thread.
pub struct LightmapProbe {
    views: Vec<Vec<[f32; 3]>>,
    atlas: std::sync::Arc<crate::atlas::Atlas>,
    epoch: accumulate::Epoch,
    placement: Placement,
}

impl LightmapProbe {
    pub fn new(
        views: Vec<Vec<[f32; 3]>>,
        atlas: std::sync::Arc<crate::atlas::Atlas>,
        epoch: accumulate::Epoch,
    ) -> LightmapProbe {
        let placement = Placement::new(epoch.clone(), &atlas.settings);
        LightmapProbe {
            views,
            atlas,
            epoch,
            placement,
        }
    }

    /// The illuminance the lightmap holds at a point, or why it holds none there.
    pub fn read(&self, p: Vec3, n: Vec3) -> Result<Vec3, ProbeRefusal> {
        let n = n.normalize_or_zero();
        if let Some(why) = self.placement.check(p, n) {
            return Err(why);
        }
        self.at(p, n).ok_or(ProbeRefusal::NoSurface)
    }

    /// Illuminance at a point from the lightmap: the surface under it (along −n, then +n,
    /// within 1% of the scene size) is found, its lightmap UV interpolated from the hit's
    /// barycentrics, and the dilated view sampled bilinearly. None where no lightmapped
    /// surface is found.
    pub fn at(&self, p: Vec3, n: Vec3) -> Option<Vec3> {
        let reach = self.placement.reach();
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

    /// The baked lights, for probing elsewhere ([`LightProbe`]).
    pub fn light_probe(&self) -> LightProbe {
        let accumulate = self.settings.accumulate;
        let probes = self.settings.probes;
        let mut samples = vec![accumulate.shadow_samples];
        if probes.tolerance < 1.0 {
            while let Some(&s) = samples.last() {
                let next = s.saturating_mul(4).min(probes.max_samples);
                if next <= s {
                    break;
                }
                samples.push(next);
            }
        }
        LightProbe {
            lights: self.baked_lights(),
            accumulate,
            levels: samples.iter().map(|_| std::sync::OnceLock::new()).collect(),
            samples,
            tolerance: probes.tolerance,
            placement: Placement::new(self.epoch.clone(), &self.settings.atlas),
        }
    }

    /// Readings at points with normals, from the baked lights or from the lightmap, each
    /// refused with its reason where the point is inside geometry, on the back of a
    /// surface, or (the lightmap) on no lightmapped surface.
    pub fn read_probes(
        &self,
        points: &[(Vec3, Vec3)],
        from_lightmap: bool,
    ) -> Vec<Result<Vec3, ProbeRefusal>> {
        use rayon::prelude::*;
        if from_lightmap {
            let probe = self.lightmap_probe();
            points.par_iter().map(|&(p, n)| probe.read(p, n)).collect()
        } else {
            let probe = self.light_probe();
            points.par_iter().map(|&(p, n)| probe.read(p, n)).collect()
        }
    }

    fn lightmap_probe(&self) -> LightmapProbe {
        let views: Vec<Vec<[f32; 3]>> = (0..self.atlas.pages.len())
            .map(|p| crate::lightmap::export::page_view(&self.lightmap, &self.atlas, p))
            .collect();
        LightmapProbe::new(
            views,
            std::sync::Arc::new(self.atlas.clone()),
            self.epoch.clone(),
        )
    }

    /// Illuminance at points from the lightmap ([`LightmapProbe::at`]).
    pub fn probe_lightmap(&self, points: &[(Vec3, Vec3)]) -> Vec<Option<Vec3>> {
        let probe = self.lightmap_probe();
        points.iter().map(|&(p, n)| probe.at(p, n)).collect()
    }
}
