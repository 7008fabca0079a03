//! Scene edits: a typed enum (the JSON form is what the server takes and the journal stores),
//! validated against the current state before anything changes. A rejected edit names the
//! offending field and leaves the scene as it was.
//!
//! One concept: the edit set and its validation, one function per edit kind beside the
//! enum.

use super::light::{polygon_area, Aperture, EmissionProfile, Intensity, Light};
use super::{LightId, Material, MaterialId, Mesh, MeshId, NextIds, Object, ObjectId, SceneState};
use glam::{Affine3A, Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Largest coordinate accepted anywhere (metres): 10,000 km. Beyond this f32 positions cannot
/// resolve millimetres and the scene is almost certainly in the wrong unit.
pub const MAX_COORDINATE: f32 = 1.0e7;
/// Largest mesh one edit may add.
pub const MAX_MESH_VERTICES: usize = 4_000_000;
pub const MAX_MESH_TRIANGLES: usize = 4_000_000;
/// Largest luminous intensity (cd), flux (lm) or illuminance (lx) accepted.
pub const MAX_INTENSITY: f32 = 1.0e12;

/// An object-to-world placement: translation, unit-quaternion rotation (x, y, z, w) and scale,
/// applied as in glTF (T · R · S).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transform {
    pub translation: [f32; 3],
    #[serde(default = "identity_rotation")]
    pub rotation: [f32; 4],
    #[serde(default = "unit_scale")]
    pub scale: [f32; 3],
}

fn identity_rotation() -> [f32; 4] {
    [0.0, 0.0, 0.0, 1.0]
}

fn unit_scale() -> [f32; 3] {
    [1.0; 3]
}

impl Transform {
    /// The placement of a matrix: its scale, rotation and translation, decomposed. The matrix
    /// an object is placed with is then [`Transform::to_affine`] of this, so that the TRS the
    /// server reports moves it back to the very same bits.
    pub fn from_affine(a: &Affine3A) -> Transform {
        let (scale, rotation, translation) = a.to_scale_rotation_translation();
        Transform {
            translation: translation.to_array(),
            rotation: rotation.to_array(),
            scale: scale.to_array(),
        }
    }

    pub fn to_affine(&self) -> Affine3A {
        Affine3A::from_scale_rotation_translation(
            Vec3::from(self.scale),
            Quat::from_array(self.rotation).normalize(),
            Vec3::from(self.translation),
        )
    }
}

/// What an edit names: an id, or a name (a glTF node name, a light's or material's name),
/// which must name exactly one. Names resolve against the scene the edit applies to, so a
/// journal of named edits replays to the same ids.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Ref<I> {
    Id(I),
    Name(String),
}

impl<I> From<I> for Ref<I> {
    fn from(id: I) -> Ref<I> {
        Ref::Id(id)
    }
}

impl<I: Copy> Ref<I> {
    /// The id of a resolved reference ([`Edit::resolved`] leaves no name; only resolved edits
    /// are checked and applied).
    fn id(&self) -> I {
        match self {
            Ref::Id(i) => *i,
            Ref::Name(n) => unreachable!("'{n}' is resolved before the edit is checked"),
        }
    }
}

/// A change to a scene, as a DCC plugin or an edit log sends it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "edit", rename_all = "snake_case", deny_unknown_fields)]
pub enum Edit {
    /// Adds triangle geometry that objects can then instance.
    AddMesh {
        name: String,
        positions: Vec<[f32; 3]>,
        /// Three vertex indices per triangle.
        indices: Vec<u32>,
        #[serde(default)]
        normals: Option<Vec<[f32; 3]>>,
        #[serde(default)]
        lightmap_uvs: Option<Vec<[f32; 2]>>,
    },
    AddMaterial {
        material: Material,
    },
    ChangeMaterial {
        material: Ref<MaterialId>,
        change: MaterialChange,
    },
    AddObject {
        name: String,
        mesh: Ref<MeshId>,
        transform: Transform,
        /// One material per mesh slot.
        materials: Vec<Ref<MaterialId>>,
        #[serde(default = "yes")]
        receives_lightmap: bool,
    },
    RemoveObject {
        object: Ref<ObjectId>,
    },
    MoveObject {
        object: Ref<ObjectId>,
        transform: Transform,
    },
    SetObjectMaterial {
        object: Ref<ObjectId>,
        slot: u16,
        material: Ref<MaterialId>,
    },
    AddLight {
        light: Light,
    },
    RemoveLight {
        light: Ref<LightId>,
    },
    ModifyLight {
        light: Ref<LightId>,
        change: LightChange,
    },
}

fn yes() -> bool {
    true
}

/// The parts of a light an edit may change; absent fields stay as they are.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightChange {
    pub position: Option<Vec3>,
    pub rotation: Option<Quat>,
    pub aperture: Option<Aperture>,
    pub profile: Option<EmissionProfile>,
    pub intensity: Option<Intensity>,
    pub color: Option<Vec3>,
    /// The light's KHR_lights_punctual range: a number (m) sets it, `"none"` takes it away.
    #[serde(default)]
    pub range: Option<RangeChange>,
}

/// A change of a light's range.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RangeChange {
    /// The light reaches this far (m).
    Set(f32),
    /// The light reaches everywhere.
    Clear(NoRange),
}

/// The word `"none"`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoRange {
    None,
}

impl LightChange {
    /// True when only intensity and/or colour change: existing paths can be rescaled.
    pub fn is_intensity_only(&self) -> bool {
        self.position.is_none()
            && self.rotation.is_none()
            && self.aperture.is_none()
            && self.profile.is_none()
            && self.range.is_none()
    }
}

/// The parts of a material an edit may change; absent fields stay as they are.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialChange {
    pub albedo: Option<Vec3>,
    pub emission: Option<Vec3>,
    pub double_sided: Option<bool>,
}

/// Why an edit was rejected: the field (a dotted path into the edit) and what is wrong.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct EditError {
    pub field: String,
    pub message: String,
    /// Whether the edit names an id the scene does not have (as opposed to a bad value):
    /// clients tell the two apart (the server's `unknown_id` and `invalid_edit` codes).
    pub unknown_id: bool,
}

fn bad(field: impl Into<String>, message: impl Into<String>) -> EditError {
    EditError {
        field: field.into(),
        message: message.into(),
        unknown_id: false,
    }
}

fn unknown(field: impl Into<String>, message: impl Into<String>) -> EditError {
    EditError {
        unknown_id: true,
        ..bad(field, message)
    }
}

fn check_vec3(field: &str, v: Vec3, min: f32, max: f32) -> Result<(), EditError> {
    for (c, x) in ["x", "y", "z"].iter().zip(v.to_array()) {
        if !x.is_finite() {
            return Err(bad(
                format!("{field}.{c}"),
                format!("{x} is not a finite number"),
            ));
        }
        if x < min || x > max {
            return Err(bad(
                format!("{field}.{c}"),
                format!("{x} is outside {min}..{max}"),
            ));
        }
    }
    Ok(())
}

fn check_scalar(field: &str, x: f32, min: f32, max: f32) -> Result<(), EditError> {
    if !x.is_finite() {
        return Err(bad(field, format!("{x} is not a finite number")));
    }
    if x < min || x > max {
        return Err(bad(field, format!("{x} is outside {min}..{max}")));
    }
    Ok(())
}

fn check_rotation(field: &str, q: Quat) -> Result<(), EditError> {
    let a = q.to_array();
    if a.iter().any(|x| !x.is_finite()) {
        return Err(bad(field, "rotation has a non-finite component"));
    }
    let len = q.length();
    if (len - 1.0).abs() > 1e-3 {
        return Err(bad(
            field,
            format!("rotation must be a unit quaternion (length {len})"),
        ));
    }
    Ok(())
}

fn check_transform(field: &str, t: &Transform) -> Result<(), EditError> {
    check_vec3(
        &format!("{field}.translation"),
        Vec3::from(t.translation),
        -MAX_COORDINATE,
        MAX_COORDINATE,
    )?;
    check_rotation(&format!("{field}.rotation"), Quat::from_array(t.rotation))?;
    let s = Vec3::from(t.scale);
    check_vec3(&format!("{field}.scale"), s, -1e6, 1e6)?;
    if s.abs().min_element() < 1e-6 {
        return Err(bad(
            format!("{field}.scale"),
            "scale must not be zero on any axis",
        ));
    }
    Ok(())
}

fn check_material(field: &str, m: &Material) -> Result<(), EditError> {
    check_vec3(&format!("{field}.albedo"), m.albedo, 0.0, 1.0)?;
    check_vec3(&format!("{field}.emission"), m.emission, 0.0, MAX_INTENSITY)
}

/// Checks a whole light: every float finite and in range, units that fit the aperture.
pub fn check_light(field: &str, l: &Light) -> Result<(), EditError> {
    check_vec3(
        &format!("{field}.position"),
        l.position,
        -MAX_COORDINATE,
        MAX_COORDINATE,
    )?;
    check_rotation(&format!("{field}.rotation"), l.rotation)?;
    check_aperture(&format!("{field}.aperture"), &l.aperture)?;
    check_profile(&format!("{field}.profile"), &l.profile)?;
    check_intensity(&format!("{field}.intensity"), &l.intensity, &l.aperture)?;
    check_vec3(&format!("{field}.color"), l.color, 0.0, 1e3)?;
    if let Some(r) = l.range {
        if !matches!(l.aperture, Aperture::Point | Aperture::Sphere { .. }) {
            return Err(bad(
                format!("{field}.range"),
                "range applies to point and spot lights (aperture point or sphere) only",
            ));
        }
        check_scalar(&format!("{field}.range"), r, 1e-6, MAX_COORDINATE)?;
    }
    Ok(())
}

fn check_aperture(field: &str, a: &Aperture) -> Result<(), EditError> {
    let max = MAX_COORDINATE;
    match a {
        Aperture::Point => Ok(()),
        Aperture::Sphere { radius } | Aperture::Disk { radius } => {
            check_scalar(&format!("{field}.radius"), *radius, 0.0, max)
        }
        Aperture::Rectangle { width, height } => {
            check_scalar(&format!("{field}.width"), *width, 0.0, max)?;
            check_scalar(&format!("{field}.height"), *height, 0.0, max)
        }
        Aperture::Polygon { vertices } => {
            if vertices.len() < 3 || vertices.len() > 256 {
                return Err(bad(
                    format!("{field}.vertices"),
                    format!("a polygon needs 3 to 256 vertices, got {}", vertices.len()),
                ));
            }
            for (i, v) in vertices.iter().enumerate() {
                if !v.is_finite() || v.abs().max_element() > max {
                    return Err(bad(
                        format!("{field}.vertices[{i}]"),
                        "vertex is not finite or out of range",
                    ));
                }
            }
            if !polygon_area(vertices).is_finite() {
                return Err(bad(
                    format!("{field}.vertices"),
                    "polygon area is not finite",
                ));
            }
            Ok(())
        }
        Aperture::Directional { angular_radius } => check_scalar(
            &format!("{field}.angular_radius"),
            *angular_radius,
            0.0,
            0.5,
        ),
    }
}

fn check_profile(field: &str, p: &EmissionProfile) -> Result<(), EditError> {
    match p {
        EmissionProfile::Isotropic | EmissionProfile::Lambertian => Ok(()),
        EmissionProfile::Spot {
            inner_cone,
            outer_cone,
        } => {
            let half_pi = std::f32::consts::FRAC_PI_2;
            check_scalar(&format!("{field}.outer_cone"), *outer_cone, 1e-4, half_pi)?;
            check_scalar(
                &format!("{field}.inner_cone"),
                *inner_cone,
                0.0,
                *outer_cone,
            )
        }
        EmissionProfile::Photometric(t) => {
            t.validate().map_err(|m| bad(format!("{field}.table"), m))
        }
    }
}

fn check_intensity(field: &str, i: &Intensity, a: &Aperture) -> Result<(), EditError> {
    let directional = matches!(a, Aperture::Directional { .. });
    match (i, directional) {
        (Intensity::Lux(_), false) => {
            return Err(bad(
                field,
                "lux is only for directional lights; use candela or lumens",
            ))
        }
        (Intensity::Candela(_) | Intensity::Lumens(_), true) => {
            return Err(bad(
                field,
                "a directional light's intensity is given in lux",
            ))
        }
        _ => {}
    }
    check_scalar(field, i.value(), 0.0, MAX_INTENSITY)
}

fn object<'a>(
    state: &'a SceneState,
    field: &str,
    id: ObjectId,
) -> Result<&'a Arc<Object>, EditError> {
    state
        .objects
        .get(&id)
        .ok_or_else(|| unknown(field, format!("no object with id {id}")))
}

fn material_exists(state: &SceneState, field: &str, id: MaterialId) -> Result<(), EditError> {
    if state.materials.contains_key(&id) {
        Ok(())
    } else {
        Err(unknown(field, format!("no material with id {id}")))
    }
}

/// The one id of `kind` whose name is `name` among `named` (id, name) pairs.
fn named<I: Copy + std::fmt::Display>(
    field: &str,
    kind: &str,
    name: &str,
    named: impl Iterator<Item = (I, String)>,
) -> Result<I, EditError> {
    let ids: Vec<I> = named.filter(|(_, n)| n == name).map(|(i, _)| i).collect();
    match ids[..] {
        [id] => Ok(id),
        [] => Err(unknown(field, format!("no {kind} is named '{name}'"))),
        _ => Err(bad(
            field,
            format!(
                "{} {kind}s are named '{name}' (ids {}); address one by id",
                ids.len(),
                ids.iter()
                    .map(|i| i.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

fn resolve_object(
    state: &SceneState,
    field: &str,
    r: &Ref<ObjectId>,
) -> Result<Ref<ObjectId>, EditError> {
    Ok(Ref::Id(match r {
        Ref::Id(i) => *i,
        Ref::Name(n) => named(
            field,
            "object",
            n,
            state.objects.iter().map(|(k, o)| (*k, o.name.clone())),
        )?,
    }))
}

fn resolve_light(
    state: &SceneState,
    field: &str,
    r: &Ref<LightId>,
) -> Result<Ref<LightId>, EditError> {
    Ok(Ref::Id(match r {
        Ref::Id(i) => *i,
        Ref::Name(n) => named(
            field,
            "light",
            n,
            state.lights.iter().map(|(k, l)| (*k, l.name.clone())),
        )?,
    }))
}

fn resolve_material(
    state: &SceneState,
    field: &str,
    r: &Ref<MaterialId>,
) -> Result<Ref<MaterialId>, EditError> {
    Ok(Ref::Id(match r {
        Ref::Id(i) => *i,
        Ref::Name(n) => named(
            field,
            "material",
            n,
            state.materials.iter().map(|(k, m)| (*k, m.name.clone())),
        )?,
    }))
}

fn resolve_mesh(
    state: &SceneState,
    field: &str,
    r: &Ref<MeshId>,
) -> Result<Ref<MeshId>, EditError> {
    Ok(Ref::Id(match r {
        Ref::Id(i) => *i,
        Ref::Name(n) => named(
            field,
            "mesh",
            n,
            state.meshes.iter().map(|(k, m)| (*k, m.name.clone())),
        )?,
    }))
}

impl Edit {
    /// The edit with every name replaced by the id it names in `state`; an unknown name is
    /// an `unknown_id` error, one that names several is refused with their ids.
    pub fn resolved(&self, state: &SceneState) -> Result<Edit, EditError> {
        let mut e = self.clone();
        match &mut e {
            Edit::ChangeMaterial { material, .. } => {
                *material = resolve_material(state, "material", material)?
            }
            Edit::AddObject {
                mesh, materials, ..
            } => {
                *mesh = resolve_mesh(state, "mesh", mesh)?;
                for (i, m) in materials.iter_mut().enumerate() {
                    *m = resolve_material(state, &format!("materials[{i}]"), m)?;
                }
            }
            Edit::RemoveObject { object } | Edit::MoveObject { object, .. } => {
                *object = resolve_object(state, "object", object)?
            }
            Edit::SetObjectMaterial {
                object, material, ..
            } => {
                *object = resolve_object(state, "object", object)?;
                *material = resolve_material(state, "material", material)?;
            }
            Edit::RemoveLight { light } | Edit::ModifyLight { light, .. } => {
                *light = resolve_light(state, "light", light)?
            }
            Edit::AddMesh { .. } | Edit::AddMaterial { .. } | Edit::AddLight { .. } => {}
        }
        Ok(e)
    }

    /// Checks the edit against `state` without changing anything (names included).
    pub fn validate(&self, state: &SceneState) -> Result<(), EditError> {
        self.resolved(state)?.check(state)
    }

    /// [`Edit::validate`] of an edit [resolved](Edit::resolved) against `state`.
    pub(super) fn check(&self, state: &SceneState) -> Result<(), EditError> {
        match self {
            Edit::AddMesh {
                positions,
                indices,
                normals,
                lightmap_uvs,
                ..
            } => {
                if positions.len() > MAX_MESH_VERTICES {
                    return Err(bad(
                        "positions",
                        format!(
                            "{} vertices exceed the limit of {MAX_MESH_VERTICES}",
                            positions.len()
                        ),
                    ));
                }
                if indices.len() % 3 != 0 {
                    return Err(bad(
                        "indices",
                        format!("length {} is not a multiple of 3", indices.len()),
                    ));
                }
                if indices.len() / 3 > MAX_MESH_TRIANGLES {
                    return Err(bad(
                        "indices",
                        format!(
                            "{} triangles exceed the limit of {MAX_MESH_TRIANGLES}",
                            indices.len() / 3
                        ),
                    ));
                }
                if let Some(i) = positions
                    .iter()
                    .position(|p| p.iter().any(|x| !x.is_finite() || x.abs() > MAX_COORDINATE))
                {
                    return Err(bad(
                        format!("positions[{i}]"),
                        "position is not finite or out of range",
                    ));
                }
                if let Some(i) = indices.iter().position(|&i| i as usize >= positions.len()) {
                    return Err(bad(
                        format!("indices[{i}]"),
                        format!(
                            "index {} out of range (vertex count {})",
                            indices[i],
                            positions.len()
                        ),
                    ));
                }
                if let Some(ns) = normals {
                    if ns.len() != positions.len() {
                        return Err(bad("normals", "one normal per vertex required"));
                    }
                    if let Some(i) = ns.iter().position(|n| n.iter().any(|x| !x.is_finite())) {
                        return Err(bad(format!("normals[{i}]"), "normal is not finite"));
                    }
                }
                if let Some(uvs) = lightmap_uvs {
                    if uvs.len() != positions.len() {
                        return Err(bad("lightmap_uvs", "one UV per vertex required"));
                    }
                    if let Some(i) = uvs.iter().position(|n| n.iter().any(|x| !x.is_finite())) {
                        return Err(bad(format!("lightmap_uvs[{i}]"), "UV is not finite"));
                    }
                }
                Ok(())
            }
            Edit::AddMaterial { material } => check_material("material", material),
            Edit::ChangeMaterial { material, change } => {
                material_exists(state, "material", material.id())?;
                if let Some(a) = change.albedo {
                    check_vec3("change.albedo", a, 0.0, 1.0)?;
                }
                if let Some(e) = change.emission {
                    check_vec3("change.emission", e, 0.0, MAX_INTENSITY)?;
                }
                Ok(())
            }
            Edit::AddObject {
                mesh,
                transform,
                materials,
                ..
            } => {
                let mesh = mesh.id();
                let m = state
                    .meshes
                    .get(&mesh)
                    .ok_or_else(|| unknown("mesh", format!("no mesh with id {mesh}")))?;
                check_transform("transform", transform)?;
                if materials.len() != m.slot_count as usize {
                    return Err(bad(
                        "materials",
                        format!(
                            "mesh {mesh} has {} material slots, got {} materials",
                            m.slot_count,
                            materials.len()
                        ),
                    ));
                }
                for (i, id) in materials.iter().enumerate() {
                    material_exists(state, &format!("materials[{i}]"), id.id())?;
                }
                Ok(())
            }
            Edit::RemoveObject { object: id } => object(state, "object", id.id()).map(|_| ()),
            Edit::MoveObject {
                object: id,
                transform,
            } => {
                object(state, "object", id.id())?;
                check_transform("transform", transform)
            }
            Edit::SetObjectMaterial {
                object: id,
                slot,
                material,
            } => {
                let id = id.id();
                let o = object(state, "object", id)?;
                if *slot as usize >= o.materials.len() {
                    return Err(bad(
                        "slot",
                        format!("object {id} has {} material slots", o.materials.len()),
                    ));
                }
                material_exists(state, "material", material.id())
            }
            Edit::AddLight { light } => check_light("light", light),
            Edit::RemoveLight { light } => {
                let light = light.id();
                if state.lights.contains_key(&light) {
                    Ok(())
                } else {
                    Err(unknown("light", format!("no light with id {light}")))
                }
            }
            Edit::ModifyLight { light, change } => {
                let light = light.id();
                let current = state
                    .lights
                    .get(&light)
                    .ok_or_else(|| unknown("light", format!("no light with id {light}")))?;
                let changed = modified_light(current, change);
                check_light("change", &changed)
            }
        }
    }
}

fn modified_light(current: &Light, change: &LightChange) -> Light {
    let mut l = current.clone();
    if let Some(p) = change.position {
        l.position = p;
    }
    if let Some(r) = change.rotation {
        l.rotation = r;
    }
    if let Some(a) = &change.aperture {
        l.aperture = a.clone();
    }
    if let Some(p) = &change.profile {
        l.profile = p.clone();
    }
    if let Some(i) = change.intensity {
        l.intensity = i;
    }
    if let Some(c) = change.color {
        l.color = c;
    }
    match change.range {
        Some(RangeChange::Set(r)) => l.range = Some(r),
        Some(RangeChange::Clear(_)) => l.range = None,
        None => {}
    }
    l
}

/// Applies a resolved edit that [`Edit::check`] accepted. Touches only the maps the edit concerns,
/// so every other part stays shared with the previous epoch.
pub(super) fn apply_validated(edit: &Edit, state: &mut SceneState, ids: &mut NextIds) {
    match edit {
        Edit::AddMesh {
            name,
            positions,
            indices,
            normals,
            lightmap_uvs,
        } => {
            let triangles: Vec<[u32; 3]> = indices
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            let slots = vec![0; triangles.len()];
            let mesh = Mesh::new(
                name.clone(),
                positions.iter().map(|&p| Vec3::from(p)).collect(),
                normals
                    .as_ref()
                    .map(|ns| ns.iter().map(|&n| Vec3::from(n)).collect()),
                lightmap_uvs
                    .as_ref()
                    .map(|uv| uv.iter().map(|&u| Vec2::from(u)).collect()),
                triangles,
                slots,
            )
            .expect("validated mesh");
            let id = MeshId(ids.mesh);
            ids.mesh += 1;
            Arc::make_mut(&mut state.meshes).insert(id, Arc::new(mesh));
        }
        Edit::AddMaterial { material } => {
            let id = MaterialId(ids.material);
            ids.material += 1;
            Arc::make_mut(&mut state.materials).insert(id, Arc::new(material.clone()));
        }
        Edit::ChangeMaterial { material, change } => {
            let materials = Arc::make_mut(&mut state.materials);
            let m = Arc::make_mut(materials.get_mut(&material.id()).expect("validated"));
            if let Some(a) = change.albedo {
                m.albedo = a;
            }
            if let Some(e) = change.emission {
                m.emission = e;
            }
            if let Some(d) = change.double_sided {
                m.double_sided = d;
            }
        }
        Edit::AddObject {
            name,
            mesh,
            transform,
            materials,
            receives_lightmap,
        } => {
            let id = ObjectId(ids.object);
            ids.object += 1;
            Arc::make_mut(&mut state.objects).insert(
                id,
                Arc::new(Object::placed(
                    name.clone(),
                    mesh.id(),
                    *transform,
                    materials.iter().map(Ref::id).collect(),
                    *receives_lightmap,
                )),
            );
        }
        Edit::RemoveObject { object } => {
            Arc::make_mut(&mut state.objects).remove(&object.id());
        }
        Edit::MoveObject { object, transform } => {
            let objects = Arc::make_mut(&mut state.objects);
            Arc::make_mut(objects.get_mut(&object.id()).expect("validated")).place(*transform);
        }
        Edit::SetObjectMaterial {
            object,
            slot,
            material,
        } => {
            let objects = Arc::make_mut(&mut state.objects);
            Arc::make_mut(objects.get_mut(&object.id()).expect("validated")).materials
                [*slot as usize] = material.id();
        }
        Edit::AddLight { light } => {
            let id = LightId(ids.light);
            ids.light += 1;
            let mut l = light.clone();
            l.rotation = l.rotation.normalize();
            Arc::make_mut(&mut state.lights).insert(id, Arc::new(l));
        }
        Edit::RemoveLight { light } => {
            Arc::make_mut(&mut state.lights).remove(&light.id());
        }
        Edit::ModifyLight { light, change } => {
            let lights = Arc::make_mut(&mut state.lights);
            let slot = lights.get_mut(&light.id()).expect("validated");
            let mut l = modified_light(slot, change);
            if change.rotation.is_some() {
                // Only a new rotation is normalized: renormalizing the stored one would
                // change its bits and make an intensity edit look like a re-aim.
                l.rotation = l.rotation.normalize();
            }
            *slot = Arc::new(l);
        }
    }
}
