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

/// A compiled accumulation pipeline on an opened device.
pub struct GpuAccumulator {
    pub device: GpuDevice,
    pipeline: wgpu::ComputePipeline,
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
        Ok(GpuAccumulator { device, pipeline })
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
            for (epoch, packed) in &groups {
                let layout = &epoch.layout.layout;
                let mut nodes = layout.tlas_nodes.clone();
                let blas_offset = nodes.len() as u32;
                nodes.extend_from_slice(&layout.blas_nodes);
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
                let buffers = [
                    dev.storage("nodes", bytemuck::cast_slice(&nodes), false),
                    dev.storage("instances", bytemuck::cast_slice(&layout.instances), false),
                    dev.storage("triangles", bytemuck::cast_slice(&layout.triangles), false),
                    dev.storage("lights", bytemuck::cast_slice(&lights), false),
                    dev.storage("points", bytemuck::cast_slice(&points), false),
                    dev.storage("words", bytemuck::cast_slice(&words), false),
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
                    .chain(buffers.iter())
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
                keep.push((buffers, uniform, bind));
            }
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
