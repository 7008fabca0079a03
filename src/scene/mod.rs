//! The scene model: meshes shared between objects, rigid objects with materials, diffuse
//! materials, and light sources described as aperture + emission profile + intensity + colour
//! (paper Section 3.2). Scene states are versioned: every accepted [`Edit`] produces a new
//! [`SceneState`] with the next [`EpochId`]; unchanged parts are shared between epochs through
//! `Arc`s, so an old epoch stays alive exactly as long as something (a baked light, later) holds it.

pub mod demo;
mod edit;
pub mod gltf_export;
pub mod gltf_import;
pub mod light;
pub mod penumbra;
pub mod photometry;

pub use edit::{Edit, EditError, LightChange, MaterialChange, Ref, Transform};
pub use light::{Aperture, EmissionProfile, Intensity, Light};

use glam::{Affine3A, Vec2, Vec3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

macro_rules! id_type {
    ($(#[$m:meta])* $name:ident) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub u32);

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{}", self.0)
            }
        }
    };
}

id_type!(
    /// Identifies a [`Mesh`]; meshes are shared between objects.
    MeshId
);
id_type!(
    /// Identifies an [`Object`], an instance of a mesh in the scene.
    ObjectId
);
id_type!(
    /// Identifies a [`Material`].
    MaterialId
);
id_type!(
    /// Identifies a [`Light`].
    LightId
);

/// A scene version. Epoch 0 is the scene as loaded; each accepted edit increments it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EpochId(pub u64);

/// Triangle geometry in object space. Immutable once built: objects share it by `Arc`.
#[derive(Clone, Debug)]
pub struct Mesh {
    /// Name from the source asset, for reports.
    pub name: String,
    pub positions: Vec<Vec3>,
    /// Per-vertex shading normals (unit length), same count as `positions`.
    pub normals: Vec<Vec3>,
    /// Lightmap UVs from the asset (glTF TEXCOORD_1), when it has them.
    pub lightmap_uvs: Option<Vec<Vec2>>,
    /// The asset's own texture coordinates (glTF TEXCOORD_0), kept for export: the lit GLB
    /// writes them back beside the lightmap UVs.
    pub texcoords: Option<Vec<Vec2>>,
    /// Three vertex indices per triangle.
    pub triangles: Vec<[u32; 3]>,
    /// Material slot of each triangle; an object maps slots to materials.
    pub triangle_slots: Vec<u16>,
    /// Number of material slots (max slot + 1).
    pub slot_count: u16,
}

impl Mesh {
    /// The three object-space corners of triangle `t`.
    pub fn triangle_positions(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.positions[a as usize],
            self.positions[b as usize],
            self.positions[c as usize],
        ]
    }

    /// Builds a mesh, checking that every index is in range. Without normals the mesh gets
    /// flat normals, as glTF requires of readers: vertices are split per triangle so each
    /// corner carries its face's normal.
    pub fn new(
        name: impl Into<String>,
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        lightmap_uvs: Option<Vec<Vec2>>,
        triangles: Vec<[u32; 3]>,
        triangle_slots: Vec<u16>,
    ) -> Result<Mesh, String> {
        Mesh::with_texcoords(
            name,
            positions,
            normals,
            [lightmap_uvs, None],
            triangles,
            triangle_slots,
        )
    }

    /// [`Mesh::new`] with the asset's texture coordinates too: `uvs` is [lightmap UVs
    /// (TEXCOORD_1), texture coordinates (TEXCOORD_0)], each per vertex where given.
    pub fn with_texcoords(
        name: impl Into<String>,
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        uvs: [Option<Vec<Vec2>>; 2],
        triangles: Vec<[u32; 3]>,
        triangle_slots: Vec<u16>,
    ) -> Result<Mesh, String> {
        let name = name.into();
        let n = positions.len();
        if let Some((t, tri)) = triangles
            .iter()
            .enumerate()
            .find(|(_, tri)| tri.iter().any(|&i| i as usize >= n))
        {
            return Err(format!(
                "mesh '{name}': triangle {t} has index {:?} out of range (vertex count {n})",
                tri
            ));
        }
        if triangle_slots.len() != triangles.len() {
            return Err(format!(
                "mesh '{name}': one material slot per triangle required"
            ));
        }
        if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
            return Err(format!(
                "mesh '{name}': vertex {i} has a non-finite position"
            ));
        }
        for (uv, what) in uvs.iter().zip(["lightmap UV", "texture coordinate"]) {
            if uv.as_ref().is_some_and(|uv| uv.len() != n) {
                return Err(format!(
                    "mesh '{name}': {what} count differs from vertex count"
                ));
            }
        }
        let (positions, normals, [lightmap_uvs, texcoords], triangles) = match normals {
            Some(ns) if ns.len() == n && ns.iter().all(|v| v.is_finite()) => {
                let ns = ns
                    .into_iter()
                    .map(|v| v.try_normalize().unwrap_or(Vec3::Z))
                    .collect();
                (positions, ns, uvs, triangles)
            }
            _ => flat_shaded(&positions, &uvs, &triangles),
        };
        let slot_count = triangle_slots.iter().copied().max().map_or(1, |m| m + 1);
        Ok(Mesh {
            name,
            positions,
            normals,
            lightmap_uvs,
            texcoords,
            triangles,
            triangle_slots,
            slot_count,
        })
    }
}

/// Splits vertices per triangle corner and gives each its face normal (zero-area faces get
/// +Z; they are never hit and get no lightmap area).
type FlatMesh = (Vec<Vec3>, Vec<Vec3>, [Option<Vec<Vec2>>; 2], Vec<[u32; 3]>);

fn flat_shaded(
    positions: &[Vec3],
    uvs: &[Option<Vec<Vec2>>; 2],
    triangles: &[[u32; 3]],
) -> FlatMesh {
    let mut p = Vec::with_capacity(triangles.len() * 3);
    let mut n = Vec::with_capacity(triangles.len() * 3);
    let mut uv: [Option<Vec<Vec2>>; 2] = [0, 1].map(|k| {
        uvs[k]
            .as_ref()
            .map(|_| Vec::with_capacity(triangles.len() * 3))
    });
    let mut tris = Vec::with_capacity(triangles.len());
    for &[a, b, c] in triangles {
        let corners = [a, b, c].map(|i| positions[i as usize]);
        let face = (corners[1] - corners[0])
            .cross(corners[2] - corners[0])
            .try_normalize()
            .unwrap_or(Vec3::Z);
        let base = p.len() as u32;
        p.extend(corners);
        n.extend([face; 3]);
        for (out, src) in uv.iter_mut().zip(uvs) {
            if let (Some(out), Some(src)) = (out, src) {
                out.extend([a, b, c].map(|i| src[i as usize]));
            }
        }
        tris.push([base, base + 1, base + 2]);
    }
    (p, n, uv, tris)
}

/// A diffuse material. Emission makes every surface using it an area light (an emissive mesh).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    pub name: String,
    /// Diffuse reflectance per channel in [0, 1] (glTF baseColorFactor × mean of baseColorTexture).
    pub albedo: Vec3,
    /// Emitted luminance per channel in cd/m² (glTF emissiveFactor × emissive strength; the
    /// KHR_materials_emissive_strength spec gives the product in nits).
    pub emission: Vec3,
    /// Whether back faces emit and are lit too (glTF `doubleSided`).
    pub double_sided: bool,
    /// The asset's base-colour texture, kept to be shown (lit GLB, viewer), not baked: the
    /// bake reflects `albedo`, which holds the texture's mean. Not part of the protocol or
    /// the journal (a scene file brings its textures with it).
    #[serde(skip)]
    pub base_color_texture: Option<Arc<BaseColorTexture>>,
}

/// A material's base-colour image as the asset had it.
#[derive(Clone, PartialEq)]
pub struct BaseColorTexture {
    /// The encoded image (PNG or JPEG), bytes as in the asset.
    pub image: Vec<u8>,
    /// `image/png` or `image/jpeg`.
    pub mime_type: String,
    /// Mean linear RGB of the image: a surface shows albedo × texel / mean, which averages
    /// to the albedo it is baked with and follows albedo edits.
    pub mean: Vec3,
    /// The glTF sampler's wrap modes, S and T (10497 repeat, 33071 clamp, 33648 mirror).
    pub wrap: [u32; 2],
}

impl std::fmt::Debug for BaseColorTexture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BaseColorTexture")
            .field("bytes", &self.image.len())
            .field("mime_type", &self.mime_type)
            .field("mean", &self.mean)
            .field("wrap", &self.wrap)
            .finish()
    }
}

impl Material {
    /// A plain grey two-sided diffuse material.
    pub fn diffuse(name: impl Into<String>, albedo: Vec3) -> Material {
        Material {
            name: name.into(),
            albedo,
            emission: Vec3::ZERO,
            double_sided: true,
            base_color_texture: None,
        }
    }

    /// The glTF `baseColorFactor` that, times the texture, shows this material: the albedo
    /// over the texture's mean (per channel, at most 1 as glTF requires; a channel the
    /// texture lacks keeps the albedo).
    pub fn base_color_factor(&self) -> Vec3 {
        let Some(t) = &self.base_color_texture else {
            return self.albedo;
        };
        let f = |a: f32, m: f32| if m > 1e-6 { (a / m).min(1.0) } else { a };
        Vec3::new(
            f(self.albedo.x, t.mean.x),
            f(self.albedo.y, t.mean.y),
            f(self.albedo.z, t.mean.z),
        )
    }

    /// Whether surfaces with this material are light sources.
    pub fn is_emissive(&self) -> bool {
        self.emission.max_element() > 0.0
    }
}

/// An instance of a mesh placed in the world.
#[derive(Clone, Debug)]
pub struct Object {
    pub name: String,
    pub mesh: MeshId,
    /// Where the object is, as scale, rotation and translation: what the server reports and
    /// an edit gives. The truth the matrix is made from.
    pub placement: Transform,
    /// Object-to-world transform, always `placement.to_affine()` ([`Object::place`]). Edits
    /// move objects rigidly; a non-uniform scale can come from the asset (glTF node scale).
    pub transform: Affine3A,
    /// Material for each slot of the mesh.
    pub materials: Vec<MaterialId>,
    /// Whether the object gets lightmap texels (it still casts shadows and bounces light
    /// either way).
    pub receives_lightmap: bool,
}

impl Object {
    /// An object at `placement`.
    pub fn placed(
        name: String,
        mesh: MeshId,
        placement: Transform,
        materials: Vec<MaterialId>,
        receives_lightmap: bool,
    ) -> Object {
        Object {
            name,
            mesh,
            placement,
            transform: placement.to_affine(),
            materials,
            receives_lightmap,
        }
    }

    /// Moves the object to `placement` (its matrix follows).
    pub fn place(&mut self, placement: Transform) {
        self.placement = placement;
        self.transform = placement.to_affine();
    }
}

/// One version of the whole scene. Cheap to clone: maps are shared until an edit touches them.
#[derive(Clone, Debug)]
pub struct SceneState {
    pub epoch: EpochId,
    pub meshes: Arc<BTreeMap<MeshId, Arc<Mesh>>>,
    pub materials: Arc<BTreeMap<MaterialId, Arc<Material>>>,
    pub objects: Arc<BTreeMap<ObjectId, Arc<Object>>>,
    pub lights: Arc<BTreeMap<LightId, Arc<Light>>>,
}

/// An axis-aligned box in world space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: Vec3,
    pub max: Vec3,
}

impl Bounds {
    pub const EMPTY: Bounds = Bounds {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    pub fn is_empty(&self) -> bool {
        self.min.x > self.max.x
    }

    pub fn include(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    pub fn union(&self, o: &Bounds) -> Bounds {
        Bounds {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
        }
    }

    pub fn diagonal(&self) -> Vec3 {
        if self.is_empty() {
            Vec3::ZERO
        } else {
            self.max - self.min
        }
    }
}

impl SceneState {
    /// An empty scene at epoch 0.
    pub fn empty() -> SceneState {
        SceneState {
            epoch: EpochId(0),
            meshes: Arc::default(),
            materials: Arc::default(),
            objects: Arc::default(),
            lights: Arc::default(),
        }
    }

    /// World-space bounds of one object.
    pub fn object_bounds(&self, id: ObjectId) -> Option<Bounds> {
        let object = self.objects.get(&id)?;
        let mesh = self.meshes.get(&object.mesh)?;
        let mut b = Bounds::EMPTY;
        for &p in &mesh.positions {
            b.include(object.transform.transform_point3(p));
        }
        Some(b)
    }

    /// World-space bounds of all geometry.
    pub fn bounds(&self) -> Bounds {
        self.objects
            .keys()
            .filter_map(|&id| self.object_bounds(id))
            .fold(Bounds::EMPTY, |a, b| a.union(&b))
    }

    /// Total triangle count over all object instances.
    pub fn triangle_count(&self) -> usize {
        self.objects
            .values()
            .filter_map(|o| self.meshes.get(&o.mesh))
            .map(|m| m.triangles.len())
            .sum()
    }

    /// The world-space corners of triangle `t` of object `id`, None if either is absent.
    pub fn world_triangle(&self, id: ObjectId, t: u32) -> Option<[Vec3; 3]> {
        let object = self.objects.get(&id)?;
        let mesh = self.meshes.get(&object.mesh)?;
        if t as usize >= mesh.triangles.len() {
            return None;
        }
        Some(
            mesh.triangle_positions(t as usize)
                .map(|p| object.transform.transform_point3(p)),
        )
    }

    /// The material of triangle `t` of `object`.
    pub fn triangle_material(&self, object: &Object, t: usize) -> Option<&Arc<Material>> {
        let mesh = self.meshes.get(&object.mesh)?;
        let slot = *mesh.triangle_slots.get(t)? as usize;
        self.materials.get(object.materials.get(slot)?)
    }

    /// Emissive surfaces as lights: one entry per object that uses an emissive material, with
    /// its luminous flux Φ = π·L·A per channel (Lambertian emitter, one side unless
    /// double-sided).
    pub fn emissive_surfaces(&self) -> Vec<EmissiveSurface> {
        let mut out = Vec::new();
        for (&id, object) in self.objects.iter() {
            let Some(mesh) = self.meshes.get(&object.mesh) else {
                continue;
            };
            let mut flux = Vec3::ZERO;
            let mut area = 0.0;
            for t in 0..mesh.triangles.len() {
                let Some(m) = self.triangle_material(object, t) else {
                    continue;
                };
                if !m.is_emissive() {
                    continue;
                }
                let [a, b, c] = mesh
                    .triangle_positions(t)
                    .map(|p| object.transform.transform_point3(p));
                let tri_area = 0.5 * (b - a).cross(c - a).length();
                let sides = if m.double_sided { 2.0 } else { 1.0 };
                area += tri_area;
                flux += std::f32::consts::PI * m.emission * tri_area * sides;
            }
            if area > 0.0 {
                out.push(EmissiveSurface {
                    object: id,
                    area,
                    flux_rgb: flux,
                });
            }
        }
        out
    }
}

/// An object with emissive triangles, seen as an area light.
#[derive(Clone, Debug, Serialize)]
pub struct EmissiveSurface {
    pub object: ObjectId,
    /// Emitting area in m² (world space).
    pub area: f32,
    /// Luminous flux per channel in lm.
    pub flux_rgb: Vec3,
}

/// Photometric luminance weights of linear Rec.709 RGB (for reporting one flux number per light).
pub const LUMINANCE_WEIGHTS: Vec3 = Vec3::new(0.2126, 0.7152, 0.0722);

/// The scene and its edit history: the current [`SceneState`] and how to make the next one.
#[derive(Clone, Debug)]
pub struct Scene {
    current: Arc<SceneState>,
    next_ids: NextIds,
}

#[derive(Clone, Debug, Default)]
struct NextIds {
    mesh: u32,
    material: u32,
    object: u32,
    light: u32,
}

impl Scene {
    /// Wraps a state built by an importer or a demo generator as epoch 0.
    pub fn from_state(mut state: SceneState) -> Scene {
        state.epoch = EpochId(0);
        let next = |keys: Vec<u32>| keys.into_iter().max().map_or(0, |m| m + 1);
        let next_ids = NextIds {
            mesh: next(state.meshes.keys().map(|k| k.0).collect()),
            material: next(state.materials.keys().map(|k| k.0).collect()),
            object: next(state.objects.keys().map(|k| k.0).collect()),
            light: next(state.lights.keys().map(|k| k.0).collect()),
        };
        Scene {
            current: Arc::new(state),
            next_ids,
        }
    }

    /// The current scene state.
    pub fn current(&self) -> &Arc<SceneState> {
        &self.current
    }

    /// Validates and applies an edit. On success the scene moves to a new epoch and the
    /// previous state is returned untouched to whoever still holds it; on failure nothing changes.
    pub fn apply(&mut self, edit: &Edit) -> Result<Arc<SceneState>, EditError> {
        let edit = &edit.resolved(&self.current)?;
        edit.check(&self.current)?;
        let mut next = (*self.current).clone();
        next.epoch = EpochId(self.current.epoch.0 + 1);
        edit::apply_validated(edit, &mut next, &mut self.next_ids);
        self.current = Arc::new(next);
        Ok(self.current.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mesh without normals gets flat ones: the corners of a cube's faces are not smoothed.
    #[test]
    fn missing_normals_become_flat() {
        let p = vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z];
        let tris = vec![[0, 2, 1], [0, 1, 3]];
        let m = Mesh::new("corner", p, None, None, tris, vec![0, 0]).unwrap();
        assert_eq!(m.positions.len(), 6);
        assert_eq!(m.normals[0], Vec3::NEG_Z);
        assert_eq!(m.normals[3], Vec3::NEG_Y);
        assert_eq!(m.triangle_positions(1), [Vec3::ZERO, Vec3::X, Vec3::Z]);
    }
}
