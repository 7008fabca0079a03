//! kiln: a headless incremental lightmap baker for diffuse global illumination, after
//! "Incrementally Baked Global Illumination" (Luksch, Wimmer, Schwärzler, I3D 2019).
//!
//! Data flows one way: edit → scene epoch → paths → clusters → updates → accumulation →
//! lightmap tiles. This crate currently holds the foundation the rest stands on:
//! - [`scene`]: meshes, objects, materials, lights, photometry, edits, epochs, glTF in and out,
//!   demo scenes;
//! - [`atlas`]: lightmap charts, packing and per-texel surface samples;
//! - [`trace`]: BVHs over meshes and object instances, CPU ray queries, the flat GPU layout.

pub mod accumulate;
pub mod atlas;
pub mod bake;
pub mod cluster;
pub mod engine;
pub mod journal;
pub mod lightmap;
pub mod paths;
pub mod reference;
pub mod scene;
pub mod server;
pub mod settings;
pub mod trace;
pub mod virtual_light;
