//! An offscreen wgpu device (no surface), and the choice between it and the CPU.

/// What opening or using the device can fail with.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// No adapter of the backends asked for (`backends` as wgpu names them).
    #[error("no {backends} adapter: {message}")]
    NoAdapter { backends: String, message: String },
    /// The adapter refused a device, or the kernel did not compile on it.
    #[error("{adapter}: {message}")]
    Device { adapter: String, message: String },
    /// A buffer could not be read back (the device was lost or the mapping failed).
    #[error("reading a buffer back: {0}")]
    Readback(String),
}

/// An opened adapter, device and queue.
pub struct GpuDevice {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
}

impl GpuDevice {
    /// Opens the best adapter of the given backends (Vulkan, GL, ...), software ones included.
    pub fn open(backends: wgpu::Backends) -> Result<GpuDevice, DeviceError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = backends;
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .map_err(|e| DeviceError::NoAdapter {
            backends: format!("{backends:?}"),
            message: e.to_string(),
        })?;
        let info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("kiln"),
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| DeviceError::Device {
            adapter: format!("{} ({:?})", info.name, info.backend),
            message: e.to_string(),
        })?;
        Ok(GpuDevice {
            device,
            queue,
            info,
        })
    }

    /// Whether the adapter is a real GPU (not a software rasterizer such as llvmpipe).
    pub fn is_hardware(&self) -> bool {
        !matches!(self.info.device_type, wgpu::DeviceType::Cpu)
    }

    /// A read-only storage buffer with `bytes` (at least 4 bytes: empty arrays are padded).
    pub fn storage(&self, label: &str, bytes: &[u8], writable: bool) -> wgpu::Buffer {
        use wgpu::util::DeviceExt;
        let padded;
        let contents = if bytes.len() < 16 {
            padded = {
                let mut v = bytes.to_vec();
                v.resize(16, 0);
                v
            };
            &padded[..]
        } else {
            bytes
        };
        let mut usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        if writable {
            usage |= wgpu::BufferUsages::COPY_SRC;
        }
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage,
            })
    }

    /// Copies a buffer back to the host (blocking).
    pub fn read(&self, buffer: &wgpu::Buffer, len: u64) -> Result<Vec<u8>, DeviceError> {
        let fail = |e: &dyn std::fmt::Display| DeviceError::Readback(e.to_string());
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: len,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, len);
        self.queue.submit([encoder.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| fail(&e))?;
        rx.recv().map_err(|e| fail(&e))?.map_err(|e| fail(&e))?;
        let data = slice.get_mapped_range().map_err(|e| fail(&e))?.to_vec();
        staging.unmap();
        Ok(data)
    }
}
