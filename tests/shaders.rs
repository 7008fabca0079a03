//! Every WGSL file in `shaders/` parses and validates with naga (the compiler wgpu uses),
//! the GPU structs have exactly the byte sizes of the Rust records they mirror, and every
//! constant the kernel states is the one `accumulate::abi` gives the host.

use kiln::accumulate::abi::{self, GpuBvhNode, GpuInstance, GpuLight, GpuTexel, GpuTriangle};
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
        std::mem::size_of::<abi::Params>()
    );
    assert!(m.entry_points.iter().any(|e| e.name == "accumulate"));
}

/// A constant's value as numbers (a scalar, or the scalars of a composite in order).
fn constant_values(m: &naga::Module, e: naga::Handle<naga::Expression>) -> Vec<f64> {
    use naga::{Expression, Literal};
    match &m.global_expressions[e] {
        Expression::Literal(l) => vec![match *l {
            Literal::U32(v) => v as f64,
            Literal::I32(v) => v as f64,
            Literal::F32(v) => v as f64,
            Literal::AbstractInt(v) => v as f64,
            Literal::AbstractFloat(v) => v,
            ref other => panic!("unexpected literal {other:?}"),
        }],
        Expression::Compose { components, .. } => components
            .iter()
            .flat_map(|c| constant_values(m, *c))
            .collect(),
        other => panic!("unexpected constant expression {other:?}"),
    }
}

#[test]
fn the_kernels_constants_are_the_hosts() {
    let (m, _) = module("accumulate.wgsl");
    let corners: Vec<f64> = abi::DISK_CORNERS
        .iter()
        .flatten()
        .map(|&v| v as f64)
        .collect();
    // f32 constants compare as f32: the WGSL writes them rounded to f32, as the Rust does.
    let f = |v: f32| vec![v as f64];
    let u = |v: u32| vec![v as f64];
    let expected: Vec<(&str, Vec<f64>)> = vec![
        ("KIND_POINT", u(abi::KIND_POINT)),
        ("KIND_DIRECTIONAL", u(abi::KIND_DIRECTIONAL)),
        ("KIND_POLYGON", u(abi::KIND_POLYGON)),
        ("KIND_DISK", u(abi::KIND_DISK)),
        ("PROFILE_ISOTROPIC", u(abi::PROFILE_ISOTROPIC)),
        ("PROFILE_LAMBERTIAN", u(abi::PROFILE_LAMBERTIAN)),
        ("PROFILE_SPOT", u(abi::PROFILE_SPOT)),
        ("PROFILE_TABLE", u(abi::PROFILE_TABLE)),
        ("SLOT_WORDS", u(abi::SLOT_WORDS as u32)),
        ("MAX_CLIPPED", u(abi::MAX_CLIPPED as u32)),
        ("NO_RECORD", u(abi::NO_RECORD)),
        ("DISK_SIDES", u(abi::DISK_SIDES as u32)),
        ("DISK_AREA_SCALE", f(abi::DISK_AREA_SCALE)),
        ("PROFILE_ROWS", u(abi::PROFILE_ROWS as u32)),
        ("PROFILE_COLUMNS", u(abi::PROFILE_COLUMNS as u32)),
        ("STACK", u(abi::STACK as u32)),
        ("SHADOW_T_MAX", f(abi::SHADOW_T_MAX)),
        ("EDGE_SLACK", f(abi::EDGE_SLACK)),
        ("RAYS_WHOLE", u(abi::RAYS_WHOLE)),
        ("RAYS_OLD", u(abi::RAYS_OLD)),
        ("RAYS_NEW", u(abi::RAYS_NEW)),
        ("DISK_CORNERS", corners),
    ];
    let mut seen = Vec::new();
    for (_, c) in m.constants.iter() {
        let name = c.name.clone().expect("named constants");
        let got = constant_values(&m, c.init);
        let want = expected
            .iter()
            .find(|(n, _)| *n == name)
            .unwrap_or_else(|| {
                panic!("the WGSL's {name} is not in accumulate::abi (add it there and here)")
            });
        assert_eq!(got.len(), want.1.len(), "{name}");
        for (g, w) in got.iter().zip(&want.1) {
            assert_eq!(
                (*g as f32).to_bits(),
                (*w as f32).to_bits(),
                "{name}: WGSL {g}, Rust {w}"
            );
        }
        seen.push(name);
    }
    for (name, _) in &expected {
        assert!(
            seen.iter().any(|s| s == name),
            "the WGSL does not state {name}"
        );
    }
}
