//! Accumulation: turning virtual lights into light on the lightmap, forwards and backwards
//! (paper Section 4.4, DESIGN.md invariants 1 and 2).
//!
//! A batch is a list of (virtual light, sign, epoch). For every valid texel of the atlas the
//! light's irradiance ([`VirtualLight::irradiance`]) at the texel's position and normal *in
//! that epoch* (the object's transform then; texels of objects absent from the epoch get
//! nothing) times its visibility (S shadow rays to points spread over the light, traced
//! through that epoch's geometry) is quantized ([`quantize`]) and added or subtracted.
//! Subtracting a light with the epoch it was added under therefore removes exactly what it
//! added, whatever happened to the scene since.
//!
//! This is the CPU backend (rayon over texel rows); it is the oracle the device kernels are
//! tested against.

use crate::atlas::{Atlas, Texel};
use crate::lightmap::{quantize, Lightmap};
use crate::paths::qmc::{concentric_disk, orthonormal_basis};
use crate::scene::{ObjectId, SceneState};
use crate::trace::{offset_ray_origin, Ray, SceneBvh};
use crate::virtual_light::VirtualLight;
use glam::{Affine3A, Mat3, Vec3};
use rayon::prelude::*;
use std::sync::Arc;

/// The geometry of one epoch as accumulation needs it: the scene state (object transforms)
/// and its ray-tracing hierarchy. Shared by every baked light added under it; dropped with
/// the last of them.
#[derive(Clone)]
pub struct Epoch {
    pub state: Arc<SceneState>,
    pub bvh: Arc<SceneBvh>,
    /// World-from-object transform and normal matrix per object id (None where absent).
    placements: Arc<Vec<Option<(Affine3A, Mat3)>>>,
}

impl Epoch {
    pub fn new(state: Arc<SceneState>, bvh: Arc<SceneBvh>) -> Epoch {
        let len = state
            .objects
            .keys()
            .last()
            .map_or(0, |id| id.0 as usize + 1);
        let mut placements = vec![None; len];
        for (id, o) in state.objects.iter() {
            let normal = Mat3::from(o.transform.matrix3).inverse().transpose();
            placements[id.0 as usize] = Some((o.transform, normal));
        }
        Epoch {
            state,
            bvh,
            placements: Arc::new(placements),
        }
    }

    /// Builds the hierarchy too.
    pub fn of_state(state: Arc<SceneState>) -> Epoch {
        let bvh = Arc::new(SceneBvh::build(&state, None));
        Epoch::new(state, bvh)
    }

    /// World position and unit normal of a texel in this epoch.
    pub fn place(&self, t: &Texel) -> Option<(Vec3, Vec3)> {
        let (m, n) = self.placements.get(t.object.0 as usize)?.as_ref()?;
        Some((
            m.transform_point3(t.position),
            (*n * t.normal).normalize_or_zero(),
        ))
    }

    pub fn has_object(&self, id: ObjectId) -> bool {
        self.placements
            .get(id.0 as usize)
            .is_some_and(|p| p.is_some())
    }

    /// Approximate memory of what this epoch holds beyond the shared meshes (bytes): the
    /// top-level hierarchy, instance records and placements.
    pub fn memory(&self) -> usize {
        std::mem::size_of_val(&self.bvh.tlas.nodes[..])
            + std::mem::size_of_val(&self.bvh.instances[..])
            + self.placements.len() * std::mem::size_of::<Option<(Affine3A, Mat3)>>()
    }
}

/// One entry of a batch.
#[derive(Clone)]
pub struct BatchEntry {
    pub light: VirtualLight,
    /// +1 adds the light, −1 subtracts it.
    pub sign: i8,
    pub epoch: Epoch,
}

/// Settings of the accumulation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AccumulateSettings {
    /// Shadow rays per texel and area light (S). 1 is the paper's one-point visibility (to
    /// the light's centre).
    pub shadow_samples: u32,
}

impl Default for AccumulateSettings {
    fn default() -> Self {
        AccumulateSettings { shadow_samples: 4 }
    }
}

/// Work done by an accumulation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AccumulateStats {
    /// Texel-light pairs evaluated (irradiance computed).
    pub evaluations: u64,
    /// Of those, the ones facing the light (that cast shadow rays).
    pub lit: u64,
    pub shadow_rays: u64,
}

/// Points on a light its shadow rays aim at, the same for every texel (stratified over the
/// light, Sobol with a fixed seed): (point, or direction towards the light for a sun).
pub fn shadow_targets(light: &VirtualLight, samples: u32) -> Vec<ShadowTarget> {
    let s = samples.max(1);
    match light {
        VirtualLight::Point { position, .. } => vec![ShadowTarget::Point(*position)],
        VirtualLight::Directional { direction, .. } => vec![ShadowTarget::Direction(-*direction)],
        VirtualLight::Disk {
            center,
            normal,
            radius,
            ..
        } => {
            if s == 1 {
                return vec![ShadowTarget::Point(*center)];
            }
            let (t, b) = orthonormal_basis(*normal);
            (0..s)
                .map(|i| {
                    let (x, y) = concentric_disk(
                        sobol_burley::sample(i, 0, 0x5eed),
                        sobol_burley::sample(i, 1, 0x5eed),
                    );
                    ShadowTarget::Point(*center + (t * x + b * y) * *radius)
                })
                .collect()
        }
        VirtualLight::Polygon { vertices, .. } => {
            let centroid = vertices.iter().sum::<Vec3>() / vertices.len() as f32;
            if s == 1 {
                return vec![ShadowTarget::Point(centroid)];
            }
            // Fan triangles of the convex polygon, picked by area.
            let tris: Vec<[Vec3; 3]> = (1..vertices.len() - 1)
                .map(|k| [vertices[0], vertices[k], vertices[k + 1]])
                .collect();
            let areas: Vec<f32> = tris
                .iter()
                .map(|t| 0.5 * (t[1] - t[0]).cross(t[2] - t[0]).length())
                .collect();
            let total: f32 = areas.iter().sum();
            (0..s)
                .map(|i| {
                    let u = sobol_burley::sample(i, 0, 0x5eed) * total;
                    let mut acc = 0.0;
                    let mut k = 0;
                    while k + 1 < tris.len() && acc + areas[k] < u {
                        acc += areas[k];
                        k += 1;
                    }
                    let p = crate::paths::qmc::triangle_point(
                        tris[k],
                        sobol_burley::sample(i, 1, 0x5eed),
                        sobol_burley::sample(i, 2, 0x5eed),
                    );
                    ShadowTarget::Point(p)
                })
                .collect()
        }
    }
}

/// Where a shadow ray goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ShadowTarget {
    Point(Vec3),
    /// Towards infinity along this direction.
    Direction(Vec3),
}

/// Fraction of shadow rays from `x` (normal `n`) that reach their targets. Rays stop 0.1%
/// short of a target point: a clustered light lies on the surface its VPLs came from, which
/// must not shadow it.
pub fn visibility(bvh: &SceneBvh, x: Vec3, n: Vec3, targets: &[ShadowTarget]) -> f32 {
    let origin = offset_ray_origin(x, n);
    let mut open = 0u32;
    for t in targets {
        let ray = match *t {
            ShadowTarget::Point(p) => Ray::new(origin, p - origin, 0.999),
            ShadowTarget::Direction(d) => Ray::new(origin, d, f32::INFINITY),
        };
        if !bvh.any_hit(&ray) {
            open += 1;
        }
    }
    open as f32 / targets.len() as f32
}

/// The fixed-point contribution of one light to one texel (zero where it is not lit).
pub fn texel_contribution(
    light: &VirtualLight,
    targets: &[ShadowTarget],
    epoch: &Epoch,
    texel: &Texel,
    scale: f32,
    stats: &mut AccumulateStats,
) -> [i64; 3] {
    stats.evaluations += 1;
    let Some((x, n)) = epoch.place(texel) else {
        return [0; 3];
    };
    let e = light.irradiance(x, n);
    if e.max_element() <= 0.0 {
        return [0; 3];
    }
    stats.lit += 1;
    stats.shadow_rays += targets.len() as u64;
    let v = visibility(&epoch.bvh, x, n, targets);
    if v == 0.0 {
        return [0; 3];
    }
    (e * v).to_array().map(|c| quantize(c, scale))
}

/// Accumulates a batch into the lightmap on the CPU (rayon over texel rows) and marks the
/// tiles it changed. The whole batch lands at once: callers see states between batches only.
pub fn accumulate(
    lightmap: &mut Lightmap,
    atlas: &Atlas,
    batch: &[BatchEntry],
    settings: &AccumulateSettings,
) -> AccumulateStats {
    let targets: Vec<Vec<ShadowTarget>> = batch
        .iter()
        .map(|b| shadow_targets(&b.light, settings.shadow_samples))
        .collect();
    let scale = lightmap.scale;
    let mut total = AccumulateStats::default();
    for (pi, page) in atlas.pages.iter().enumerate() {
        let w = page.width as usize;
        let rows: Vec<(Vec<[i64; 3]>, AccumulateStats)> = page
            .texels
            .par_chunks(w.max(1))
            .map(|row| {
                let mut stats = AccumulateStats::default();
                let delta = row
                    .iter()
                    .map(|t| {
                        let mut sum = [0i64; 3];
                        let Some(t) = t.as_ref().filter(|t| !t.invalid) else {
                            return sum;
                        };
                        for (entry, targets) in batch.iter().zip(&targets) {
                            let c = texel_contribution(
                                &entry.light,
                                targets,
                                &entry.epoch,
                                t,
                                scale,
                                &mut stats,
                            );
                            for k in 0..3 {
                                let signed = if entry.sign < 0 {
                                    c[k].wrapping_neg()
                                } else {
                                    c[k]
                                };
                                sum[k] = sum[k].wrapping_add(signed);
                            }
                        }
                        sum
                    })
                    .collect();
                (delta, stats)
            })
            .collect();
        let mut delta = Vec::with_capacity(page.texels.len());
        for (row, stats) in rows {
            delta.extend(row);
            total.evaluations += stats.evaluations;
            total.lit += stats.lit;
            total.shadow_rays += stats.shadow_rays;
        }
        lightmap.add_page_delta(pi, &delta);
    }
    total
}
