//! The backend a batch runs on: the CPU twin or the wgpu kernel, chosen by `--device`.

use super::*;

/// Why no backend could be had.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BackendError {
    /// `--device gpu` and no adapter, hardware or software, opened (each one's reason).
    #[error("--device gpu: no usable adapter ({0})")]
    NoAdapter(String),
    #[error("--device: '{0}' is not one of auto, cpu, gpu")]
    UnknownDevice(String),
}

/// Where accumulation runs. A clone shares the device (an engine built on an uploaded
/// scene takes the server's).
#[derive(Clone)]
pub enum Backend {
    /// The kernel's CPU twin on rayon threads.
    Cpu,
    /// The kernel on a wgpu device.
    Gpu(std::sync::Arc<gpu::GpuAccumulator>),
}

impl Backend {
    /// Picks a backend for `--device auto|gpu|cpu` and says why. `auto` takes a hardware GPU
    /// when there is one; on a software adapter (llvmpipe) the CPU twin is faster (see
    /// docs/benchmarks.md), so it stays on the CPU. `gpu` takes any adapter, Vulkan first,
    /// then GL.
    pub fn choose(device: &str) -> Result<(Backend, String), BackendError> {
        let cpu_note = || format!("CPU (rayon, {} threads)", rayon::current_num_threads());
        match device {
            "cpu" => Ok((Backend::Cpu, format!("{}: asked for", cpu_note()))),
            "gpu" => {
                let mut errors = Vec::new();
                for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL] {
                    match gpu::GpuAccumulator::new(backends) {
                        Ok(g) => {
                            let why = format!(
                                "GPU {} ({:?}, {:?}): asked for",
                                g.device.info.name, g.device.info.backend, g.device.info.device_type
                            );
                            return Ok((Backend::Gpu(std::sync::Arc::new(g)), why));
                        }
                        Err(e) => errors.push(e.to_string()),
                    }
                }
                Err(BackendError::NoAdapter(errors.join("; ")))
            }
            "auto" => match gpu::GpuAccumulator::new(wgpu::Backends::VULKAN) {
                Ok(g) if g.device.is_hardware() => {
                    let why = format!(
                        "GPU {} ({:?}): a hardware adapter",
                        g.device.info.name, g.device.info.backend
                    );
                    Ok((Backend::Gpu(std::sync::Arc::new(g)), why))
                }
                Ok(g) => Ok((
                    Backend::Cpu,
                    format!(
                        "{}: the only adapter is the software rasterizer {}, slower than the CPU twin",
                        cpu_note(),
                        g.device.info.name
                    ),
                )),
                Err(e) => Ok((Backend::Cpu, format!("{}: no GPU adapter ({e})", cpu_note()))),
            },
            other => Err(BackendError::UnknownDevice(other.to_string())),
        }
    }

    /// Accumulates a batch with this backend.
    pub fn accumulate(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
    ) -> Result<AccumulateStats, DeviceError> {
        match self {
            Backend::Cpu => Ok(accumulate(lightmap, atlas, batch, settings)),
            Backend::Gpu(g) => g.accumulate(lightmap, atlas, batch, settings),
        }
    }

    /// Accumulates a batch, recording the terms of the entries `record` marks
    /// ([`accumulate_recording`]).
    pub fn accumulate_recording(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        batch: &[BatchEntry],
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), DeviceError> {
        match self {
            Backend::Cpu => Ok(accumulate_recording(
                lightmap, atlas, batch, settings, record,
            )),
            Backend::Gpu(g) => g.accumulate_recording(lightmap, atlas, batch, settings, record),
        }
    }

    /// Re-powers lights under one epoch ([`accumulate_relit`]), recording the terms of the
    /// new lights `record` marks.
    pub fn accumulate_relit(
        &self,
        lightmap: &mut Lightmap,
        atlas: &Atlas,
        pairs: &[(VirtualLight, VirtualLight)],
        epoch: &Epoch,
        settings: &AccumulateSettings,
        record: &[bool],
    ) -> Result<(AccumulateStats, Vec<contribution::PageTerms>), DeviceError> {
        match self {
            Backend::Cpu => Ok(accumulate_relit(
                lightmap, atlas, pairs, epoch, settings, record,
            )),
            Backend::Gpu(g) => g.accumulate_relit(lightmap, atlas, pairs, epoch, settings, record),
        }
    }

    /// Moves lights from one epoch to another by differential re-evaluation
    /// ([`accumulate_differential`]), with what it found of the lights with `priors`; with
    /// `off_moved`, on every texel but the changed objects' ([`differential`]).
    #[allow(clippy::too_many_arguments)] // the twin's arguments and the backend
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
        match self {
            Backend::Cpu => Ok(differential(
                lightmap, atlas, lights, priors, old, new, settings, off_moved,
            )),
            Backend::Gpu(g) => g.accumulate_differential(
                lightmap, atlas, lights, priors, old, new, settings, off_moved,
            ),
        }
    }
}
