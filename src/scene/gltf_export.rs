//! glTF (GLB) export of a scene state: meshes (one primitive per material slot, TEXCOORD_1
//! where the mesh has lightmap UVs), materials, object nodes,
//! KHR_lights_punctual for point/spot/directional lights, EXT_lights_ies (the table written
//! back as LM-63-2002) for photometric ones, and `kiln_area_light` node extras for area
//! lights — the same conventions the importer reads, so a scene round-trips.
//!
//! The document is assembled as JSON, parsed into `gltf_json::Root` (which checks it against
//! the glTF schema types) and written as GLB by the `gltf` crate.

use super::light::{Aperture, EmissionProfile, Intensity, Light};
use super::photometry::{PhotometricTable, PhotometricType};
use super::{MeshId, SceneState, Transform};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// The binary chunk of a GLB being written: bytes, buffer views and accessors.
pub(crate) struct Bin {
    pub data: Vec<u8>,
    pub views: Vec<Value>,
    pub accessors: Vec<Value>,
}

impl Bin {
    pub fn new() -> Bin {
        Bin {
            data: Vec::new(),
            views: Vec::new(),
            accessors: Vec::new(),
        }
    }

    pub fn push(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while self.data.len() % 4 != 0 {
            self.data.push(0);
        }
        let mut view =
            json!({"buffer": 0, "byteOffset": self.data.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            view["target"] = json!(t);
        }
        self.data.extend_from_slice(bytes);
        self.views.push(view);
        self.views.len() - 1
    }

    /// POSITION (with its bounds, as glTF requires) and NORMAL accessors of a vertex list.
    pub fn vertex_accessors(
        &mut self,
        positions: &[[f32; 3]],
        normals: &[[f32; 3]],
    ) -> (usize, usize) {
        let mut mn = [f32::INFINITY; 3];
        let mut mx = [f32::NEG_INFINITY; 3];
        for p in positions {
            for k in 0..3 {
                mn[k] = mn[k].min(p[k]);
                mx[k] = mx[k].max(p[k]);
            }
        }
        let pos = self.accessor(
            bytemuck::cast_slice(positions),
            5126,
            positions.len(),
            "VEC3",
            34962,
            Some((mn, mx)),
        );
        let nrm = self.accessor(
            bytemuck::cast_slice(normals),
            5126,
            normals.len(),
            "VEC3",
            34962,
            None,
        );
        (pos, nrm)
    }

    #[allow(clippy::too_many_arguments)]
    pub fn accessor(
        &mut self,
        bytes: &[u8],
        component: u32,
        count: usize,
        kind: &str,
        target: u32,
        minmax: Option<([f32; 3], [f32; 3])>,
    ) -> usize {
        let view = self.push(bytes, Some(target));
        let mut a =
            json!({"bufferView": view, "componentType": component, "count": count, "type": kind});
        if let Some((mn, mx)) = minmax {
            a["min"] = json!(mn);
            a["max"] = json!(mx);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }
}

/// Why a scene cannot be written as glTF.
#[derive(Debug, thiserror::Error)]
pub enum GlbError {
    /// A light glTF has no form for (named, with what is missing).
    #[error("light '{light}': {why}")]
    Light { light: String, why: &'static str },
    /// A lightmap image that could not be encoded.
    #[error("encoding the lightmap image: {0}")]
    Image(#[from] image::ImageError),
    /// Page views that do not match the atlas.
    #[error("{views} page views for {pages} atlas pages")]
    Pages { views: usize, pages: usize },
    /// The document kiln built does not fit glTF's schema (a bug).
    #[error("glTF document does not fit the schema: {0}")]
    Document(String),
}

/// Writes `state` as GLB bytes.
pub fn to_glb(state: &SceneState) -> Result<Vec<u8>, GlbError> {
    let mut bin = Bin {
        data: Vec::new(),
        views: Vec::new(),
        accessors: Vec::new(),
    };
    let mut materials = Vec::new();
    let mut material_index = BTreeMap::new();
    for (id, m) in state.materials.iter() {
        let peak = m.emission.max_element();
        let mut mat = json!({
            "name": m.name,
            "pbrMetallicRoughness": {"baseColorFactor": [m.albedo.x, m.albedo.y, m.albedo.z, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0},
            "doubleSided": m.double_sided,
        });
        if peak > 0.0 {
            let f = m.emission / peak;
            mat["emissiveFactor"] = json!([f.x, f.y, f.z]);
            mat["extensions"] =
                json!({"KHR_materials_emissive_strength": {"emissiveStrength": peak}});
        }
        material_index.insert(*id, materials.len());
        materials.push(mat);
    }
    // Primitives per mesh without materials; glTF binds materials per primitive, so each
    // distinct (mesh, slot materials) pairing becomes one glTF mesh, shared by its nodes.
    let mut templates: BTreeMap<MeshId, Vec<Value>> = BTreeMap::new();
    for (id, mesh) in state.meshes.iter() {
        let positions: Vec<[f32; 3]> = mesh.positions.iter().map(|p| p.to_array()).collect();
        let normals: Vec<[f32; 3]> = mesh.normals.iter().map(|p| p.to_array()).collect();
        let (pos, nrm) = bin.vertex_accessors(&positions, &normals);
        let uv = mesh.lightmap_uvs.as_ref().map(|uv| {
            let flat: Vec<[f32; 2]> = uv.iter().map(|u| u.to_array()).collect();
            bin.accessor(
                bytemuck::cast_slice(&flat),
                5126,
                flat.len(),
                "VEC2",
                34962,
                None,
            )
        });
        let mut primitives = Vec::new();
        for slot in 0..mesh.slot_count {
            let idx: Vec<u32> = mesh
                .triangles
                .iter()
                .zip(&mesh.triangle_slots)
                .filter(|(_, &s)| s == slot)
                .flat_map(|(t, _)| *t)
                .collect();
            if idx.is_empty() {
                continue;
            }
            let ia = bin.accessor(
                bytemuck::cast_slice(&idx),
                5125,
                idx.len(),
                "SCALAR",
                34963,
                None,
            );
            let mut attributes = json!({"POSITION": pos, "NORMAL": nrm});
            if let Some(uv) = uv {
                // TEXCOORD_0 is required before TEXCOORD_1 by many readers; the lightmap UVs
                // serve as both.
                attributes["TEXCOORD_0"] = json!(uv);
                attributes["TEXCOORD_1"] = json!(uv);
            }
            primitives.push(json!({"attributes": attributes, "indices": ia, "mode": 4, "extras": {"kiln_slot": slot}}));
        }
        templates.insert(*id, primitives);
    }
    let mut meshes = Vec::new();
    let mut mesh_index: BTreeMap<(MeshId, Vec<super::MaterialId>), usize> = BTreeMap::new();
    let mut nodes = Vec::new();
    for object in state.objects.values() {
        let Some(template) = templates.get(&object.mesh) else {
            continue;
        };
        let key = (object.mesh, object.materials.clone());
        let mi = *mesh_index.entry(key).or_insert_with(|| {
            let prims: Vec<Value> = template
                .iter()
                .cloned()
                .map(|mut p| {
                    let slot = p["extras"]["kiln_slot"].as_u64().unwrap_or(0) as usize;
                    if let Some(m) = object
                        .materials
                        .get(slot)
                        .and_then(|m| material_index.get(m))
                    {
                        p["material"] = json!(m);
                    }
                    p
                })
                .collect();
            meshes.push(json!({"name": state.meshes[&object.mesh].name, "primitives": prims}));
            meshes.len() - 1
        });
        let mut node = node_json(&object.name, mi, &object.placement);
        if !object.receives_lightmap {
            node["extras"] = json!({"kiln_lightmap": false});
        }
        nodes.push(node);
    }
    let mut punctual = Vec::new();
    let mut ies_profiles = Vec::new();
    for light in state.lights.values() {
        nodes.push(light_node(
            light,
            &mut punctual,
            &mut ies_profiles,
            &mut bin,
        )?);
    }
    let mut extensions_used = vec!["KHR_materials_emissive_strength".to_string()];
    let mut root_ext = serde_json::Map::new();
    if !punctual.is_empty() {
        extensions_used.push("KHR_lights_punctual".into());
        root_ext.insert("KHR_lights_punctual".into(), json!({"lights": punctual}));
    }
    if !ies_profiles.is_empty() {
        extensions_used.push("EXT_lights_ies".into());
        root_ext.insert("EXT_lights_ies".into(), json!({"lights": ies_profiles}));
    }
    let mut doc = base_document(&mut bin, nodes, meshes, materials, extensions_used);
    doc["extensions"] = Value::Object(root_ext);
    finish_glb(doc, bin)
}

/// The document every export starts from: one scene of all `nodes`, the meshes, materials,
/// accessors and buffer views written so far, and the (padded) binary buffer.
pub(crate) fn base_document(
    bin: &mut Bin,
    nodes: Vec<Value>,
    meshes: Vec<Value>,
    materials: Vec<Value>,
    extensions_used: Vec<String>,
) -> Value {
    while bin.data.len() % 4 != 0 {
        bin.data.push(0);
    }
    let node_ids: Vec<usize> = (0..nodes.len()).collect();
    json!({
        "asset": {"version": "2.0", "generator": concat!("kiln ", env!("CARGO_PKG_VERSION"))},
        "scene": 0,
        "scenes": [{"nodes": node_ids}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "accessors": bin.accessors,
        "bufferViews": bin.views,
        "buffers": [{"byteLength": bin.data.len()}],
        "extensionsUsed": extensions_used,
    })
}

/// Checks a glTF JSON document against the schema types and writes it with its binary
/// chunk as GLB.
pub(crate) fn finish_glb(doc: Value, mut bin: Bin) -> Result<Vec<u8>, GlbError> {
    while bin.data.len() % 4 != 0 {
        bin.data.push(0);
    }
    let root: gltf::json::Root =
        serde_json::from_value(doc).map_err(|e| GlbError::Document(e.to_string()))?;
    let json = root
        .to_vec()
        .map_err(|e| GlbError::Document(e.to_string()))?;
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: 0,
        },
        json: std::borrow::Cow::Owned(json),
        bin: Some(std::borrow::Cow::Owned(bin.data)),
    };
    glb.to_vec().map_err(|e| GlbError::Document(e.to_string()))
}

fn light_node(
    light: &Light,
    punctual: &mut Vec<Value>,
    ies: &mut Vec<Value>,
    bin: &mut Bin,
) -> Result<Value, GlbError> {
    let q = light.rotation.to_array();
    let mut node =
        json!({"name": light.name, "translation": light.position.to_array(), "rotation": q});
    let color = light.color.to_array();
    match (&light.aperture, &light.profile) {
        (Aperture::Directional { .. }, _) => {
            punctual.push(json!({"type": "directional", "color": color, "intensity": light.intensity.value()}));
            node["extensions"] = json!({"KHR_lights_punctual": {"light": punctual.len() - 1}});
        }
        (Aperture::Point, EmissionProfile::Photometric(table)) => {
            let text = write_ies(table);
            let view = bin.push(text.as_bytes(), None);
            ies.push(json!({"bufferView": view, "mimeType": "application/x-ies-lm-63"}));
            let peak = light.peak_candela().unwrap_or(0.0);
            let multiplier = if table.peak_candela > 0.0 {
                peak / table.peak_candela
            } else {
                1.0
            };
            node["extensions"] = json!({"EXT_lights_ies": {"light": ies.len() - 1, "multiplier": multiplier, "color": color}});
            if let Some(r) = light.range {
                node["extras"] = json!({"kiln_light_range": r});
            }
        }
        (Aperture::Point, EmissionProfile::Isotropic | EmissionProfile::Spot { .. }) => {
            let cd = light.peak_candela().unwrap_or(0.0);
            let mut l = json!({"type": "point", "color": color, "intensity": cd});
            if let EmissionProfile::Spot {
                inner_cone,
                outer_cone,
            } = light.profile
            {
                l["type"] = json!("spot");
                l["spot"] = json!({"innerConeAngle": inner_cone, "outerConeAngle": outer_cone});
            }
            if let Some(r) = light.range {
                l["range"] = json!(r);
            }
            punctual.push(l);
            node["extensions"] = json!({"KHR_lights_punctual": {"light": punctual.len() - 1}});
        }
        (aperture, profile) => {
            let mut area = match aperture {
                Aperture::Rectangle { width, height } => {
                    json!({"shape": "rectangle", "width": width, "height": height})
                }
                Aperture::Disk { radius } => json!({"shape": "disk", "radius": radius}),
                Aperture::Sphere { radius } => json!({"shape": "sphere", "radius": radius}),
                Aperture::Polygon { vertices } => {
                    json!({"shape": "polygon", "vertices": vertices.iter().map(|v| v.to_array()).collect::<Vec<_>>()})
                }
                Aperture::Point => {
                    return Err(GlbError::Light {
                        light: light.name.clone(),
                        why: "a point with a Lambertian profile has no glTF form",
                    })
                }
                Aperture::Directional { .. } => {
                    unreachable!("directional lights are matched above")
                }
            };
            if !matches!(
                (aperture, profile),
                (Aperture::Sphere { .. }, EmissionProfile::Isotropic)
                    | (
                        Aperture::Rectangle { .. }
                            | Aperture::Disk { .. }
                            | Aperture::Polygon { .. },
                        EmissionProfile::Lambertian
                    )
            ) {
                return Err(GlbError::Light {
                    light: light.name.clone(),
                    why: "this aperture/profile pairing has no glTF form",
                });
            }
            match light.intensity {
                Intensity::Lumens(lm) => area["lumens"] = json!(lm),
                Intensity::Candela(cd) => area["candela"] = json!(cd),
                Intensity::Lux(_) => {
                    return Err(GlbError::Light {
                        light: light.name.clone(),
                        why: "an area light's intensity must be lumens or candela, not lux",
                    })
                }
            }
            area["color"] = json!(color);
            if let Some(r) = light.range {
                area["range"] = json!(r);
            }
            node["extras"] = json!({"kiln_area_light": area});
        }
    }
    Ok(node)
}

/// Writes a candela table as an LM-63-2002 file (absolute candela, multiplier 1).
pub fn write_ies(t: &PhotometricTable) -> String {
    let mut s = String::from("IESNA:LM-63-2002\r\n[TEST] written by kiln\r\nTILT=NONE\r\n");
    let kind = match t.photometric_type {
        PhotometricType::C => 1,
        PhotometricType::B => 2,
    };
    let _ = write!(
        s,
        "1 -1 1 {} {} {kind} 2 0 0 0\r\n1 1 0\r\n",
        t.vertical_angles.len(),
        t.horizontal_angles.len()
    );
    let line = |vals: &mut dyn Iterator<Item = f64>| {
        vals.map(|v| format!("{v}")).collect::<Vec<_>>().join(" ") + "\r\n"
    };
    s += &line(&mut t.vertical_angles.iter().copied());
    s += &line(&mut t.horizontal_angles.iter().copied());
    for row in t.candela.chunks(t.vertical_angles.len()) {
        s += &line(&mut row.iter().copied());
    }
    s
}

/// A glTF node of a mesh at a placement, as TRS: the placement itself, so that a GLB kiln
/// writes reads back to the same bits. glTF wants a unit quaternion; one an edit gave further
/// from unit than its validator allows is written normalized (and reads back within rounding).
pub(crate) fn node_json(name: &str, mesh: usize, p: &Transform) -> Value {
    let q = glam::Quat::from_array(p.rotation);
    let rotation = if (q.length() - 1.0).abs() <= 5e-6 {
        p.rotation
    } else {
        q.normalize().to_array()
    };
    json!({"name": name, "mesh": mesh, "translation": p.translation, "rotation": rotation,
        "scale": p.scale})
}
