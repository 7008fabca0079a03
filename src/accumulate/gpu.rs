//! The accumulation kernel on a wgpu device (`shaders/accumulate.wgsl`), bit for bit the CPU
//! twin on Vulkan/lavapipe. One submission per page carries every epoch group of a batch, so
//! a batch lands at once.

use super::device::GpuDevice;
use super::kernel::{GpuLight, PackedBatch};
use super::{pack_by_epoch, page_texels, AccumulateSettings, AccumulateStats, BatchEntry};
use crate::atlas::Atlas;
use crate::lightmap::Lightmap;
use bytemuck::{Pod, Zeroable};

/// The kernel's source.
pub const SOURCE: &str = include_str!("../../shaders/accumulate.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct Params {
    scale: f32,
    light_count: u32,
    texel_count: u32,
    blas_offset: u32,
    object_count: u32,
    has_tlas: u32,
    /// Always 0 (the WGSL's reassociation fence).
    zero: u32,
    pad: u32,
}

/// One epoch's geometry on the device: the flat BVH (top level then bottom levels),
/// instances and triangles. Kept while any handle to the epoch lives, freed after the last
/// one goes (checked at every accumulation).
struct DeviceEpoch {
    alive: std::sync::Weak<crate::scene::SceneState>,
    epoch: crate::scene::EpochId,
    nodes: wgpu::Buffer,
    instances: wgpu::Buffer,
    triangles: wgpu::Buffer,
    bytes: u64,
}

/// A compiled accumulation pipeline on an opened device.
pub struct GpuAccumulator {
    pub device: GpuDevice,
    pipeline: wgpu::ComputePipeline,
    epochs: std::sync::Mutex<std::collections::HashMap<usize, DeviceEpoch>>,
}

impl GpuAccumulator {
    /// Opens a device of the given backends and compiles the kernel (the first dispatch of
    /// a pipeline would otherwise pay the compile).
    pub fn new(backends: wgpu::Backends) -> Result<GpuAccumulator, String> {
        let device = GpuDevice::open(backends)?;
        let scope = device
            .device
            .push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("accumulate.wgsl"),
                source: wgpu::ShaderSource::Wgsl(SOURCE.into()),
            });
        let pipeline = device
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("accumulate"),
                layout: None,
                module: &module,
                entry_point: Some("accumulate"),
                compilation_options: Default::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(format!(
                "{} ({:?}): {e}",
                device.info.name, device.info.backend
            ));
        }
        Ok(GpuAccumulator {
            device,
            pipeline,
            epochs: Default::default(),
        })
    }

    /// The epochs held on the device and the bytes each occupies.
    pub fn device_epochs(&self) -> Vec<(crate::scene::EpochId, u64)> {
        let mut out: Vec<_> = self
            .epochs
            .lock()
            .unwrap()
            .values()
            .map(|e| (e.epoch, e.bytes))
            .collect();
        out.sort();
        out
    }

    /// Uploads an epoch's geometry unless it is on the device already; drops epochs no
    /// handle refers to any more.
    fn ensure_epoch(&self, epoch: &super::Epoch) {
        let mut epochs = self.epochs.lock().unwrap();
        epochs.retain(|_, e| e.alive.strong_count() > 0);
        let key = std::sync::Arc::as_ptr(&epoch.state) as usize;
        if epochs.contains_key(&key) {
            return;
        }
        let layout = &epoch.layout.layout;
        let mut nodes = layout.tlas_nodes.clone();
        nodes.extend_from_slice(&layout.blas_nodes);
        let dev = &self.device;
        let bytes = (std::mem::size_of_val(&nodes[..])
            + std::mem::size_of_val(&layout.instances[..])
            + std::mem::size_of_val(&layout.triangles[..])) as u64;
        epochs.insert(
            key,
            DeviceEpoch {
                alive: std::sync::Arc::downgrade(&epoch.state),
                epoch: epoch.state.epoch,
                nodes: dev.storage("nodes", bytemuck::cast_slice(&nodes), false),
                instances: dev.storage("instances", bytemuck::cast_slice(&layout.instances), false),
                triangles: dev.storage("triangles", bytemuck::cast_slice(&layout.triangles), false),
                bytes,
            },
        );
    }

    /// Accumulates a batch on the device and marks the tiles it changed.
    pub fn accumulate(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
    ) -> Result<AccumulateStats, String> {
        let dev = &self.device;
        let groups = pack_by_epoch(batch, settings);
        for (epoch, _) in &groups {
            self.ensure_epoch(epoch);
        }
        let mut stats = AccumulateStats::default();
        for page in 0..atlas.pages.len() {
            let texels = page_texels(atlas, page);
            let count = texels.len() as u32;
            if count == 0 {
                continue;
            }
            stats.evaluations +=
                texels.iter().filter(|t| t.valid == 1).count() as u64 * batch.len() as u64;
            let old: Vec<u32> = lightmap.pages[page]
                .sums
                .iter()
                .flat_map(|s| s.iter().flat_map(|&v| [v as u32, (v >> 32) as u32]))
                .collect();
            let texel_buf = dev.storage("texels", bytemuck::cast_slice(&texels), false);
            let acc = dev.storage("accumulators", bytemuck::cast_slice(&old), true);
            let mut encoder = dev.device.create_command_encoder(&Default::default());
            let mut keep = Vec::new();
            let device_epochs = self.epochs.lock().unwrap();
            for (epoch, packed) in &groups {
                let layout = &epoch.layout.layout;
                let blas_offset = layout.tlas_nodes.len() as u32;
                let geometry = &device_epochs[&(std::sync::Arc::as_ptr(&epoch.state) as usize)];
                let object_count = epoch.layout.object_instance.len() as u32;
                let (lights, points, words) = relocate(packed, &epoch.layout.object_instance);
                let params = Params {
                    scale: lightmap.scale,
                    light_count: lights.len() as u32,
                    texel_count: count,
                    blas_offset,
                    object_count,
                    has_tlas: (!layout.tlas_nodes.is_empty()) as u32,
                    zero: 0,
                    pad: 0,
                };
                let batch_buffers = [
                    dev.storage("lights", bytemuck::cast_slice(&lights), false),
                    dev.storage("points", bytemuck::cast_slice(&points), false),
                    dev.storage("words", bytemuck::cast_slice(&words), false),
                ];
                let buffers = [
                    &geometry.nodes,
                    &geometry.instances,
                    &geometry.triangles,
                    &batch_buffers[0],
                    &batch_buffers[1],
                    &batch_buffers[2],
                ];
                let uniform = {
                    use wgpu::util::DeviceExt;
                    dev.device
                        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                            label: Some("params"),
                            contents: bytemuck::bytes_of(&params),
                            usage: wgpu::BufferUsages::UNIFORM,
                        })
                };
                let entries: Vec<wgpu::BindGroupEntry> = std::iter::once(&texel_buf)
                    .chain(buffers)
                    .chain([&acc, &uniform])
                    .enumerate()
                    .map(|(i, b)| wgpu::BindGroupEntry {
                        binding: i as u32,
                        resource: b.as_entire_binding(),
                    })
                    .collect();
                let bind = dev.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("accumulate"),
                    layout: &self.pipeline.get_bind_group_layout(0),
                    entries: &entries,
                });
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&self.pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    let workgroups = count.div_ceil(64);
                    pass.dispatch_workgroups(workgroups.min(65535), workgroups.div_ceil(65535), 1);
                }
                keep.push((batch_buffers, uniform, bind));
            }
            drop(device_epochs);
            dev.queue.submit([encoder.finish()]);
            let bytes = dev.read(&acc, (old.len() * 4) as u64)?;
            let new: &[u32] = bytemuck::cast_slice(&bytes);
            let delta: Vec<[i64; 3]> = new
                .chunks_exact(6)
                .zip(&lightmap.pages[page].sums)
                .map(|(w, s)| {
                    let v = |k: usize| (w[2 * k] as u64 | (w[2 * k + 1] as u64) << 32) as i64;
                    [0, 1, 2].map(|k| v(k).wrapping_sub(s[k]))
                })
                .collect();
            drop(keep);
            lightmap.add_page_delta(page, &delta);
        }
        Ok(stats)
    }
}

/// The batch's arrays laid out as the kernel binds them: polygon corners then shadow targets
/// in one point array, the object → instance table then the profile maps in one word array,
/// with every light's offsets moved accordingly.
fn relocate(p: &PackedBatch, object_instance: &[u32]) -> (Vec<GpuLight>, Vec<[f32; 4]>, Vec<u32>) {
    let target_base = p.vertices.len() as u32;
    let table_base = object_instance.len() as u32;
    let lights = p
        .lights
        .iter()
        .map(|l| GpuLight {
            target_offset: l.target_offset + target_base,
            table_offset: l.table_offset + table_base,
            ..*l
        })
        .collect();
    let mut points = p.vertices.clone();
    points.extend_from_slice(&p.targets);
    let mut words = object_instance.to_vec();
    words.extend(p.tables.iter().map(|f| f.to_bits()));
    (lights, points, words)
}
