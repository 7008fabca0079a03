//! Everything the accumulation kernel (`shaders/accumulate.wgsl`) and the host share: the
//! records it reads, its uniform parameters and its constants, codes and limits. The WGSL
//! states each of them by the same name; `tests/shaders.rs` reads the shader's constants
//! through naga and checks them against these, and the structs' sizes against naga's
//! layout. The scene layout's records ([`GpuBvhNode`], [`GpuInstance`], [`GpuTriangle`]) live
//! with the ray tracing that builds them and are re-exported here.

pub use crate::trace::gpu_layout::{GpuBvhNode, GpuInstance, GpuTriangle};
use bytemuck::{Pod, Zeroable};

/// Rows (γ from 0 to π) and columns (C from 0 to 2π, the last repeating the first) of the
/// profile map.
pub const PROFILE_ROWS: usize = 257;
pub const PROFILE_COLUMNS: usize = 513;
/// Corners of the polygon a straddling disk is cut as.
pub const DISK_SIDES: usize = 32;
/// Most polygon corners after clipping to the horizon.
pub const MAX_CLIPPED: usize = 16;

/// A texel as the kernel reads it (object space).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GpuTexel {
    pub position: [f32; 3],
    pub object: u32,
    pub normal: [f32; 3],
    /// 1 for a valid texel, 0 for none or invalid.
    pub valid: u32,
}

/// Light kinds.
pub const KIND_POINT: u32 = 0;
pub const KIND_DIRECTIONAL: u32 = 1;
pub const KIND_POLYGON: u32 = 2;
pub const KIND_DISK: u32 = 3;
/// Point-light profiles.
pub const PROFILE_ISOTROPIC: u32 = 0;
pub const PROFILE_LAMBERTIAN: u32 = 1;
pub const PROFILE_SPOT: u32 = 2;
pub const PROFILE_TABLE: u32 = 3;

/// One light of a batch (112 bytes).
///
/// | kind | a | b | c | d |
/// |---|---|---|---|---|
/// | point | position, min distance | rotation quaternion | intensity (cd) | cos inner, cos outer, 1/range² (0: none) |
/// | directional | travel direction | — | illuminance (lx) | — |
/// | polygon | normal | — | radiance | — |
/// | disk | centre, radius | normal | radiance | — |
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GpuLight {
    pub kind: u32,
    /// 0 adds, 1 subtracts.
    pub subtract: u32,
    pub profile: u32,
    pub vertex_count: u32,
    pub vertex_offset: u32,
    pub target_offset: u32,
    pub target_count: u32,
    /// Offset of the profile map in the table buffer (in floats).
    pub table_offset: u32,
    pub a: [f32; 4],
    pub b: [f32; 4],
    pub c: [f32; 4],
    pub d: [f32; 4],
    /// 1: each shadow target has a cell ([`crate::accumulate::ShadowTarget::Weighted`]) and
    /// counts for its share of the irradiance; 0: every target counts the same.
    pub weighted: u32,
    /// Where the cells start (in the cell array): one header per target, (corner count,
    /// offset of its first corner from `cell_offset`) as u32 bits, then the corners.
    pub cell_offset: u32,
    /// Adaptive shadow sampling: the first `coarse_count` targets are the penumbra detector's
    /// corner rays (headers without corners), the rest cells traced only where the corner
    /// rays disagree. 0: cells only.
    pub coarse_count: u32,
    pub pad: u32,
}

/// cos and sin of 2πk/32, k = 0..31 (the straddling disk's corners; identical constants in
/// the WGSL).
// The exact values rounded to f32, digit for digit as the WGSL writes them.
#[allow(clippy::approx_constant)]
pub const DISK_CORNERS: [[f32; 2]; DISK_SIDES] = {
    // Filled by a const evaluation of the exact values rounded to f32 (see the test).
    [
        [1.0, 0.0],
        [0.980_785_3, 0.195_090_32],
        [0.923_879_5, 0.382_683_43],
        [0.831_469_6, 0.555_570_24],
        [0.707_106_8, 0.707_106_8],
        [0.555_570_24, 0.831_469_6],
        [0.382_683_43, 0.923_879_5],
        [0.195_090_32, 0.980_785_3],
        [0.0, 1.0],
        [-0.195_090_32, 0.980_785_3],
        [-0.382_683_43, 0.923_879_5],
        [-0.555_570_24, 0.831_469_6],
        [-0.707_106_8, 0.707_106_8],
        [-0.831_469_6, 0.555_570_24],
        [-0.923_879_5, 0.382_683_43],
        [-0.980_785_3, 0.195_090_32],
        [-1.0, 0.0],
        [-0.980_785_3, -0.195_090_32],
        [-0.923_879_5, -0.382_683_43],
        [-0.831_469_6, -0.555_570_24],
        [-0.707_106_8, -0.707_106_8],
        [-0.555_570_24, -0.831_469_6],
        [-0.382_683_43, -0.923_879_5],
        [-0.195_090_32, -0.980_785_3],
        [0.0, -1.0],
        [0.195_090_32, -0.980_785_3],
        [0.382_683_43, -0.923_879_5],
        [0.555_570_24, -0.831_469_6],
        [0.707_106_8, -0.707_106_8],
        [0.831_469_6, -0.555_570_24],
        [0.923_879_5, -0.382_683_43],
        [0.980_785_3, -0.195_090_32],
    ]
};
/// Radius factor giving the 32-gon the disk's area: √(2π / (32 sin(2π/32))).
pub const DISK_AREA_SCALE: f32 = 1.003_222_1;

/// Barycentric slack of the occlusion test (the WGSL's constant of the same name): 2⁻¹⁶.
/// A ray through the edge two triangles share can round outside both (Möller–Trumbore is
/// not watertight): a light shut in a box shone out along the plane through its vertical
/// edges. Occlusion only asks whether anything is hit, so each triangle counts as a hit a
/// hair (2⁻¹⁶ of its size) past its edges.
pub const EDGE_SLACK: f32 = 1.0 / 65536.0;

/// Which scene the WGSL's `ray_open` traces a shadow ray through: the epoch's whole scene,
/// or visibility first the old or the new epoch of a differential. The twin passes a
/// closure instead ([`crate::accumulate::kernel`]'s `weighted_fraction`).
pub const RAYS_WHOLE: u32 = 0;
pub const RAYS_OLD: u32 = 1;
pub const RAYS_NEW: u32 = 2;

/// Depth of the traversal stack.
pub const STACK: usize = 64;

/// How far along the segment to a shadow target its ray looks for occluders (the WGSL's
/// constant of the same name): 1 − 2⁻¹⁶. Targets on surfaces are lifted off them by the
/// ray-origin offset, so the segment may run almost to the target; a looser end (it was
/// 0.999) let rays aimed at a point a fraction of a millimetre inside a closed box's corner
/// stop short of the wall between and light the outside.
pub const SHADOW_T_MAX: f32 = 1.0 - 1.0 / 65536.0;

/// The kernel's uniform `Params`, as the host writes it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct Params {
    pub(crate) scale: f32,
    pub(crate) item_count: u32,
    pub(crate) item_offset: u32,
    pub(crate) blas_offset: u32,
    pub(crate) object_count: u32,
    pub(crate) has_tlas: u32,
    /// Always 0 (the WGSL's reassociation fence).
    pub(crate) zero: u32,
    pub(crate) box_offset: u32,
    pub(crate) box_count: u32,
    pub(crate) relit: u32,
    pub(crate) power_offset: u32,
    pub(crate) term_offset: u32,
    pub(crate) visibility_first: u32,
    pub(crate) changed_offset: u32,
    pub(crate) changed_count: u32,
    pub(crate) old_offset: u32,
    pub(crate) old_count: u32,
    pub(crate) new_offset: u32,
    pub(crate) new_count: u32,
    pub(crate) pad: u32,
}

/// `Params::term_offset` of a dispatch that records nothing.
pub const NO_RECORD: u32 = u32::MAX;

/// Words per slot in the accumulator buffer: (lo, hi) per channel, the pairs evaluated, 0.
pub const SLOT_WORDS: usize = 8;
