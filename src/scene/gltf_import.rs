//! glTF 2.0 / GLB import with the `gltf` crate: the default scene's node hierarchy flattened to
//! world transforms, indexed triangles (strips and fans converted), TEXCOORD_1 kept as
//! lightmap UVs, materials (albedo = baseColorFactor × mean of baseColorTexture, emission =
//! emissiveFactor × KHR_materials_emissive_strength × mean of emissiveTexture, in nits),
//! KHR_lights_punctual, EXT_lights_ies, and area lights from node extras.
//!
//! Node extras understood (JSON on a node's `extras`):
//! - `"kiln_area_light": {"shape": "rectangle", "width": W, "height": H, "lumens": F, "color": [r,g,b]}`
//!   with shapes `rectangle` (width, height), `disk` (radius), `polygon` (`vertices`: `[[x, y], ...]`
//!   in the node's XY plane) and `sphere` (radius); give `lumens` or `candela` (peak). Flat
//!   shapes emit Lambertian towards the node's −Z; a sphere emits isotropically and may have
//!   a `range` (m), windowed as KHR_lights_punctual's.
//! - `"kiln_light_range": R` the range (m) of the node's EXT_lights_ies light.
//!
//! KHR_lights_punctual `range` is honoured with the spec's recommended window: intensity ×
//! clamp(1 − (d/range)⁴, 0, 1), zero from the range on.
//! - `"kiln_lightmap": false` excludes the node's mesh from the lightmap (it still casts
//!   shadows and reflects light).
//!
//! Broken content never panics: it is a [`ImportError`] naming the part, or, where the rest
//! of the file is still usable (points and lines, unknown primitives), a warning.
//!
//! One concept, long because glTF is: nodes, meshes, materials, KHR_lights_punctual,
//! EXT_lights_ies, emissive strength and area lights in extras, each refused or warned
//! about with what is wrong.

use super::light::{Aperture, EmissionProfile, Intensity, Light};
use super::photometry::PhotometricTable;
use super::{
    BaseColorTexture, LightId, Material, MaterialId, Mesh, MeshId, Object, ObjectId, Scene,
    SceneState, Transform,
};
use glam::{Affine3A, Mat4, Vec2, Vec3};
use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Component, Path};
use std::sync::Arc;

/// Most triangles one file may bring (over all meshes, before instancing).
pub const MAX_TRIANGLES: usize = 20_000_000;
/// Most vertices one primitive may have.
pub const MAX_PRIMITIVE_VERTICES: usize = 16_000_000;

/// Why a glTF file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("not a valid glTF file: {0}")]
    Gltf(String),
    #[error("{0}")]
    Content(String),
}

/// A loaded scene with the warnings about content that was skipped.
pub struct Imported {
    pub scene: Scene,
    pub warnings: Vec<String>,
}

/// Loads a `.gltf` or `.glb` file; external buffers and images resolve next to it.
pub fn load_path(path: &Path) -> Result<Imported, ImportError> {
    let bytes = std::fs::read(path).map_err(|source| ImportError::Io {
        path: path.display().to_string(),
        source,
    })?;
    load_slice(&bytes, path.parent())
}

/// The GLB header's length against the bytes there are: the gltf crate subtracts before it
/// compares, so a header whose length is below its own size would overflow (a debug build
/// panics on an upload of 12 bytes of anything after `glTF`).
fn check_glb_header(bytes: &[u8]) -> Result<(), ImportError> {
    let word = |i: usize| {
        bytes
            .get(i..i + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let (Some(version), Some(length)) = (word(4), word(8)) else {
        return Err(ImportError::Gltf(format!(
            "a GLB of {} bytes is shorter than its 12-byte header",
            bytes.len()
        )));
    };
    if version != 2 {
        return Err(ImportError::Gltf(format!("GLB version {version}, not 2")));
    }
    // Header, then at least one chunk header (length and type).
    if length < 20 || length > bytes.len() {
        return Err(ImportError::Gltf(format!(
            "the GLB header says {length} bytes; the file has {} (at least 20 are needed)",
            bytes.len()
        )));
    }
    let chunk = word(12).unwrap_or(0);
    if chunk > length - 20 {
        return Err(ImportError::Gltf(format!(
            "the GLB's JSON chunk says {chunk} bytes; the file has room for {}",
            length - 20
        )));
    }
    Ok(())
}

/// Loads glTF or GLB bytes. `base` is where relative URIs resolve (None: only embedded data).
pub fn load_slice(bytes: &[u8], base: Option<&Path>) -> Result<Imported, ImportError> {
    let gerr = |e: gltf::Error| ImportError::Gltf(e.to_string());
    let (json_bytes, blob): (Vec<u8>, Option<Vec<u8>>) = if bytes.starts_with(b"glTF") {
        check_glb_header(bytes)?;
        // Its chunk parsing subtracts unchecked too: a panic there is malformed content.
        let glb = std::panic::catch_unwind(|| gltf::binary::Glb::from_slice(bytes))
            .map_err(|_| ImportError::Gltf("malformed GLB chunks".into()))?
            .map_err(gerr)?;
        (glb.json.into_owned(), glb.bin.map(|b| b.into_owned()))
    } else {
        (bytes.to_vec(), None)
    };
    let mut root: gltf::json::Root = gltf::json::deserialize::from_slice(&json_bytes)
        .map_err(|e| ImportError::Gltf(format!("JSON: {e}")))?;
    // The gltf crate refuses files that *require* extensions it does not know; EXT_lights_ies
    // is read here from the raw JSON, so take it off the required list before validation.
    root.extensions_required.retain(|e| e != "EXT_lights_ies");
    check_primitive_accessors(&root)?;
    // gltf-json's validation indexes some arrays unchecked; a malformed file must be an
    // error, not a crash, so a panic inside it is caught and reported as invalid content.
    let validated = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        gltf::Document::from_json(root)
    }))
    .map_err(|_| ImportError::Gltf("validation failed on malformed content".into()))?;
    let document = validated.map_err(|e| ImportError::Gltf(format!("validation: {e:?}")))?;
    check_uris(&document)?;
    let buffers = gltf::import_buffers(&document, base, blob).map_err(gerr)?;
    // Each image on its own: one kiln cannot decode (the lit GLB's Radiance lightmaps) does
    // not take the others with it.
    let mut undecoded = Vec::new();
    let images: Vec<Option<gltf::image::Data>> = document
        .images()
        .map(|image| {
            gltf::image::Data::from_source(image.source(), base, &buffers)
                .map_err(|e| undecoded.push(format!("{} ({e})", image.index())))
                .ok()
        })
        .collect();
    let mut importer = Importer {
        document: &document,
        buffers: &buffers,
        images: &images,
        base,
        warnings: Vec::new(),
        state: SceneState::empty(),
        mesh_map: BTreeMap::new(),
        material_map: BTreeMap::new(),
        default_material: None,
        triangle_total: 0,
        ies_cache: BTreeMap::new(),
    };
    if !undecoded.is_empty() {
        importer.warnings.push(format!(
            "images {} could not be decoded: materials using them are baked without them",
            undecoded.join(", ")
        ));
    }
    // Backstop: content checks run before every read, but a panic in the gltf crate on a
    // case they miss must still become an error for the caller, not a crash.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| importer.run()))
        .map_err(|_| ImportError::Gltf("the glTF reader failed on malformed content".into()))??;
    let warnings = importer.warnings;
    Ok(Imported {
        scene: Scene::from_state(importer.state),
        warnings,
    })
}

/// Primitive attribute and index accessors must exist (gltf-json's validator would index
/// past the accessor list for a bad POSITION reference).
fn check_primitive_accessors(root: &gltf::json::Root) -> Result<(), ImportError> {
    let n = root.accessors.len();
    for (mi, mesh) in root.meshes.iter().enumerate() {
        for (pi, prim) in mesh.primitives.iter().enumerate() {
            let bad = prim
                .attributes
                .values()
                .map(|a| a.value())
                .chain(prim.indices.map(|i| i.value()))
                .find(|&i| i >= n);
            if let Some(i) = bad {
                return Err(ImportError::Gltf(format!(
                    "mesh {mi} primitive {pi} refers to accessor {i}, but the file has {n}"
                )));
            }
        }
    }
    Ok(())
}

/// External URIs must stay beside the file: no absolute paths, no `..`.
fn check_uris(doc: &gltf::Document) -> Result<(), ImportError> {
    let check = |uri: &str, what: &str| -> Result<(), ImportError> {
        if uri.starts_with("data:") {
            return Ok(());
        }
        let p = Path::new(uri);
        if p.is_absolute()
            || uri.contains("://")
            || p.components()
                .any(|c| matches!(c, Component::ParentDir | Component::Prefix(_)))
        {
            return Err(ImportError::Content(format!("{what} URI '{uri}' leaves the asset's folder; only relative paths below it are allowed")));
        }
        Ok(())
    };
    for b in doc.buffers() {
        if let gltf::buffer::Source::Uri(u) = b.source() {
            check(u, &format!("buffer {}", b.index()))?;
        }
    }
    for i in doc.images() {
        if let gltf::image::Source::Uri { uri, .. } = i.source() {
            check(uri, &format!("image {}", i.index()))?;
        }
    }
    Ok(())
}

struct Importer<'a> {
    document: &'a gltf::Document,
    buffers: &'a [gltf::buffer::Data],
    images: &'a [Option<gltf::image::Data>],
    base: Option<&'a Path>,
    warnings: Vec<String>,
    state: SceneState,
    mesh_map: BTreeMap<usize, Option<MeshId>>,
    material_map: BTreeMap<usize, MaterialId>,
    default_material: Option<MaterialId>,
    triangle_total: usize,
    ies_cache: BTreeMap<usize, Option<Arc<PhotometricTable>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AreaLightExtras {
    shape: String,
    width: Option<f32>,
    height: Option<f32>,
    radius: Option<f32>,
    vertices: Option<Vec<[f32; 2]>>,
    lumens: Option<f32>,
    candela: Option<f32>,
    color: Option<[f32; 3]>,
    /// A sphere's KHR_lights_punctual-style range (m).
    range: Option<f32>,
}

#[derive(Deserialize)]
struct NodeExtras {
    kiln_area_light: Option<AreaLightExtras>,
    kiln_lightmap: Option<bool>,
    /// The range (m) of the node's EXT_lights_ies light, which that extension cannot say.
    kiln_light_range: Option<f32>,
}

impl Importer<'_> {
    fn run(&mut self) -> Result<(), ImportError> {
        let scene = self
            .document
            .default_scene()
            .or_else(|| self.document.scenes().next());
        let roots: Vec<gltf::Node> = match scene {
            Some(s) => s.nodes().collect(),
            None => {
                // No scene: every node that is nobody's child is a root.
                let children: std::collections::HashSet<usize> = self
                    .document
                    .nodes()
                    .flat_map(|n| n.children().map(|c| c.index()).collect::<Vec<_>>())
                    .collect();
                self.document
                    .nodes()
                    .filter(|n| !children.contains(&n.index()))
                    .collect()
            }
        };
        for node in roots {
            self.visit(&node, Mat4::IDENTITY, 0)?;
        }
        Ok(())
    }

    fn visit(&mut self, node: &gltf::Node, parent: Mat4, depth: usize) -> Result<(), ImportError> {
        if depth > 256 {
            return Err(ImportError::Content(format!(
                "node {} is nested deeper than 256 levels (a cycle?)",
                node.index()
            )));
        }
        let local = Mat4::from_cols_array_2d(&node.transform().matrix());
        let world = parent * local;
        if !world.is_finite() {
            self.warnings.push(format!(
                "node {}: non-finite transform, skipped with its children",
                node.index()
            ));
            return Ok(());
        }
        let extras: Option<NodeExtras> =
            node.extras()
                .as_ref()
                .and_then(|raw| match serde_json::from_str(raw.get()) {
                    Ok(e) => Some(e),
                    Err(e) => {
                        self.warnings.push(format!(
                            "node {}: extras not understood ({e})",
                            node.index()
                        ));
                        None
                    }
                });
        if let Some(mesh) = node.mesh() {
            let receives = extras
                .as_ref()
                .and_then(|e| e.kiln_lightmap)
                .unwrap_or(true);
            self.add_object(node, &mesh, world, parent == Mat4::IDENTITY, receives)?;
        }
        if let Some(light) = node.light() {
            self.add_punctual_light(node, &light, world);
        }
        if let Some(ext) = node.extension_value("EXT_lights_ies") {
            let range = extras.as_ref().and_then(|e| e.kiln_light_range);
            self.add_ies_light(node, ext, world, range);
        }
        if let Some(area) = extras.and_then(|e| e.kiln_area_light) {
            self.add_area_light(node, area, world);
        }
        for child in node.children() {
            self.visit(&child, world, depth + 1)?;
        }
        Ok(())
    }

    fn node_name(node: &gltf::Node) -> String {
        node.name()
            .map_or_else(|| format!("node{}", node.index()), str::to_string)
    }

    fn add_object(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        world: Mat4,
        parent_is_identity: bool,
        receives: bool,
    ) -> Result<(), ImportError> {
        let Some(mesh_id) = self.mesh(mesh)? else {
            return Ok(());
        };
        let materials: Vec<MaterialId> = mesh
            .primitives()
            .filter(|p| primitive_is_triangles(p) && p.get(&gltf::Semantic::Positions).is_some())
            .map(|p| self.material(p.material()))
            .collect();
        // A node at the root given as TRS keeps it exactly (a GLB kiln exported, for one);
        // anything else is the world matrix decomposed.
        let placement = match node.transform() {
            gltf::scene::Transform::Decomposed {
                translation,
                rotation,
                scale,
            } if parent_is_identity => Transform {
                translation,
                rotation,
                scale,
            },
            _ => Transform::from_affine(&Affine3A::from_mat4(world)),
        };
        let id = ObjectId(self.state.objects.len() as u32);
        Arc::make_mut(&mut self.state.objects).insert(
            id,
            Arc::new(Object::placed(
                Self::node_name(node),
                mesh_id,
                placement,
                materials,
                receives,
            )),
        );
        Ok(())
    }

    /// Converts a glTF mesh (all its triangle primitives, one material slot each) once.
    fn mesh(&mut self, mesh: &gltf::Mesh) -> Result<Option<MeshId>, ImportError> {
        if let Some(id) = self.mesh_map.get(&mesh.index()) {
            return Ok(*id);
        }
        let mesh_name = mesh
            .name()
            .map_or_else(|| format!("mesh{}", mesh.index()), str::to_string);
        let mut positions = Vec::new();
        let mut normals = Vec::new();
        let mut uv1: Vec<Vec2> = Vec::new();
        let mut all_have_uv1 = true;
        let mut uv0: Vec<Vec2> = Vec::new();
        let mut any_lacks_uv0 = false;
        let mut all_have_normals = true;
        let mut triangles = Vec::new();
        let mut slots = Vec::new();
        let mut slot = 0u16;
        for prim in mesh.primitives() {
            let what = format!("mesh '{mesh_name}' primitive {}", prim.index());
            if !primitive_is_triangles(&prim) {
                self.warnings.push(format!(
                    "{what}: mode {:?} is not triangles, skipped",
                    prim.mode()
                ));
                continue;
            }
            let Some(pos_acc) = prim.get(&gltf::Semantic::Positions) else {
                self.warnings
                    .push(format!("{what}: no POSITION attribute, skipped"));
                continue;
            };
            self.check_accessor(&pos_acc, &what)?;
            check_layout(
                &pos_acc,
                "POSITION",
                &[DataType::F32],
                Dimensions::Vec3,
                &what,
            )?;
            if pos_acc.count() > MAX_PRIMITIVE_VERTICES {
                return Err(ImportError::Content(format!(
                    "{what}: {} vertices exceed the limit of {MAX_PRIMITIVE_VERTICES}",
                    pos_acc.count()
                )));
            }
            for sem in [
                gltf::Semantic::Normals,
                gltf::Semantic::TexCoords(0),
                gltf::Semantic::TexCoords(1),
            ] {
                if let Some(acc) = prim.get(&sem) {
                    self.check_accessor(&acc, &what)?;
                    match sem {
                        gltf::Semantic::Normals => {
                            check_layout(&acc, "NORMAL", &[DataType::F32], Dimensions::Vec3, &what)?
                        }
                        gltf::Semantic::TexCoords(0) => check_layout(
                            &acc,
                            "TEXCOORD_0",
                            &[DataType::F32, DataType::U8, DataType::U16],
                            Dimensions::Vec2,
                            &what,
                        )?,
                        _ => check_layout(
                            &acc,
                            "TEXCOORD_1",
                            &[DataType::F32, DataType::U8, DataType::U16],
                            Dimensions::Vec2,
                            &what,
                        )?,
                    }
                    if acc.count() != pos_acc.count() {
                        return Err(ImportError::Content(format!(
                            "{what}: {sem:?} has {} entries for {} vertices",
                            acc.count(),
                            pos_acc.count()
                        )));
                    }
                }
            }
            if let Some(acc) = prim.indices() {
                self.check_accessor(&acc, &what)?;
                check_layout(
                    &acc,
                    "indices",
                    &[DataType::U8, DataType::U16, DataType::U32],
                    Dimensions::Scalar,
                    &what,
                )?;
            }
            let buffers = self.buffers;
            let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let base = positions.len() as u32;
            let p: Vec<Vec3> = reader
                .read_positions()
                .ok_or_else(|| ImportError::Content(format!("{what}: POSITION data missing")))?
                .map(Vec3::from)
                .collect();
            if let Some(i) = p.iter().position(|v| !v.is_finite()) {
                return Err(ImportError::Content(format!(
                    "{what}: vertex {i} has a non-finite position"
                )));
            }
            let n = p.len();
            match reader.read_normals() {
                Some(ns) => normals.extend(ns.map(Vec3::from)),
                None => {
                    all_have_normals = false;
                    normals.extend(std::iter::repeat_n(Vec3::ZERO, n));
                }
            }
            match reader.read_tex_coords(1) {
                Some(t) => uv1.extend(t.into_f32().map(Vec2::from)),
                None => {
                    all_have_uv1 = false;
                    uv1.extend(std::iter::repeat_n(Vec2::ZERO, n));
                }
            }
            match reader.read_tex_coords(0) {
                Some(t) => uv0.extend(t.into_f32().map(Vec2::from)),
                None => {
                    any_lacks_uv0 = true;
                    uv0.extend(std::iter::repeat_n(Vec2::ZERO, n));
                }
            }
            let indices: Vec<u32> = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None => (0..n as u32).collect(),
            };
            if let Some(&bad) = indices.iter().find(|&&i| i as usize >= n) {
                return Err(ImportError::Content(format!(
                    "{what}: index {bad} is out of range (vertex count {n})"
                )));
            }
            let tris = assemble_triangles(prim.mode(), &indices);
            self.triangle_total += tris.len();
            if self.triangle_total > MAX_TRIANGLES {
                return Err(ImportError::Content(format!(
                    "the file has more than {MAX_TRIANGLES} triangles"
                )));
            }
            positions.extend(p);
            for t in tris {
                triangles.push(t.map(|i| i + base));
                slots.push(slot);
            }
            slot += 1;
        }
        if triangles.is_empty() {
            self.warnings.push(format!(
                "mesh '{mesh_name}' has no triangles, its nodes are skipped"
            ));
            self.mesh_map.insert(mesh.index(), None);
            return Ok(None);
        }
        let lightmap_uvs = if all_have_uv1 {
            if uv1
                .iter()
                .all(|u| u.is_finite() && u.min_element() >= -1e-4 && u.max_element() <= 1.0 + 1e-4)
            {
                Some(uv1)
            } else {
                self.warnings.push(format!("mesh '{mesh_name}': TEXCOORD_1 leaves the unit square, a lightmap atlas will be generated instead"));
                None
            }
        } else {
            None
        };
        // The asset's TEXCOORD_0, kept for export where every primitive has it.
        let texcoords = (!any_lacks_uv0 && uv0.iter().all(|u| u.is_finite())).then_some(uv0);
        let mesh_out = Mesh::with_texcoords(
            mesh_name,
            positions,
            all_have_normals.then_some(normals),
            [lightmap_uvs, texcoords],
            triangles,
            slots,
        )
        .map_err(ImportError::Content)?;
        let id = MeshId(self.state.meshes.len() as u32);
        Arc::make_mut(&mut self.state.meshes).insert(id, Arc::new(mesh_out));
        self.mesh_map.insert(mesh.index(), Some(id));
        Ok(Some(id))
    }

    /// Accessor data must lie inside its buffer view and the loaded buffer.
    fn check_accessor(&self, acc: &gltf::Accessor, what: &str) -> Result<(), ImportError> {
        if acc.sparse().is_some() {
            return Err(ImportError::Content(format!(
                "{what}: sparse accessor {} is not supported",
                acc.index()
            )));
        }
        let Some(view) = acc.view() else {
            return Err(ImportError::Content(format!(
                "{what}: accessor {} has no buffer view",
                acc.index()
            )));
        };
        let data_len = self
            .buffers
            .get(view.buffer().index())
            .map_or(0, |d| d.0.len());
        // Sizes come from the file: add them up without overflow (saturating = "too big").
        let view_end = view.offset().saturating_add(view.length());
        if view_end > data_len {
            return Err(ImportError::Content(format!(
                "{what}: buffer view {} ends at byte {view_end} but buffer {} holds {data_len} bytes (missing or truncated buffer)",
                view.index(),
                view.buffer().index()
            )));
        }
        if acc.count() == 0 {
            // glTF requires count ≥ 1; the reader would compute count − 1.
            return Err(ImportError::Content(format!(
                "{what}: accessor {} has count 0 (glTF requires at least 1)",
                acc.index()
            )));
        }
        {
            let elem = acc.size();
            let stride = view.stride().unwrap_or(elem);
            if stride < elem {
                return Err(ImportError::Content(format!(
                    "{what}: accessor {} has elements of {elem} bytes but a stride of {stride}",
                    acc.index()
                )));
            }
            let end = stride
                .saturating_mul(acc.count() - 1)
                .saturating_add(acc.offset())
                .saturating_add(elem);
            if end > view.length() {
                return Err(ImportError::Content(format!(
                    "{what}: accessor {} needs {end} bytes but its buffer view has {}",
                    acc.index(),
                    view.length()
                )));
            }
        }
        Ok(())
    }

    fn material(&mut self, m: gltf::Material) -> MaterialId {
        let Some(index) = m.index() else {
            if let Some(id) = self.default_material {
                return id;
            }
            let id = self.insert_material(Material::diffuse("default", Vec3::ONE));
            self.default_material = Some(id);
            return id;
        };
        if let Some(&id) = self.material_map.get(&index) {
            return id;
        }
        let pbr = m.pbr_metallic_roughness();
        let factor = Vec3::from_slice(&pbr.base_color_factor()[..3]);
        let tex_mean = pbr
            .base_color_texture()
            .and_then(|t| self.image_mean(t.texture().source().index()));
        let base_color_texture = match (pbr.base_color_texture(), tex_mean) {
            (Some(t), Some(mean)) => self.base_color_texture(index, &t, mean),
            _ => None,
        };
        let mut albedo = factor * tex_mean.unwrap_or(Vec3::ONE);
        if albedo.max_element() > 1.0 || albedo.min_element() < 0.0 {
            self.warnings.push(format!(
                "material {index}: albedo {albedo} clamped to [0, 1]"
            ));
            albedo = albedo.clamp(Vec3::ZERO, Vec3::ONE);
        }
        let strength = m.emissive_strength().unwrap_or(1.0);
        let emissive_mean = m
            .emissive_texture()
            .and_then(|t| self.image_mean(t.texture().source().index()));
        let emission =
            (Vec3::from(m.emissive_factor()) * strength * emissive_mean.unwrap_or(Vec3::ONE))
                .max(Vec3::ZERO);
        let name = m
            .name()
            .map_or_else(|| format!("material{index}"), str::to_string);
        let id = self.insert_material(Material {
            name,
            albedo,
            emission,
            double_sided: m.double_sided(),
            base_color_texture,
        });
        self.material_map.insert(index, id);
        id
    }

    fn insert_material(&mut self, m: Material) -> MaterialId {
        let id = MaterialId(self.state.materials.len() as u32);
        Arc::make_mut(&mut self.state.materials).insert(id, Arc::new(m));
        id
    }

    /// The base-colour texture of material `index` as the asset stores it, to be shown:
    /// an embedded image keeps its bytes, one from a URI is written as PNG. None (with a
    /// warning) where it is not on TEXCOORD_0, the only texture coordinates kept.
    fn base_color_texture(
        &mut self,
        index: usize,
        info: &gltf::texture::Info,
        mean: Vec3,
    ) -> Option<Arc<BaseColorTexture>> {
        if info.tex_coord() != 0 {
            self.warnings.push(format!(
                "material {index}: its base-colour texture is on TEXCOORD_{}; only TEXCOORD_0 \
                 is kept, so it is baked as its mean and not shown",
                info.tex_coord()
            ));
            return None;
        }
        let texture = info.texture();
        let image = texture.source();
        let (bytes, mime_type) = match image.source() {
            gltf::image::Source::View { view, mime_type } => {
                let buffer = self.buffers.get(view.buffer().index())?;
                let bytes = buffer.get(view.offset()..view.offset() + view.length())?;
                (bytes.to_vec(), mime_type.to_string())
            }
            gltf::image::Source::Uri { .. } => (self.png_of(image.index())?, "image/png".into()),
        };
        let sampler = texture.sampler();
        Some(Arc::new(BaseColorTexture {
            image: bytes,
            mime_type,
            mean,
            wrap: [sampler.wrap_s().as_gl_enum(), sampler.wrap_t().as_gl_enum()],
        }))
    }

    /// A decoded 8-bit image as PNG.
    fn png_of(&mut self, image: usize) -> Option<Vec<u8>> {
        use gltf::image::Format::*;
        let data = self.images.get(image)?.as_ref()?;
        let color = match data.format {
            R8 => image::ExtendedColorType::L8,
            R8G8 => image::ExtendedColorType::La8,
            R8G8B8 => image::ExtendedColorType::Rgb8,
            R8G8B8A8 => image::ExtendedColorType::Rgba8,
            _ => {
                self.warnings.push(format!(
                    "image {image}: only 8-bit images from URIs are kept for display"
                ));
                return None;
            }
        };
        let mut png = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new(&mut png),
            &data.pixels,
            data.width,
            data.height,
            color,
        )
        .ok()?;
        Some(png)
    }

    /// Mean linear RGB of an 8- or 16-bit sRGB image.
    fn image_mean(&mut self, image: usize) -> Option<Vec3> {
        use gltf::image::Format::*;
        let data = self.images.get(image)?.as_ref()?;
        let (channels, bytes_per) = match data.format {
            R8 => (1, 1),
            R8G8 => (2, 1),
            R8G8B8 => (3, 1),
            R8G8B8A8 => (4, 1),
            R16 => (1, 2),
            R16G16 => (2, 2),
            R16G16B16 => (3, 2),
            R16G16B16A16 => (4, 2),
            _ => {
                self.warnings.push(format!(
                    "image {image}: float texture formats are not averaged"
                ));
                return None;
            }
        };
        let texel = channels * bytes_per;
        let count = data.pixels.len() / texel;
        if count == 0 {
            return None;
        }
        let mut sum = glam::DVec3::ZERO;
        for px in data.pixels.chunks_exact(texel) {
            let read = |c: usize| -> f64 {
                let c = c.min(channels.min(3) - 1);
                if bytes_per == 1 {
                    px[c] as f64 / 255.0
                } else {
                    u16::from_le_bytes([px[2 * c], px[2 * c + 1]]) as f64 / 65535.0
                }
            };
            sum += glam::DVec3::new(
                srgb_to_linear(read(0)),
                srgb_to_linear(read(1)),
                srgb_to_linear(read(2)),
            );
        }
        Some((sum / count as f64).as_vec3())
    }

    fn add_light(&mut self, light: Light) {
        let id = LightId(self.state.lights.len() as u32);
        Arc::make_mut(&mut self.state.lights).insert(id, Arc::new(light));
    }

    fn add_punctual_light(
        &mut self,
        node: &gltf::Node,
        light: &gltf::khr_lights_punctual::Light,
        world: Mat4,
    ) {
        use gltf::khr_lights_punctual::Kind;
        let (_, rotation, position) = world.to_scale_rotation_translation();
        let name = light
            .name()
            .map_or_else(|| Self::node_name(node), str::to_string);
        let intensity = light.intensity();
        if !intensity.is_finite() || intensity < 0.0 {
            self.warnings.push(format!(
                "light '{name}': intensity {intensity} is not a non-negative number, skipped"
            ));
            return;
        }
        let (aperture, profile, intensity) = match light.kind() {
            Kind::Directional => (
                Aperture::Directional {
                    angular_radius: 0.0,
                },
                EmissionProfile::Isotropic,
                Intensity::Lux(intensity),
            ),
            Kind::Point => (
                Aperture::Point,
                EmissionProfile::Isotropic,
                Intensity::Candela(intensity),
            ),
            Kind::Spot {
                inner_cone_angle,
                outer_cone_angle,
            } => {
                let outer = outer_cone_angle.clamp(1e-4, std::f32::consts::FRAC_PI_2);
                let inner = inner_cone_angle.clamp(0.0, outer);
                (
                    Aperture::Point,
                    EmissionProfile::Spot {
                        inner_cone: inner,
                        outer_cone: outer,
                    },
                    Intensity::Candela(intensity),
                )
            }
        };
        let range = match light.kind() {
            Kind::Directional => None,
            _ => self.checked_range(&name, light.range()),
        };
        self.add_light(Light {
            range,
            name,
            position,
            rotation: rotation.normalize(),
            aperture,
            profile,
            intensity,
            color: Vec3::from(light.color()).max(Vec3::ZERO),
        });
    }

    /// A light's range if it is a positive finite number (the spec requires range > 0);
    /// otherwise a warning and no range.
    fn checked_range(&mut self, name: &str, range: Option<f32>) -> Option<f32> {
        let r = range?;
        if r.is_finite() && r > 0.0 {
            Some(r)
        } else {
            self.warnings.push(format!(
                "light '{name}': range {r} is not a positive number, the light reaches everywhere"
            ));
            None
        }
    }

    fn add_ies_light(
        &mut self,
        node: &gltf::Node,
        ext: &serde_json::Value,
        world: Mat4,
        range: Option<f32>,
    ) {
        let name = Self::node_name(node);
        let Some(index) = ext.get("light").and_then(|v| v.as_u64()) else {
            self.warnings.push(format!(
                "node '{name}': EXT_lights_ies without a light index, skipped"
            ));
            return;
        };
        let multiplier = ext
            .get("multiplier")
            .and_then(|v| v.as_f64())
            .unwrap_or(1.0) as f32;
        let color = ext
            .get("color")
            .and_then(|v| serde_json::from_value::<[f32; 3]>(v.clone()).ok())
            .map_or(Vec3::ONE, Vec3::from);
        let Some(table) = self.ies_profile(index as usize) else {
            self.warnings.push(format!(
                "node '{name}': IES profile {index} could not be loaded, light skipped"
            ));
            return;
        };
        if !multiplier.is_finite() || multiplier < 0.0 {
            self.warnings.push(format!(
                "node '{name}': IES multiplier {multiplier} invalid, light skipped"
            ));
            return;
        }
        let (_, rotation, position) = world.to_scale_rotation_translation();
        let peak = table.peak_candela as f32 * multiplier;
        let range = self.checked_range(&name, range);
        self.add_light(Light {
            range,
            name,
            position,
            rotation: rotation.normalize(),
            aperture: Aperture::Point,
            profile: EmissionProfile::Photometric(table),
            intensity: Intensity::Candela(peak),
            color,
        });
    }

    fn ies_profile(&mut self, index: usize) -> Option<Arc<PhotometricTable>> {
        if let Some(t) = self.ies_cache.get(&index) {
            return t.clone();
        }
        let loaded = self.load_ies(index);
        if let Err(e) = &loaded {
            self.warnings
                .push(format!("EXT_lights_ies profile {index}: {e}"));
        }
        let table = loaded.ok().map(Arc::new);
        self.ies_cache.insert(index, table.clone());
        table
    }

    fn load_ies(&self, index: usize) -> Result<PhotometricTable, String> {
        let entry = self
            .document
            .extension_value("EXT_lights_ies")
            .and_then(|v| v.get("lights"))
            .and_then(|l| l.get(index))
            .ok_or("no such entry in the root EXT_lights_ies.lights")?;
        let bytes: Vec<u8> = if let Some(view) = entry.get("bufferView").and_then(|v| v.as_u64()) {
            let view = self
                .document
                .views()
                .nth(view as usize)
                .ok_or("bufferView out of range")?;
            let data = self
                .buffers
                .get(view.buffer().index())
                .ok_or("buffer missing")?;
            data.0
                .get(view.offset()..view.offset() + view.length())
                .ok_or("bufferView outside its buffer")?
                .to_vec()
        } else if let Some(uri) = entry.get("uri").and_then(|v| v.as_str()) {
            let p = Path::new(uri);
            if p.is_absolute() || p.components().any(|c| matches!(c, Component::ParentDir)) {
                return Err(format!("URI '{uri}' leaves the asset's folder"));
            }
            let base = self
                .base
                .ok_or("external IES file but no folder to resolve it in")?;
            std::fs::read(base.join(p)).map_err(|e| format!("{uri}: {e}"))?
        } else {
            return Err("entry has neither uri nor bufferView".into());
        };
        let text = String::from_utf8_lossy(&bytes);
        PhotometricTable::parse_ies(&text).map_err(|e| e.to_string())
    }

    fn add_area_light(&mut self, node: &gltf::Node, a: AreaLightExtras, world: Mat4) {
        let name = Self::node_name(node);
        let (_, rotation, position) = world.to_scale_rotation_translation();
        let need = |v: Option<f32>, what: &str| {
            v.ok_or_else(|| format!("node '{name}': kiln_area_light {} needs '{what}'", a.shape))
        };
        let shape = match a.shape.as_str() {
            "rectangle" => need(a.width, "width").and_then(|w| Ok(Aperture::Rectangle { width: w, height: need(a.height, "height")? })),
            "disk" => need(a.radius, "radius").map(|radius| Aperture::Disk { radius }),
            "sphere" => need(a.radius, "radius").map(|radius| Aperture::Sphere { radius }),
            "polygon" => a
                .vertices
                .clone()
                .ok_or_else(|| format!("node '{name}': kiln_area_light polygon needs 'vertices'"))
                .map(|v| Aperture::Polygon { vertices: v.into_iter().map(Vec2::from).collect() }),
            other => Err(format!("node '{name}': kiln_area_light shape '{other}' is not rectangle, disk, polygon or sphere")),
        };
        let intensity = match (a.lumens, a.candela) {
            (Some(lm), None) => Ok(Intensity::Lumens(lm)),
            (None, Some(cd)) => Ok(Intensity::Candela(cd)),
            _ => Err(format!(
                "node '{name}': kiln_area_light needs exactly one of 'lumens' and 'candela'"
            )),
        };
        let (aperture, intensity) = match (shape, intensity) {
            (Ok(s), Ok(i)) => (s, i),
            (Err(e), _) | (_, Err(e)) => {
                self.warnings.push(format!("{e}; light skipped"));
                return;
            }
        };
        let profile = if matches!(aperture, Aperture::Sphere { .. }) {
            EmissionProfile::Isotropic
        } else {
            EmissionProfile::Lambertian
        };
        let range = match (a.range, &aperture) {
            (Some(_), Aperture::Sphere { .. }) => self.checked_range(&name, a.range),
            (Some(_), _) => {
                self.warnings.push(format!(
                    "node '{name}': range applies to point, spot and sphere lights; ignored"
                ));
                None
            }
            (None, _) => None,
        };
        let light = Light {
            range,
            name: name.clone(),
            position,
            rotation: rotation.normalize(),
            aperture,
            profile,
            intensity,
            color: a.color.map_or(Vec3::ONE, Vec3::from),
        };
        if let Err(e) = super::edit::check_light("kiln_area_light", &light) {
            self.warnings
                .push(format!("node '{name}': {e}; light skipped"));
            return;
        }
        self.add_light(light);
    }
}

/// The component types and shape an attribute must have before the reader reinterprets it.
fn check_layout(
    acc: &gltf::Accessor,
    name: &str,
    types: &[DataType],
    dims: Dimensions,
    what: &str,
) -> Result<(), ImportError> {
    if !types.contains(&acc.data_type()) || acc.dimensions() != dims {
        return Err(ImportError::Content(format!(
            "{what}: {name} accessor {} is {:?} {:?}, expected {dims:?} of {types:?}",
            acc.index(),
            acc.dimensions(),
            acc.data_type()
        )));
    }
    Ok(())
}

fn primitive_is_triangles(p: &gltf::Primitive) -> bool {
    matches!(
        p.mode(),
        Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
    )
}

/// Index triples for a triangle list, strip or fan (strips alternate winding).
fn assemble_triangles(mode: Mode, idx: &[u32]) -> Vec<[u32; 3]> {
    match mode {
        Mode::Triangles => idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        Mode::TriangleStrip => (2..idx.len())
            .map(|i| {
                if i % 2 == 0 {
                    [idx[i - 2], idx[i - 1], idx[i]]
                } else {
                    [idx[i - 1], idx[i - 2], idx[i]]
                }
            })
            .collect(),
        Mode::TriangleFan => (2..idx.len())
            .map(|i| [idx[0], idx[i - 1], idx[i]])
            .collect(),
        _ => Vec::new(),
    }
}

/// The sRGB transfer function, inverted.
pub fn srgb_to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}
