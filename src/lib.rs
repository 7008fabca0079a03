//! kiln: a headless incremental lightmap baker for diffuse global illumination, after
//! "Incrementally Baked Global Illumination" (Luksch, Wimmer, Schwärzler, I3D 2019).
//!
//! Data flows one way: edit → scene epoch → paths → clusters → updates → accumulation →
//! lightmap tiles → subscribers. The modules, in that order:
//! - [`scene`]: meshes, objects, materials, lights and their photometry, edits and the
//!   epochs they make, glTF in and out, the demo scenes;
//! - [`atlas`]: lightmap charts, packing and per-texel surface samples; [`trace`]: BVHs over
//!   meshes and object instances, CPU ray queries, the flat GPU layout (both serve every
//!   later stage);
//! - [`paths`]: the particle paths, their VPLs and their validation after an edit;
//! - [`virtual_light`]: the lights the clusters stand for and their one irradiance
//!   specification; [`cluster`]: the VPL octree, the direct trees and the selected cut;
//! - [`engine`]: the incremental loop that turns changes into whole, ordered updates;
//! - [`accumulate`]: those updates on the lightmap, exactly, on the CPU or the device;
//! - [`lightmap`]: the fixed-point lightmap, its tiles, exports and transition measures;
//! - [`server`]: the bake server with its websocket protocol; [`journal`]: the edit log it
//!   keeps (in a directory or in NATS) and `kiln replay` reads; [`sharding`]: a bake shared
//!   by worker processes following that log in NATS;
//! - around them: [`settings`] (what decides a bake's result), [`bake`] (a bake from scratch
//!   as an engine run to convergence) and [`reference`] (the independent Monte Carlo judge
//!   the tests and benchmarks compare against).

pub mod scene;

pub mod atlas;
pub mod trace;

pub mod paths;

pub mod cluster;
pub mod virtual_light;

pub mod engine;

pub mod accumulate;

pub mod lightmap;

pub mod journal;
pub mod server;
pub mod sharding;

pub mod bake;
pub mod reference;
pub mod settings;
