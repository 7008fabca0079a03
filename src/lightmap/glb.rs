//! The scene as GLB with the lightmap embedded (`MOZ_lightmap`, TEXCOORD_1).
//!
//! Every lightmapped object gets its own mesh: its triangles are unwelded so each corner
//! carries the atlas UV of its chart (normalized to its page) in TEXCOORD_1 and the asset's
//! own TEXCOORD_0 where it had one, one primitive per (material slot, atlas page). Materials
//! keep the asset's base-colour texture on TEXCOORD_0, with a factor that makes them show
//! their (possibly edited) albedo on average ([`crate::scene::Material::base_color_factor`]). Each page is one texture of E / E_max, linear, in two encodings:
//! a Radiance RGBE `.hdr` image (`MOZ_texture_rgbe`, about 1% of a texel's brightest channel
//! at any level, so sunlit and shaded texels both keep their detail) and, for readers
//! without that extension, an 8-bit linear PNG as the texture's plain `source`. The
//! materials that use it carry `MOZ_lightmap {index, texCoord: 1, intensity: E_max}`: texel
//! × intensity is the irradiance in lux, and a surface's lit colour is albedo · E / π.
//! Objects without texels are written with their plain materials. Each node's `extras`
//! carry its object's id (`{"kiln": {"object": ID}}`), each lightmapped material's its page
//! (`{"kiln": {"lightmap_page": P}}`). Lights are not written: the lightmap
//! holds their light.

use super::export::page_view;
use super::Lightmap;
use crate::atlas::Atlas;
use crate::scene::gltf_export::{base_document, finish_glb, Bin, GlbError};
use crate::scene::{MaterialId, ObjectId, SceneState};
use serde_json::{json, Value};
use std::collections::BTreeMap;

/// One page's view as E / E_max in a Radiance `.hdr` and an 8-bit linear PNG; with E_max (lx).
fn page_images(
    view: &[[f32; 3]],
    atlas: &Atlas,
    page: usize,
) -> Result<(Vec<u8>, Vec<u8>, f32), GlbError> {
    let (w, h) = (atlas.pages[page].width, atlas.pages[page].height);
    let max = view
        .iter()
        .flat_map(|v| v.iter().copied())
        .fold(0.0f32, f32::max)
        .max(1e-30);
    let normalized: Vec<[f32; 3]> = view.iter().map(|v| v.map(|x| x / max)).collect();
    let hdr = super::rgbe::radiance_hdr(w, h, &normalized);
    let linear = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    let mut img = image::RgbImage::new(w, h);
    for (i, v) in normalized.iter().enumerate() {
        img.put_pixel(i as u32 % w, i as u32 / w, image::Rgb(v.map(linear)));
    }
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok((hdr, png, max))
}

/// Writes the scene with its lightmap as GLB bytes.
pub fn to_glb_with_lightmap(
    state: &SceneState,
    atlas: &Atlas,
    lightmap: &Lightmap,
) -> Result<Vec<u8>, GlbError> {
    let views: Vec<_> = (0..atlas.pages.len())
        .map(|p| page_view(lightmap, atlas, p))
        .collect();
    to_glb_with_views(state, atlas, &views)
}

/// Writes the scene as GLB with the given dilated page views (one per atlas page, lux) as
/// its lightmap.
pub fn to_glb_with_views(
    state: &SceneState,
    atlas: &Atlas,
    views: &[Vec<[f32; 3]>],
) -> Result<Vec<u8>, GlbError> {
    if views.len() != atlas.pages.len() {
        return Err(GlbError::Pages {
            views: views.len(),
            pages: atlas.pages.len(),
        });
    }
    let mut bin = Bin::new();
    let mut images = Vec::new();
    let mut textures = Vec::new();
    let mut intensities = Vec::new();
    for (page, page_view) in views.iter().enumerate() {
        let (hdr, png, max) = page_images(page_view, atlas, page)?;
        let png_view = bin.push(&png, None);
        images.push(json!({"bufferView": png_view, "mimeType": "image/png", "name": format!("lightmap_page{page}")}));
        let hdr_view = bin.push(&hdr, None);
        images.push(json!({"bufferView": hdr_view, "mimeType": "image/vnd.radiance", "name": format!("lightmap_page{page}_rgbe")}));
        textures.push(json!({"source": images.len() - 2, "sampler": 0,
            "extensions": {"MOZ_texture_rgbe": {"source": images.len() - 1}}}));
        intensities.push(max);
    }
    let page_of: BTreeMap<(ObjectId, u32), u32> = atlas
        .charts
        .iter()
        .flat_map(|c| c.triangles.iter().map(move |&t| ((c.object, t), c.page)))
        .collect();
    // Base-colour textures after the pages' (MOZ_lightmap indexes the page textures), one
    // per material that has one, with the asset's wrap modes.
    let mut base_color: BTreeMap<MaterialId, usize> = BTreeMap::new();
    let mut samplers =
        vec![json!({"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071})];
    for (&id, m) in state.materials.iter() {
        let Some(t) = &m.base_color_texture else {
            continue;
        };
        let view = bin.push(&t.image, None);
        images.push(json!({"bufferView": view, "mimeType": t.mime_type, "name": format!("{}_base_color", m.name)}));
        samplers.push(
            json!({"magFilter": 9729, "minFilter": 9987, "wrapS": t.wrap[0], "wrapT": t.wrap[1]}),
        );
        textures.push(json!({"source": images.len() - 1, "sampler": samplers.len() - 1}));
        base_color.insert(id, textures.len() - 1);
    }
    let mut materials: Vec<Value> = Vec::new();
    let mut material_index: BTreeMap<(MaterialId, Option<u32>, bool), usize> = BTreeMap::new();
    // `textured`: the primitive has the asset's TEXCOORD_0 for a base-colour texture.
    let mut material_for = |id: MaterialId,
                            page: Option<u32>,
                            textured: bool,
                            materials: &mut Vec<Value>|
     -> Option<usize> {
        if let Some(&i) = material_index.get(&(id, page, textured)) {
            return Some(i);
        }
        let m = state.materials.get(&id)?;
        let texture = base_color.get(&id).filter(|_| textured);
        let factor = if texture.is_some() {
            m.base_color_factor()
        } else {
            m.albedo
        };
        let mut mat = json!({
            "name": m.name,
            "pbrMetallicRoughness": {"baseColorFactor": [factor.x, factor.y, factor.z, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0},
            "doubleSided": m.double_sided,
        });
        if let Some(&t) = texture {
            mat["pbrMetallicRoughness"]["baseColorTexture"] = json!({"index": t, "texCoord": 0});
        }
        let peak = m.emission.max_element();
        let mut ext = serde_json::Map::new();
        if peak > 0.0 {
            let f = m.emission / peak;
            mat["emissiveFactor"] = json!([f.x, f.y, f.z]);
            ext.insert(
                "KHR_materials_emissive_strength".into(),
                json!({"emissiveStrength": peak}),
            );
        }
        if let Some(p) = page {
            // The page by number, however many other textures the file has.
            mat["extras"] = json!({"kiln": {"lightmap_page": p}});
            ext.insert(
                "MOZ_lightmap".into(),
                json!({"index": p, "texCoord": 1, "intensity": intensities[p as usize]}),
            );
        }
        if !ext.is_empty() {
            mat["extensions"] = Value::Object(ext);
        }
        materials.push(mat);
        material_index.insert((id, page, textured), materials.len() - 1);
        Some(materials.len() - 1)
    };
    let mut meshes = Vec::new();
    let mut nodes = Vec::new();
    for (&id, object) in state.objects.iter() {
        let Some(mesh) = state.meshes.get(&object.mesh) else {
            continue;
        };
        let uvs = atlas.corner_uvs.get(&id);
        // Group triangles by (slot, page).
        let mut groups: BTreeMap<(u16, Option<u32>), Vec<usize>> = BTreeMap::new();
        for (t, &slot) in mesh.triangle_slots.iter().enumerate() {
            let page = uvs.and(page_of.get(&(id, t as u32)).copied());
            groups.entry((slot, page)).or_default().push(t);
        }
        let mut primitives = Vec::new();
        for ((slot, page), tris) in groups {
            let mut positions: Vec<[f32; 3]> = Vec::with_capacity(tris.len() * 3);
            let mut normals: Vec<[f32; 3]> = Vec::with_capacity(tris.len() * 3);
            let mut lightmap_uv: Vec<[f32; 2]> = Vec::with_capacity(tris.len() * 3);
            let mut texcoords: Vec<[f32; 2]> = Vec::new();
            for &t in &tris {
                for k in 0..3 {
                    let v = mesh.triangles[t][k] as usize;
                    positions.push(mesh.positions[v].to_array());
                    normals.push(mesh.normals[v].to_array());
                    if let Some(uv0) = &mesh.texcoords {
                        texcoords.push(uv0[v].to_array());
                    }
                    if let (Some(uvs), Some(p)) = (uvs, page) {
                        let page = &atlas.pages[p as usize];
                        let uv = uvs[t][k];
                        lightmap_uv.push([uv.x / page.width as f32, uv.y / page.height as f32]);
                    }
                }
            }
            let (pos, nrm) = bin.vertex_accessors(&positions, &normals);
            let mut attributes = json!({"POSITION": pos, "NORMAL": nrm});
            let mut uv_accessor = |uvs: &[[f32; 2]]| {
                bin.accessor(
                    bytemuck::cast_slice(uvs),
                    5126,
                    uvs.len(),
                    "VEC2",
                    34962,
                    None,
                )
            };
            // The asset's own TEXCOORD_0 goes back as it came; readers expect a TEXCOORD_0
            // before a TEXCOORD_1, so without one the lightmap UVs serve as both.
            let uv0 = (!texcoords.is_empty()).then(|| uv_accessor(&texcoords));
            if !lightmap_uv.is_empty() {
                let uv1 = uv_accessor(&lightmap_uv);
                attributes["TEXCOORD_0"] = json!(uv0.unwrap_or(uv1));
                attributes["TEXCOORD_1"] = json!(uv1);
            } else if let Some(uv0) = uv0 {
                attributes["TEXCOORD_0"] = json!(uv0);
            }
            let mut prim = json!({"attributes": attributes, "mode": 4});
            if let Some(m) = object
                .materials
                .get(slot as usize)
                .and_then(|&m| material_for(m, page, !texcoords.is_empty(), &mut materials))
            {
                prim["material"] = json!(m);
            }
            primitives.push(prim);
        }
        meshes.push(json!({"name": object.name, "primitives": primitives}));
        let mut node =
            crate::scene::gltf_export::node_json(&object.name, meshes.len() - 1, &object.placement);
        // The object's id, so a viewer can address its edits to exactly this object (names
        // need not be unique).
        node["extras"] = json!({"kiln": {"object": id.0}});
        nodes.push(node);
    }
    let mut doc = base_document(
        &mut bin,
        nodes,
        meshes,
        materials,
        vec![
            "MOZ_lightmap".into(),
            "MOZ_texture_rgbe".into(),
            "KHR_materials_emissive_strength".into(),
        ],
    );
    if !images.is_empty() {
        doc["images"] = json!(images);
        doc["textures"] = json!(textures);
        // Pages: linear filtering, clamped (the dilated view covers the filter's reach).
        doc["samplers"] = json!(samplers);
    }
    finish_glb(doc, bin)
}
