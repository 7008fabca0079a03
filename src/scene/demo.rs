//! Demo scenes built in code: `cornell` (the classic box), `furnace` (a closed sphere with a
//! point light at its centre: an analytic case), `warehouse` (a generator for scaling
//! benchmarks) and `office` (rooms with doorways off a corridor: the locality benchmark).
//! All are in metres, +Y up.
//!
//! One concept: the built-in scenes, mostly geometry written out.

use super::light::{Aperture, EmissionProfile, Intensity, Light};
use super::{Material, MaterialId, Mesh, MeshId, Object, ObjectId, Scene, SceneState};
use glam::{Affine3A, Quat, Vec2, Vec3};
use std::sync::Arc;

/// The names `--demo` accepts.
pub const DEMO_NAMES: [&str; 5] = ["cornell", "furnace", "warehouse", "office", "penumbra"];

/// A demo name or size that does not make a scene.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DemoError {
    #[error("unknown demo scene '{0}'; choose one of {names}", names = DEMO_NAMES.join(", "))]
    Unknown(String),
    #[error("{demo} {what} must be {range}, got {got}")]
    Size {
        demo: &'static str,
        what: &'static str,
        range: &'static str,
        got: f32,
    },
}

/// Builds a demo by name (cornell, furnace, warehouse, office, penumbra: the exact penumbra
/// of [`super::penumbra`]); `size` is the warehouse's scale (1 = a few thousand triangles,
/// 60 ≈ one million), the furnace sphere's radius in metres and the office's room count.
pub fn build(name: &str, size: Option<f32>) -> Result<Scene, DemoError> {
    match name {
        "cornell" => Ok(cornell()),
        "furnace" => Ok(furnace(size.unwrap_or(1.0), 0.5, 100.0)),
        "warehouse" => {
            let s = size.unwrap_or(4.0);
            if !(s.is_finite() && (1.0..=200.0).contains(&s)) {
                return Err(DemoError::Size {
                    demo: "warehouse",
                    what: "size",
                    range: "1..200",
                    got: s,
                });
            }
            Ok(warehouse(s.round() as u32))
        }
        "office" => {
            let s = size.unwrap_or(8.0);
            if !(s.is_finite() && (2.0..=64.0).contains(&s)) {
                return Err(DemoError::Size {
                    demo: "office",
                    what: "room count",
                    range: "2..64",
                    got: s,
                });
            }
            Ok(office(s.round() as u32 / 2 * 2))
        }
        "penumbra" => Ok(super::penumbra::scene(super::penumbra::Occluder::Plate)),
        other => Err(DemoError::Unknown(other.to_string())),
    }
}

/// Incrementally builds a [`SceneState`].
#[derive(Default)]
pub struct SceneBuilder {
    state: Option<SceneState>,
}

impl SceneBuilder {
    fn state(&mut self) -> &mut SceneState {
        self.state.get_or_insert_with(SceneState::empty)
    }

    pub fn material(&mut self, m: Material) -> MaterialId {
        let s = self.state();
        let id = MaterialId(s.materials.len() as u32);
        Arc::make_mut(&mut s.materials).insert(id, Arc::new(m));
        id
    }

    pub fn mesh(&mut self, m: Mesh) -> MeshId {
        let s = self.state();
        let id = MeshId(s.meshes.len() as u32);
        Arc::make_mut(&mut s.meshes).insert(id, Arc::new(m));
        id
    }

    pub fn object(
        &mut self,
        name: impl Into<String>,
        mesh: MeshId,
        transform: Affine3A,
        materials: Vec<MaterialId>,
    ) -> ObjectId {
        let s = self.state();
        let id = ObjectId(s.objects.len() as u32);
        Arc::make_mut(&mut s.objects).insert(
            id,
            Arc::new(Object::placed(
                name.into(),
                mesh,
                super::Transform::from_affine(&transform),
                materials,
                true,
            )),
        );
        id
    }

    /// A square floor named "floor", `side` m across, centred on the origin at y = 0 and
    /// facing up, of `material`.
    pub fn floor(&mut self, side: f32, material: MaterialId) -> ObjectId {
        let h = 0.5 * side;
        let mesh = self.mesh(quad_mesh(
            "floor",
            Vec3::new(-h, 0.0, h),
            Vec3::new(side, 0.0, 0.0),
            Vec3::new(0.0, 0.0, -side),
        ));
        self.object("floor", mesh, Affine3A::IDENTITY, vec![material])
    }

    pub fn light(&mut self, l: Light) {
        let s = self.state();
        let id = super::LightId(s.lights.len() as u32);
        Arc::make_mut(&mut s.lights).insert(id, Arc::new(l));
    }

    pub fn finish(mut self) -> Scene {
        Scene::from_state(self.state().clone())
    }
}

/// A planar quad mesh with corners `o`, `o+u`, `o+u+v`, `o+v`, facing `u × v`.
pub fn quad_mesh(name: &str, o: Vec3, u: Vec3, v: Vec3) -> Mesh {
    let n = u.cross(v).normalize();
    Mesh::new(
        name,
        vec![o, o + u, o + u + v, o + v],
        Some(vec![n; 4]),
        None,
        vec![[0, 1, 2], [0, 2, 3]],
        vec![0, 0],
    )
    .expect("valid quad")
}

/// An axis-aligned box centred at the origin with outward faces (`inward` flips them).
pub fn box_mesh(name: &str, size: Vec3, inward: bool) -> Mesh {
    let h = size * 0.5;
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut triangles = Vec::new();
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            let mut n = Vec3::ZERO;
            n[axis] = sign;
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut u = Vec3::ZERO;
            u[a] = 1.0;
            let mut v = Vec3::ZERO;
            v[b] = 1.0;
            if sign < 0.0 {
                std::mem::swap(&mut u, &mut v);
            }
            let base = positions.len() as u32;
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                positions.push((n + u * su + v * sv) * h);
                normals.push(if inward { -n } else { n });
            }
            if inward {
                triangles.push([base, base + 2, base + 1]);
                triangles.push([base, base + 3, base + 2]);
            } else {
                triangles.push([base, base + 1, base + 2]);
                triangles.push([base, base + 2, base + 3]);
            }
        }
    }
    let slots = vec![0; triangles.len()];
    Mesh::new(name, positions, Some(normals), None, triangles, slots).expect("valid box")
}

/// A geodesic sphere of radius 1 (icosahedron subdivided `levels` times), faces inward or out.
pub fn sphere_mesh(name: &str, levels: u32, inward: bool) -> Mesh {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut p: Vec<Vec3> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Vec3::new(x, y, z).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..levels {
        let mut cache = std::collections::HashMap::new();
        let mut mid = |a: u32, b: u32, p: &mut Vec<Vec3>| -> u32 {
            *cache.entry((a.min(b), a.max(b))).or_insert_with(|| {
                p.push(((p[a as usize] + p[b as usize]) * 0.5).normalize());
                p.len() as u32 - 1
            })
        };
        let mut next = Vec::with_capacity(f.len() * 4);
        for [a, b, c] in f {
            let (ab, bc, ca) = (mid(a, b, &mut p), mid(b, c, &mut p), mid(c, a, &mut p));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = next;
    }
    let normals = p.iter().map(|&v| if inward { -v } else { v }).collect();
    if inward {
        for tri in &mut f {
            tri.swap(1, 2);
        }
    }
    let slots = vec![0; f.len()];
    Mesh::new(name, p, Some(normals), None, f, slots).expect("valid sphere")
}

fn rgb(r: f32, g: f32, b: f32) -> Vec3 {
    Vec3::new(r, g, b)
}

/// The Cornell box: a 2 m cube open at +Z, white floor, ceiling and back wall, red left and
/// green right wall, a tall and a short box rotated about Y, and a 0.5 × 0.4 m Lambertian
/// rectangle light of 3000 lm just under the ceiling.
pub fn cornell() -> Scene {
    let mut b = SceneBuilder::default();
    let white = b.material(Material::diffuse("white", rgb(0.73, 0.73, 0.73)));
    let red = b.material(Material::diffuse("red", rgb(0.63, 0.065, 0.05)));
    let green = b.material(Material::diffuse("green", rgb(0.14, 0.45, 0.09)));
    let s = 2.0;
    let walls = [
        (
            "floor",
            Vec3::new(-1.0, 0.0, -1.0),
            Vec3::new(0.0, 0.0, s),
            Vec3::new(s, 0.0, 0.0),
            white,
        ),
        (
            "ceiling",
            Vec3::new(-1.0, s, -1.0),
            Vec3::new(s, 0.0, 0.0),
            Vec3::new(0.0, 0.0, s),
            white,
        ),
        (
            "back",
            Vec3::new(-1.0, 0.0, -1.0),
            Vec3::new(s, 0.0, 0.0),
            Vec3::new(0.0, s, 0.0),
            white,
        ),
        (
            "left",
            Vec3::new(-1.0, 0.0, -1.0),
            Vec3::new(0.0, s, 0.0),
            Vec3::new(0.0, 0.0, s),
            red,
        ),
        (
            "right",
            Vec3::new(1.0, 0.0, -1.0),
            Vec3::new(0.0, 0.0, s),
            Vec3::new(0.0, s, 0.0),
            green,
        ),
    ];
    for (name, o, u, v, m) in walls {
        let mesh = b.mesh(quad_mesh(name, o, u, v));
        b.object(name, mesh, Affine3A::IDENTITY, vec![m]);
    }
    let tall = b.mesh(box_mesh("tall_box", Vec3::new(0.6, 1.2, 0.6), false));
    b.object(
        "tall_box",
        tall,
        Affine3A::from_rotation_translation(
            Quat::from_rotation_y(0.3),
            Vec3::new(-0.35, 0.6, -0.3),
        ),
        vec![white],
    );
    let short = b.mesh(box_mesh("short_box", Vec3::new(0.6, 0.6, 0.6), false));
    b.object(
        "short_box",
        short,
        Affine3A::from_rotation_translation(Quat::from_rotation_y(-0.3), Vec3::new(0.4, 0.3, 0.35)),
        vec![white],
    );
    b.light(Light {
        range: None,
        name: "ceiling_light".into(),
        position: Vec3::new(0.0, s - 0.005, 0.0),
        // Local −Z (the emission axis) turned to point down (−Y).
        rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        aperture: Aperture::Rectangle {
            width: 0.5,
            height: 0.4,
        },
        profile: EmissionProfile::Lambertian,
        intensity: Intensity::Lumens(3000.0),
        color: rgb(1.0, 0.92, 0.8),
    });
    b.finish()
}

/// The furnace: a closed sphere of `radius` (m) facing inward with uniform `albedo`, an
/// isotropic point light of `candela` at its centre. Irradiance everywhere on the wall is
/// E = Φ/(4πR²)·Σρᵏ = I/R² · 1/(1−ρ).
pub fn furnace(radius: f32, albedo: f32, candela: f32) -> Scene {
    let mut b = SceneBuilder::default();
    let m = b.material(Material::diffuse("furnace_wall", Vec3::splat(albedo)));
    let mesh = b.mesh(sphere_mesh("furnace_sphere", 4, true));
    b.object(
        "furnace_sphere",
        mesh,
        Affine3A::from_scale(Vec3::splat(radius)),
        vec![m],
    );
    b.light(Light {
        range: None,
        name: "centre_light".into(),
        position: Vec3::ZERO,
        rotation: Quat::IDENTITY,
        aperture: Aperture::Point,
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Candela(candela),
        color: Vec3::ONE,
    });
    b.finish()
}

/// A warehouse hall with `size × size` bays: each bay has a shelving rack (uprights, beams,
/// shelves) loaded with boxes, and a ceiling light (spots alternating with Lambertian
/// panels). Rack and box meshes are shared between instances, so the instanced triangle
/// count grows as size² (≈ 290 triangles per bay plus the hall; size 60 ≈ 1.05 M).
pub fn warehouse(size: u32) -> Scene {
    let mut b = SceneBuilder::default();
    let concrete = b.material(Material::diffuse("concrete", rgb(0.45, 0.45, 0.43)));
    let steel = b.material(Material::diffuse("rack_steel", rgb(0.25, 0.35, 0.6)));
    let wood = b.material(Material::diffuse("shelf_wood", rgb(0.55, 0.4, 0.25)));
    let cardboard = b.material(Material::diffuse("cardboard", rgb(0.6, 0.45, 0.3)));
    let bay = Vec2::new(4.0, 6.0);
    let extent = Vec2::new(size as f32 * bay.x, size as f32 * bay.y);
    let height = 8.0;
    let hall = b.mesh(box_mesh(
        "hall",
        Vec3::new(extent.x + 4.0, height, extent.y + 4.0),
        true,
    ));
    b.object(
        "hall",
        hall,
        Affine3A::from_translation(Vec3::new(0.0, height * 0.5, 0.0)),
        vec![concrete],
    );
    let rack = b.mesh(rack_mesh());
    let carton = b.mesh(box_mesh("carton", Vec3::new(0.6, 0.5, 0.8), false));
    let origin = -0.5 * extent + 0.5 * bay;
    let mut k = 0u32;
    for i in 0..size {
        for j in 0..size {
            let c = origin + Vec2::new(i as f32 * bay.x, j as f32 * bay.y);
            b.object(
                format!("rack_{i}_{j}"),
                rack,
                Affine3A::from_translation(Vec3::new(c.x, 0.0, c.y)),
                vec![steel, wood],
            );
            for level in 0..3 {
                for slot in 0..6 {
                    // Deterministic, irregular loading so not every shelf looks the same.
                    k = k.wrapping_mul(1664525).wrapping_add(1013904223);
                    if k >> 30 == 0 {
                        continue;
                    }
                    let x = c.x - 1.0 + 0.4 * (slot / 2) as f32 * 2.5;
                    let z = c.y - 0.45 + 0.9 * (slot % 2) as f32;
                    let y = 0.15 + 1.2 * level as f32 + 0.25;
                    let turn = ((k >> 8) & 0xff) as f32 / 255.0 * 0.3 - 0.15;
                    b.object(
                        format!("carton_{i}_{j}_{level}_{slot}"),
                        carton,
                        Affine3A::from_rotation_translation(
                            Quat::from_rotation_y(turn),
                            Vec3::new(x, y, z),
                        ),
                        vec![cardboard],
                    );
                }
            }
            let light_pos = Vec3::new(c.x, height - 0.3, c.y + bay.y * 0.5 - 0.5);
            let down = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
            b.light(if (i + j) % 2 == 0 {
                Light {
                    range: None,
                    name: format!("spot_{i}_{j}"),
                    position: light_pos,
                    rotation: down,
                    aperture: Aperture::Point,
                    profile: EmissionProfile::Spot {
                        inner_cone: 0.5,
                        outer_cone: 0.8,
                    },
                    intensity: Intensity::Candela(4000.0),
                    color: rgb(1.0, 0.95, 0.85),
                }
            } else {
                Light {
                    range: None,
                    name: format!("panel_{i}_{j}"),
                    position: light_pos,
                    rotation: down,
                    aperture: Aperture::Rectangle {
                        width: 1.2,
                        height: 0.3,
                    },
                    profile: EmissionProfile::Lambertian,
                    intensity: Intensity::Lumens(6000.0),
                    color: rgb(0.95, 0.97, 1.0),
                }
            });
        }
    }
    b.finish()
}

/// An office wing: `rooms` (even) 5 × 5 m rooms, half on each side of a 2 m corridor along
/// +X, 3 m high, each with a 1 × 2.1 m doorway onto the corridor, a desk, a cabinet and an
/// isotropic point light of 120 cd under its ceiling; the corridor has two Lambertian
/// ceiling panels. Walls are 10 cm slabs (boxes), so rooms are closed but for their doors:
/// the scene where a light, a shadow or an edit should stay in its room. Object ids: 0 floor,
/// 1 ceiling, then walls, then per room desk and cabinet (named `desk_N`, `cabinet_N`).
pub fn office(rooms: u32) -> Scene {
    let rooms = rooms.max(2) / 2 * 2;
    let mut b = SceneBuilder::default();
    let floor_m = b.material(Material::diffuse("carpet", rgb(0.35, 0.33, 0.3)));
    let wall_m = b.material(Material::diffuse("plaster", rgb(0.8, 0.78, 0.74)));
    let ceiling_m = b.material(Material::diffuse("ceiling", rgb(0.85, 0.85, 0.85)));
    let wood = b.material(Material::diffuse("desk_wood", rgb(0.55, 0.38, 0.22)));
    let metal = b.material(Material::diffuse("cabinet", rgb(0.3, 0.4, 0.5)));
    let (room, corridor, height, t) = (5.0f32, 2.0f32, 3.0f32, 0.1f32);
    let (door, door_h) = (1.0f32, 2.1f32);
    let length = room * (rooms / 2) as f32;
    let depth = corridor * 0.5 + room;
    let floor = b.mesh(quad_mesh(
        "floor",
        Vec3::new(0.0, 0.0, -depth),
        Vec3::new(0.0, 0.0, 2.0 * depth),
        Vec3::new(length, 0.0, 0.0),
    ));
    b.object("floor", floor, Affine3A::IDENTITY, vec![floor_m]);
    let ceiling = b.mesh(quad_mesh(
        "ceiling",
        Vec3::new(0.0, height, -depth),
        Vec3::new(length, 0.0, 0.0),
        Vec3::new(0.0, 0.0, 2.0 * depth),
    ));
    b.object("ceiling", ceiling, Affine3A::IDENTITY, vec![ceiling_m]);
    // A wall slab from (x0, y0, z0) to (x1, y1, z1).
    let slab = |b: &mut SceneBuilder, name: String, lo: Vec3, hi: Vec3| {
        let mesh = b.mesh(box_mesh(&name, hi - lo, false));
        b.object(
            name,
            mesh,
            Affine3A::from_translation((lo + hi) * 0.5),
            vec![wall_m],
        );
    };
    let h = height;
    slab(
        &mut b,
        "wall_north".into(),
        Vec3::new(0.0, 0.0, depth),
        Vec3::new(length, h, depth + t),
    );
    slab(
        &mut b,
        "wall_south".into(),
        Vec3::new(0.0, 0.0, -depth - t),
        Vec3::new(length, h, -depth),
    );
    slab(
        &mut b,
        "wall_west".into(),
        Vec3::new(-t, 0.0, -depth - t),
        Vec3::new(0.0, h, depth + t),
    );
    slab(
        &mut b,
        "wall_east".into(),
        Vec3::new(length, 0.0, -depth - t),
        Vec3::new(length + t, h, depth + t),
    );
    let c = corridor * 0.5;
    for side in [1.0f32, -1.0] {
        let (z_near, z_far) = if side > 0.0 { (c, depth) } else { (-depth, -c) };
        for i in 0..rooms / 2 {
            let x0 = i as f32 * room;
            if i > 0 {
                let name = format!("wall_partition_{}_{i}", if side > 0.0 { "n" } else { "s" });
                slab(
                    &mut b,
                    name,
                    Vec3::new(x0 - t * 0.5, 0.0, z_near),
                    Vec3::new(x0 + t * 0.5, h, z_far),
                );
            }
            // The corridor wall with its doorway: left, right and the lintel.
            let (zc0, zc1) = if side > 0.0 { (c, c + t) } else { (-c - t, -c) };
            let (d0, d1) = (x0 + 1.5, x0 + 1.5 + door);
            let tag = format!("{}_{i}", if side > 0.0 { "n" } else { "s" });
            slab(
                &mut b,
                format!("wall_corridor_{tag}_a"),
                Vec3::new(x0, 0.0, zc0),
                Vec3::new(d0, h, zc1),
            );
            slab(
                &mut b,
                format!("wall_corridor_{tag}_b"),
                Vec3::new(d1, 0.0, zc0),
                Vec3::new(x0 + room, h, zc1),
            );
            slab(
                &mut b,
                format!("wall_corridor_{tag}_lintel"),
                Vec3::new(d0, door_h, zc0),
                Vec3::new(d1, h, zc1),
            );
        }
    }
    let desk = b.mesh(box_mesh("desk", Vec3::new(1.4, 0.75, 0.7), false));
    let cabinet = b.mesh(box_mesh("cabinet", Vec3::new(0.5, 1.2, 0.45), false));
    for (k, side) in [1.0f32, -1.0].into_iter().enumerate() {
        for i in 0..rooms / 2 {
            let n = k as u32 * (rooms / 2) + i;
            let cx = i as f32 * room + room * 0.5;
            let cz = side * (c + room * 0.5);
            b.object(
                format!("desk_{n}"),
                desk,
                Affine3A::from_rotation_translation(
                    Quat::from_rotation_y(0.1 * (n % 3) as f32),
                    Vec3::new(cx + 0.6, 0.375, cz + side * 1.2),
                ),
                vec![wood],
            );
            b.object(
                format!("cabinet_{n}"),
                cabinet,
                Affine3A::from_translation(Vec3::new(cx - 2.0, 0.6, cz + side * 2.0)),
                vec![metal],
            );
            b.light(Light {
                range: None,
                name: format!("room_light_{n}"),
                position: Vec3::new(cx, height - 0.3, cz),
                rotation: Quat::IDENTITY,
                aperture: Aperture::Point,
                profile: EmissionProfile::Isotropic,
                intensity: Intensity::Candela(120.0),
                color: rgb(1.0, 0.93, 0.82),
            });
        }
    }
    for k in 0..2 {
        b.light(Light {
            range: None,
            name: format!("corridor_panel_{k}"),
            position: Vec3::new(length * (0.25 + 0.5 * k as f32), height - 0.005, 0.0),
            rotation: Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
            aperture: Aperture::Rectangle {
                width: 1.2,
                height: 0.3,
            },
            profile: EmissionProfile::Lambertian,
            intensity: Intensity::Lumens(1500.0),
            color: rgb(0.95, 0.97, 1.0),
        });
    }
    b.finish()
}

/// A 3 m wide, 3.6 m tall shelving rack: four uprights and beams (slot 0, steel) and three
/// shelf boards (slot 1, wood), all as boxes in one mesh.
fn rack_mesh() -> Mesh {
    let mut parts: Vec<(Vec3, Vec3, u16)> = Vec::new();
    for (x, z) in [(-1.5, -0.5), (1.5, -0.5), (-1.5, 0.5), (1.5, 0.5)] {
        parts.push((Vec3::new(x, 1.8, z), Vec3::new(0.08, 3.6, 0.08), 0));
    }
    for level in 0..3 {
        let y = 0.1 + 1.2 * level as f32;
        for z in [-0.5, 0.5] {
            parts.push((Vec3::new(0.0, y, z), Vec3::new(3.0, 0.1, 0.06), 0));
        }
        parts.push((Vec3::new(0.0, y + 0.07, 0.0), Vec3::new(3.0, 0.04, 1.0), 1));
    }
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut triangles = Vec::new();
    let mut slots = Vec::new();
    for (centre, size, slot) in parts {
        let part = box_mesh("part", size, false);
        let base = positions.len() as u32;
        positions.extend(part.positions.iter().map(|&p| p + centre));
        normals.extend(part.normals.iter().copied());
        triangles.extend(part.triangles.iter().map(|t| t.map(|i| i + base)));
        slots.extend(std::iter::repeat_n(slot, part.triangles.len()));
    }
    Mesh::new("rack", positions, Some(normals), None, triangles, slots).expect("valid rack")
}
