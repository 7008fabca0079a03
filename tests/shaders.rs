//! Every WGSL file in `shaders/` parses and validates with naga (the compiler wgpu uses),
//! and the GPU structs have exactly the byte sizes of the Rust records they mirror.

use kiln::accumulate::kernel::{GpuLight, GpuTexel};
use kiln::trace::gpu_layout::{GpuBvhNode, GpuInstance, GpuTriangle};
use std::path::Path;

fn module(name: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("shaders")
        .join(name);
    let source = std::fs::read_to_string(&path).unwrap();
    let module = naga::front::wgsl::parse_str(&source)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string(&source)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    (module, info)
}

#[test]
fn all_shaders_validate() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        if name.ends_with(".wgsl") {
            module(&name);
            n += 1;
        }
    }
    assert!(n >= 1);
}

/// Byte size of a named struct in a shader module.
fn struct_size(m: &naga::Module, name: &str) -> usize {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).unwrap();
    let (handle, _) = m
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("no struct {name}"));
    layouter[handle].size as usize
}

#[test]
fn accumulation_structs_match_the_rust_layout() {
    let (m, _) = module("accumulate.wgsl");
    assert_eq!(struct_size(&m, "Texel"), std::mem::size_of::<GpuTexel>());
    assert_eq!(struct_size(&m, "Light"), std::mem::size_of::<GpuLight>());
    assert_eq!(
        struct_size(&m, "BvhNode"),
        std::mem::size_of::<GpuBvhNode>()
    );
    assert_eq!(
        struct_size(&m, "Triangle"),
        std::mem::size_of::<GpuTriangle>()
    );
    assert_eq!(
        struct_size(&m, "Instance"),
        std::mem::size_of::<GpuInstance>()
    );
    assert_eq!(
        struct_size(&m, "Params"),
        std::mem::size_of::<kiln::accumulate::gpu::Params>()
    );
    assert!(m.entry_points.iter().any(|e| e.name == "accumulate"));
}
