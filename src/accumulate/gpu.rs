//! The accumulation kernel on a wgpu device (`shaders/accumulate.wgsl`), bit for bit the CPU
//! twin on Vulkan/lavapipe. The host decides which (block, light) pairs are evaluated, as
//! for the twin ([`cull`], [`super::differential_lists`]); only the texels with work travel,
//! with zeroed accumulators, and only their sums come back. One submission per page carries
//! every pass of an accumulation, so it lands at once.
//!
//! One concept: the device side of the accumulation kernel (buffers, packing, dispatches,
//! read-back), which mirrors the CPU path in `accumulate` step for step.

use super::abi::{Params, NO_RECORD, SLOT_WORDS};
use super::device::{DeviceError, GpuDevice};
use super::kernel::{self, GpuLight, PackedBatch};
use super::{
    contribution, cull, pack_groups, shadow_targets, AccumulateSettings, AccumulateStats,
    BatchEntry, ChangedGeometry, DifferentialStats, Epoch, ShadowTarget,
};
use crate::atlas::Atlas;
use crate::lightmap::Lightmap;
use crate::virtual_light::VirtualLight;

/// The kernel's source.
pub const SOURCE: &str = include_str!("../../shaders/accumulate.wgsl");

/// Lights packed under one epoch, and per page and block which of them the block's texels
/// evaluate (the host's culling decision, the CPU twin's): one dispatch per page.
struct Pass<'a> {
    epoch: &'a Epoch,
    packed: &'a PackedBatch,
    /// Non-empty: light i re-powers one of the same shape whose packed power was
    /// `old_power[i]`, old and new quantized from one evaluation.
    old_power: &'a [[f32; 4]],
    /// Non-empty: a pair is evaluated only where one of its shadow rays meets one of these
    /// boxes (a differential on texels whose object did not change).
    boxes: &'a [[f32; 6]],
    /// [page][block]: indices into `packed.lights`.
    lists: Vec<Vec<Vec<u32>>>,
    /// Per packed light, whether to record its terms ([`contribution`]); empty: none.
    record: Vec<bool>,
    /// A differential pass, visibility first, under the new epoch (with `boxes`).
    changed: Option<&'a ChangedOnDevice>,
}

/// What a visibility-first differential pass needs of the changed objects: their flags (by
/// object id), the old epoch's changed instances as nine points each (top-level leaf min and
/// max, world_from_object and object_from_world rows, bottom-level root in the new epoch's
/// layout), and the new epoch's as (instance, leaf) pairs.
struct ChangedOnDevice {
    flags: Vec<u32>,
    old: Vec<[f32; 4]>,
    new: Vec<u32>,
}

impl ChangedOnDevice {
    /// None where an old changed instance's mesh has no bottom level in the new epoch (a
    /// removed object's own mesh): the device then takes the two-pass differential.
    fn of(old: &Epoch, new: &Epoch, changed: &[bool]) -> Option<ChangedOnDevice> {
        let roots: std::collections::HashMap<_, u32> = new
            .layout
            .layout
            .instances
            .iter()
            .filter_map(|i| {
                let o = new
                    .state
                    .objects
                    .get(&crate::scene::ObjectId(i.object_id))?;
                Some((o.mesh, i.blas_root))
            })
            .collect();
        let mut points = Vec::new();
        for (k, leaf) in old.layout.instances_of(changed) {
            let inst = &old.layout.layout.instances[k as usize];
            let mesh = old
                .state
                .objects
                .get(&crate::scene::ObjectId(inst.object_id))?
                .mesh;
            let root = *roots.get(&mesh)?;
            let node = &old.layout.layout.tlas_nodes[leaf as usize];
            points.push([node.min[0], node.min[1], node.min[2], 0.0]);
            points.push([node.max[0], node.max[1], node.max[2], 0.0]);
            points.extend_from_slice(&inst.world_from_object);
            points.extend_from_slice(&inst.object_from_world);
            points.push([f32::from_bits(root), 0.0, 0.0, 0.0]);
        }
        Some(ChangedOnDevice {
            flags: changed.iter().map(|&c| c as u32).collect(),
            old: points,
            new: new
                .layout
                .instances_of(changed)
                .into_iter()
                .flat_map(|(k, leaf)| [k, leaf])
                .collect(),
        })
    }
}

impl<'a> Pass<'a> {
    /// A pass over the lights no occluder hides from each block, those nothing can hide
    /// marked ([`cull::BatchCull::reaching_marked`], as the CPU twin culls); counts the
    /// culled pairs and the unoccluded ones.
    fn reaching(
        atlas: &Atlas,
        epoch: &'a Epoch,
        packed: &'a PackedBatch,
        settings: &AccumulateSettings,
        culled: &mut u64,
        unoccluded: &mut u64,
    ) -> Pass<'a> {
        let none = cull::Occluders::default();
        let occluders = if settings.culling {
            epoch.occluders()
        } else {
            &none
        };
        let cull = cull::BatchCull::new(occluders, packed, settings.culling);
        let lists = atlas
            .pages
            .iter()
            .map(|page| {
                page.blocks
                    .iter()
                    .map(|block| {
                        let mut list = Vec::new();
                        if let Some(place) = epoch.block_place(block) {
                            let mut skipped = 0;
                            let free = cull.reaching_marked(&place, &mut list, &mut skipped);
                            *culled += skipped * block.texels.len() as u64;
                            *unoccluded += free * block.texels.len() as u64;
                        }
                        list
                    })
                    .collect()
            })
            .collect();
        Pass {
            epoch,
            packed,
            old_power: &[],
            boxes: &[],
            lists,
            record: Vec::new(),
            changed: None,
        }
    }

    fn records(&self) -> bool {
        self.record.iter().any(|&r| r)
    }
}

/// One epoch's geometry on the device: the flat BVH (top level then bottom levels),
/// instances and triangles. Kept while any handle to the epoch lives, freed after the last
/// one goes (checked at every accumulation). Epochs whose layouts share their triangles
/// (the same meshes) share the triangle buffer.
struct DeviceEpoch {
    alive: std::sync::Weak<crate::scene::SceneState>,
    epoch: crate::scene::EpochId,
    nodes: wgpu::Buffer,
    instances: wgpu::Buffer,
    triangles: std::sync::Arc<SharedTriangles>,
    bytes: u64,
}

/// A triangle buffer on the device and the host array it holds (by address, while alive).
struct SharedTriangles {
    host: std::sync::Weak<Vec<crate::trace::gpu_layout::GpuTriangle>>,
    buffer: wgpu::Buffer,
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
    pub fn new(backends: wgpu::Backends) -> Result<GpuAccumulator, DeviceError> {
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
            return Err(DeviceError::Device {
                adapter: format!("{} ({:?})", device.info.name, device.info.backend),
                message: e.to_string(),
            });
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
    fn ensure_epoch(&self, epoch: &Epoch) {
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
        let shared = epochs
            .values()
            .find(|e| {
                e.triangles
                    .host
                    .upgrade()
                    .is_some_and(|t| std::sync::Arc::ptr_eq(&t, &layout.triangles))
            })
            .map(|e| e.triangles.clone());
        let triangles = shared.unwrap_or_else(|| {
            std::sync::Arc::new(SharedTriangles {
                host: std::sync::Arc::downgrade(&layout.triangles),
                buffer: dev.storage(
                    "triangles",
                    bytemuck::cast_slice(&layout.triangles[..]),
                    false,
                ),
            })
        });
        epochs.insert(
            key,
            DeviceEpoch {
                alive: std::sync::Arc::downgrade(&epoch.state),
                epoch: epoch.state.epoch,
                nodes: dev.storage("nodes", bytemuck::cast_slice(&nodes), false),
                instances: dev.storage("instances", bytemuck::cast_slice(&layout.instances), false),
                triangles,
                bytes,
            },
        );
    }

    /// Accumulates a batch on the device and marks the tiles it changed: per block only the
    /// lights culling leaves it ([`cull`], the CPU twin's decision), so work and traffic
    /// follow the pairs evaluated.
    pub fn accumulate(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
    ) -> Result<AccumulateStats, DeviceError> {
        Ok(self
            .accumulate_recording(lightmap, atlas, batch, settings, &[])?
            .0)
    }

    /// [`GpuAccumulator::accumulate`], recording the terms ([`contribution`]) of the
    /// entries `record` marks, as [`super::accumulate_recording`] does: for each batch entry
    /// its (page, terms), empty where not recorded.
    pub fn accumulate_recording(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), DeviceError> {
        let groups = pack_groups(batch, settings);
        let (mut culled, mut unoccluded) = (0, 0);
        let passes: Vec<Pass> = groups
            .iter()
            .map(|(epoch, idx, packed)| {
                let mut pass =
                    Pass::reaching(atlas, epoch, packed, settings, &mut culled, &mut unoccluded);
                pass.record = idx
                    .iter()
                    .map(|&i| record.get(i).copied().unwrap_or(false))
                    .collect();
                pass
            })
            .collect();
        let (mut stats, by_pass) = self.run(lightmap, atlas, &passes)?;
        stats.culled = culled;
        stats.unoccluded = unoccluded;
        let mut recorded = vec![Vec::new(); batch.len()];
        for ((_, idx, _), found) in groups.iter().zip(by_pass) {
            for (&i, f) in idx.iter().zip(found) {
                recorded[i] = f.terms;
            }
        }
        Ok((stats, recorded))
    }

    /// Re-powers lights under one epoch ([`super::accumulate_relit`]'s bits): each pair is
    /// (the light as baked, a light of the same shape with another power), geometry and
    /// visibility evaluated once for both. Records the terms of the new lights `record`
    /// marks: per pair its (page, terms).
    pub fn accumulate_relit(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        pairs: &[(VirtualLight, VirtualLight)],
        epoch: &Epoch,
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), DeviceError> {
        if pairs.is_empty() {
            return Ok((AccumulateStats::default(), Vec::new()));
        }
        let targets: Vec<Vec<ShadowTarget>> = pairs
            .iter()
            .map(|(_, l)| shadow_targets(l, settings))
            .collect();
        let entries: Vec<(&VirtualLight, bool, &[ShadowTarget])> = pairs
            .iter()
            .zip(&targets)
            .map(|((_, l), t)| (l, false, &t[..]))
            .collect();
        let packed = kernel::pack(&entries);
        let old_power: Vec<[f32; 4]> = pairs.iter().map(|(o, _)| kernel::packed_power(o)).collect();
        let (mut culled, mut unoccluded) = (0, 0);
        let mut pass = Pass::reaching(
            atlas,
            epoch,
            &packed,
            settings,
            &mut culled,
            &mut unoccluded,
        );
        pass.old_power = &old_power;
        pass.record = (0..pairs.len())
            .map(|i| record.get(i).copied().unwrap_or(false))
            .collect();
        let (mut stats, mut found) = self.run(lightmap, atlas, &[pass])?;
        stats.culled = culled;
        stats.unoccluded = unoccluded;
        Ok((
            stats,
            found.remove(0).into_iter().map(|f| f.terms).collect(),
        ))
    }

    /// Moves lights baked under `old` to `new` ([`super::accumulate_differential`]'s bits):
    /// a block on a changed object is added in the new epoch with the lights culling leaves
    /// it, and subtracted in the old (recorded lights from their records); any other block
    /// only with the lights [`super::differential_lists`] keeps, visibility first, under the
    /// new epoch. Returns what it found of each light with a prior record, as the twin does.
    /// Where the new epoch lacks an old changed instance's mesh, those blocks are subtracted
    /// and added where a shadow ray meets a changed box (the same bits, more work).
    ///
    /// With `off_moved`, the changed objects' texels are left out (`super::differential`).
    #[allow(clippy::too_many_arguments)] // the twin's arguments and the device
    pub fn accumulate_differential(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        lights: &[VirtualLight],
        priors: &[Option<&contribution::Contribution>],
        old: &Epoch,
        new: &Epoch,
        settings: &AccumulateSettings,
        off_moved: bool,
    ) -> Result<(DifferentialStats, Vec<contribution::Revisit>), DeviceError> {
        let targets: Vec<Vec<ShadowTarget>> =
            lights.iter().map(|l| shadow_targets(l, settings)).collect();
        let pack_signed = |subtract: bool| {
            let entries: Vec<(&VirtualLight, bool, &[ShadowTarget])> = lights
                .iter()
                .zip(&targets)
                .map(|(l, t)| (l, subtract, &t[..]))
                .collect();
            kernel::pack(&entries)
        };
        let (adding, subtracting) = (pack_signed(false), pack_signed(true));
        let none = cull::Occluders::default();
        let (occ_old, occ_new) = if settings.culling {
            (old.occluders(), new.occluders())
        } else {
            (&none, &none)
        };
        let cull_old = cull::BatchCull::new(occ_old, &adding, settings.culling);
        let cull_new = cull::BatchCull::new(occ_new, &adding, settings.culling);
        let changed = ChangedGeometry::between(old, new);
        let marks: Vec<bool> = (0..lights.len())
            .map(|l| priors.get(l).is_some_and(|p| p.is_some()))
            .collect();
        let mut moved_new = Vec::new();
        let mut moved_old = Vec::new();
        let mut still = Vec::new();
        let mut full_evaluations = 0;
        for page in &atlas.pages {
            let (mut on_new, mut on_old) = (Vec::new(), Vec::new());
            for block in &page.blocks {
                full_evaluations += 2 * block.texels.len() as u64 * lights.len() as u64;
                let (mut n, mut o) = (Vec::new(), Vec::new());
                if changed.object_changed(block.object) && !off_moved {
                    if let Some(place) = new.block_place(block) {
                        cull_new.reaching(&place, &mut n, &mut 0);
                    }
                    if let Some(place) = old.block_place(block) {
                        cull_old.reaching(&place, &mut o, &mut 0);
                        o.retain(|&l| !marks[l as usize]);
                    }
                }
                on_new.push(n);
                on_old.push(o);
            }
            moved_new.push(on_new);
            moved_old.push(on_old);
            still.push(super::differential_lists(
                &page.blocks,
                old,
                new,
                &cull_old,
                &cull_new,
                &changed,
            ));
        }
        let on_device = ChangedOnDevice::of(old, new, &changed.changed);
        let pass = |epoch, packed, boxes, lists, record: Vec<bool>| Pass {
            epoch,
            packed,
            old_power: &[],
            boxes,
            lists,
            record,
            changed: None,
        };
        let mut passes = vec![
            pass(new, &adding, &[][..], moved_new, marks.clone()),
            pass(old, &subtracting, &[][..], moved_old, Vec::new()),
        ];
        match &on_device {
            Some(c) => {
                let mut p = pass(new, &adding, &changed.boxes[..], still, marks);
                p.changed = Some(c);
                passes.push(p);
            }
            None => {
                passes.push(pass(new, &adding, &changed.boxes[..], still.clone(), marks));
                passes.push(pass(
                    old,
                    &subtracting,
                    &changed.boxes[..],
                    still,
                    Vec::new(),
                ));
            }
        }
        let (done, mut found) = self.run(lightmap, atlas, &passes)?;
        let moved = super::MovedTexels::of(atlas, &changed);
        for page in (0..atlas.pages.len()).filter(|&p| !off_moved && moved.on_page(p as u32)) {
            let mut delta = vec![[0i64; 3]; atlas.pages[page].texels.len()];
            super::subtract_recorded_on_moved(
                &mut delta,
                page,
                &moved,
                &adding,
                priors,
                lightmap.scale,
            );
            lightmap.add_page_delta(page, &delta);
        }
        // What the new epoch's passes found of each recorded light: on the changed objects'
        // texels, and on the others it evaluated again.
        let on_others = std::mem::take(&mut found[2]);
        let revisits = std::mem::take(&mut found[0])
            .into_iter()
            .zip(on_others)
            .map(|(mut moved, others)| {
                moved.absorb(others);
                moved
            })
            .collect();
        Ok((
            DifferentialStats {
                full_evaluations,
                done,
            },
            revisits,
        ))
    }

    /// Runs passes page by page: the page's texels that any pass gives work (its slots) go
    /// to the device with zeroed accumulators, each pass dispatches one invocation per
    /// (slot, light list) item, and the slots' sums come back and are added to the
    /// lightmap, all passes of a page in one submission. Evaluations are the kernel's count.
    /// Returns, per pass and packed light, the terms recorded ([`Pass::record`]); a pass
    /// whose record would overflow a device buffer on some page records nothing (a record
    /// must be whole).
    fn run(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        passes: &[Pass],
    ) -> Result<(AccumulateStats, Vec<Vec<contribution::Revisit>>), DeviceError> {
        let dev = &self.device;
        for pass in passes {
            self.ensure_epoch(pass.epoch);
        }
        let limits = dev.device.limits();
        let buffer_limit = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size)
            .min(MAX_RECORD_BUFFER);
        let recording = {
            let mut fits: Vec<bool> = passes.iter().map(Pass::records).collect();
            for (page, p) in atlas.pages.iter().enumerate() {
                let mut bytes = (p.texels.len() * SLOT_WORDS * 4) as u64;
                for (pass, f) in passes.iter().zip(&fits) {
                    if *f {
                        bytes += 8 * pass_pairs(pass, &p.blocks, page);
                    }
                }
                if bytes > buffer_limit {
                    fits.iter_mut().for_each(|f| *f = false);
                }
            }
            fits
        };
        let mut recorded: Vec<Vec<contribution::Revisit>> = passes
            .iter()
            .map(|p| vec![contribution::Revisit::default(); p.packed.lights.len()])
            .collect();
        let mut stats = AccumulateStats::default();
        for page in 0..atlas.pages.len() {
            let page_texels = &atlas.pages[page].texels;
            let blocks = &atlas.pages[page].blocks;
            let mut slot_of = vec![u32::MAX; page_texels.len()];
            let mut slots: Vec<u32> = Vec::new();
            // Per pass its items (slot, list offset, list length, first pair) and lists.
            let work: Vec<(Vec<[u32; 4]>, Vec<u32>)> = passes
                .iter()
                .map(|pass| {
                    let (mut items, mut list_words) = (Vec::new(), Vec::new());
                    let mut pairs = 0u32;
                    for (block, list) in blocks.iter().zip(&pass.lists[page]) {
                        if list.is_empty() {
                            continue;
                        }
                        let offset = list_words.len() as u32;
                        list_words.extend_from_slice(list);
                        for &t in &block.texels {
                            let slot = &mut slot_of[t as usize];
                            if *slot == u32::MAX {
                                *slot = slots.len() as u32;
                                slots.push(t);
                            }
                            items.push([*slot, offset, list.len() as u32, pairs]);
                            pairs += list.len() as u32;
                        }
                    }
                    (items, list_words)
                })
                .collect();
            if slots.is_empty() {
                continue;
            }
            // Each recording pass's factors follow the slots' sums.
            let mut acc_words = slots.len() * SLOT_WORDS;
            let term_region: Vec<(u32, usize)> = work
                .iter()
                .zip(&recording)
                .map(|((items, _), &r)| {
                    let pairs = items.last().map_or(0, |i| (i[3] + i[2]) as usize);
                    if r && pairs > 0 {
                        let at = acc_words;
                        acc_words += 2 * pairs;
                        (at as u32, pairs)
                    } else {
                        (NO_RECORD, 0)
                    }
                })
                .collect();
            let texels: Vec<kernel::GpuTexel> = slots
                .iter()
                .map(|&t| kernel::GpuTexel::of(page_texels[t as usize].as_ref()))
                .collect();
            let texel_buf = dev.storage("texels", bytemuck::cast_slice(&texels), false);
            let zeros = vec![0u32; acc_words];
            let acc = dev.storage("accumulators", bytemuck::cast_slice(&zeros), true);
            let mut encoder = dev.device.create_command_encoder(&Default::default());
            let mut keep = Vec::new();
            let device_epochs = self.epochs.lock().unwrap();
            for (pass_index, (pass, (items, list_words))) in passes.iter().zip(&work).enumerate() {
                if items.is_empty() {
                    continue;
                }
                let layout = &pass.epoch.layout.layout;
                let geometry =
                    &device_epochs[&(std::sync::Arc::as_ptr(&pass.epoch.state) as usize)];
                let object_instance = &pass.epoch.layout.object_instance;
                let packed = relocate(pass, object_instance, items, list_words);
                let (term_offset, _) = term_region[pass_index];
                let params = Params {
                    scale: lightmap.scale,
                    item_count: items.len() as u32,
                    item_offset: packed.item_offset,
                    blas_offset: layout.tlas_nodes.len() as u32,
                    object_count: object_instance.len() as u32,
                    has_tlas: (!layout.tlas_nodes.is_empty()) as u32,
                    zero: 0,
                    box_offset: packed.box_offset,
                    box_count: pass.boxes.len() as u32,
                    relit: (!pass.old_power.is_empty()) as u32,
                    power_offset: packed.power_offset,
                    term_offset,
                    visibility_first: pass.changed.is_some() as u32,
                    changed_offset: packed.changed_offset,
                    changed_count: pass.changed.map_or(0, |c| c.flags.len() as u32),
                    old_offset: packed.old_offset,
                    old_count: pass.changed.map_or(0, |c| c.old.len() as u32 / 9),
                    new_offset: packed.new_offset,
                    new_count: pass.changed.map_or(0, |c| c.new.len() as u32 / 2),
                    pad: 0,
                };
                let batch_buffers = [
                    dev.storage("lights", bytemuck::cast_slice(&packed.lights), false),
                    dev.storage("points", bytemuck::cast_slice(&packed.points), false),
                    dev.storage("words", bytemuck::cast_slice(&packed.words), false),
                ];
                let buffers = [
                    &geometry.nodes,
                    &geometry.instances,
                    &geometry.triangles.buffer,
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
                    let workgroups = (items.len() as u32).div_ceil(64);
                    pass.dispatch_workgroups(workgroups.min(65535), workgroups.div_ceil(65535), 1);
                }
                keep.push((batch_buffers, uniform, bind));
            }
            drop(device_epochs);
            dev.queue.submit([encoder.finish()]);
            let bytes = dev.read(&acc, (acc_words * 4) as u64)?;
            drop(keep);
            let words: &[u32] = bytemuck::cast_slice(&bytes);
            let mut delta = vec![[0i64; 3]; page_texels.len()];
            let sums = &words[..slots.len() * SLOT_WORDS];
            for ((w, &t), texel) in sums.chunks_exact(SLOT_WORDS).zip(&slots).zip(&texels) {
                let v = |k: usize| (w[2 * k] as u64 | (w[2 * k + 1] as u64) << 32) as i64;
                delta[t as usize] = [v(0), v(1), v(2)];
                if w[6] > 0 {
                    stats.count(crate::scene::ObjectId(texel.object), w[6] as u64);
                }
            }
            lightmap.add_page_delta(page, &delta);
            for (((pass, (items, list_words)), &(at, pairs)), out) in passes
                .iter()
                .zip(&work)
                .zip(&term_region)
                .zip(&mut recorded)
            {
                if at == NO_RECORD {
                    continue;
                }
                let factors = &words[at as usize..at as usize + 2 * pairs];
                let mut terms = Vec::new();
                for &[slot, offset, count, first] in items {
                    let texel = slots[slot as usize];
                    for j in 0..count {
                        let light =
                            (list_words[(offset + j) as usize] & !cull::UNOCCLUDED) as usize;
                        if !pass.record[light] {
                            continue;
                        }
                        let k = 2 * (first + j) as usize;
                        if factors[k + 1] == 0 {
                            // Not evaluated (no shadow ray met a changed box) or unlit.
                            continue;
                        }
                        if !pass.boxes.is_empty() {
                            out[light].evaluated(page as u32, texel);
                        }
                        let (g, f) = (f32::from_bits(factors[k]), f32::from_bits(factors[k + 1]));
                        // (g, f) where the pair lit the texel (f > 0, else the mark f = −1),
                        // recorded where g > 0 as the twin does.
                        if g > 0.0 && f > 0.0 {
                            terms.push((light, contribution::Term { texel, g, f }));
                        }
                    }
                }
                for (light, term) in terms {
                    let pages = &mut out[light].terms;
                    match pages.last_mut() {
                        Some((p, v)) if *p == page as u32 => v.push(term),
                        _ => pages.push((page as u32, vec![term])),
                    }
                }
            }
        }
        Ok((stats, recorded))
    }
}

/// The most bytes a page's accumulators and recorded factors take on the device.
const MAX_RECORD_BUFFER: u64 = 256 << 20;

/// The (texel, light) pairs a pass lists on a page.
fn pass_pairs(pass: &Pass, blocks: &[crate::atlas::TexelBlock], page: usize) -> u64 {
    blocks
        .iter()
        .zip(&pass.lists[page])
        .map(|(b, l)| (b.texels.len() * l.len()) as u64)
        .sum()
}

/// A pass's arrays as the kernel binds them.
struct Relocated {
    lights: Vec<GpuLight>,
    /// Polygon corners, shadow targets, cells, changed boxes (min, max), old powers.
    points: Vec<[f32; 4]>,
    /// The object → instance table, profile maps, work items, light lists.
    words: Vec<u32>,
    item_offset: u32,
    box_offset: u32,
    power_offset: u32,
    changed_offset: u32,
    old_offset: u32,
    new_offset: u32,
}

/// Lays a pass out as the kernel binds it, with every light's and item's offsets moved to
/// where their arrays land.
fn relocate(
    pass: &Pass,
    object_instance: &[u32],
    items: &[[u32; 4]],
    list_words: &[u32],
) -> Relocated {
    let p = pass.packed;
    let target_base = p.vertices.len() as u32;
    let cell_base = target_base + p.targets.len() as u32;
    let table_base = object_instance.len() as u32;
    let lights = p
        .lights
        .iter()
        .map(|l| GpuLight {
            target_offset: l.target_offset + target_base,
            cell_offset: l.cell_offset + cell_base,
            table_offset: l.table_offset + table_base,
            ..*l
        })
        .collect();
    let mut points = p.vertices.clone();
    points.extend_from_slice(&p.targets);
    points.extend_from_slice(&p.cells);
    let box_offset = points.len() as u32;
    for b in pass.boxes {
        points.push([b[0], b[1], b[2], 0.0]);
        points.push([b[3], b[4], b[5], 0.0]);
    }
    let power_offset = points.len() as u32;
    points.extend_from_slice(pass.old_power);
    let old_offset = points.len() as u32;
    if let Some(c) = pass.changed {
        points.extend_from_slice(&c.old);
    }
    let mut words = object_instance.to_vec();
    words.extend(p.tables.iter().map(|f| f.to_bits()));
    let item_offset = words.len() as u32;
    let list_base = item_offset + 4 * items.len() as u32;
    words.extend(
        items
            .iter()
            .flat_map(|&[slot, offset, count, first]| [slot, offset + list_base, count, first]),
    );
    words.extend_from_slice(list_words);
    let changed_offset = words.len() as u32;
    let new_offset = changed_offset + pass.changed.map_or(0, |c| c.flags.len() as u32);
    if let Some(c) = pass.changed {
        words.extend_from_slice(&c.flags);
        words.extend_from_slice(&c.new);
    }
    Relocated {
        lights,
        points,
        words,
        item_offset,
        box_offset,
        power_offset,
        changed_offset,
        old_offset,
        new_offset,
    }
}
