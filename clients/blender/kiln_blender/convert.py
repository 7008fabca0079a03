"""Blender's units and axes to kiln's, the way Blender's own glTF exporter converts them, so
that what the add-on uploads (through the exporter) and what it edits afterwards agree.

- Axes: Blender is Z-up, glTF and kiln Y-up: (x, y, z) -> (x, z, -y).
- Lights point down their local -Z in both; the exporter turns a light's Blender matrix by
  -90 deg about X before the axis change so that its beam stays its -Z.
- Light power (the exporter's "Standard" lighting mode): a point or spot of P W has
  P / (4 pi) * 683 cd at its peak (Blender gives spots the power of the point they would be);
  a sun of S W/m^2 gives S * 683 lx. Both times 2^exposure.
- Spot cone: outer = spot_size / 2, inner = outer - outer * spot_blend.
- Materials: albedo is the Principled BSDF's base colour (linear), emission its emission
  colour times strength (cd/m^2, as KHR_materials_emissive_strength reads it).
"""

from __future__ import annotations

import math

WATTS_TO_LUMENS = 683.0

try:  # Blender's maths types; the pure functions below also run without Blender.
    from mathutils import Matrix, Quaternion
except ImportError:  # pragma: no cover - only outside Blender
    Matrix = Quaternion = None


def axis_matrix():
    """Blender world to glTF world (a rotation of -90 deg about X)."""
    return Matrix(((1, 0, 0, 0), (0, 0, 1, 0), (0, -1, 0, 0), (0, 0, 0, 1)))


def light_correction():
    """The turn the exporter gives light nodes (their -Z stays their beam)."""
    return Quaternion((2 ** 0.5 / 2, -(2 ** 0.5) / 2, 0.0, 0.0)).to_matrix().to_4x4()


def _trs(m) -> dict:
    t, r, s = m.decompose()
    return {
        "translation": [t.x, t.y, t.z],
        "rotation": [r.x, r.y, r.z, r.w],
        "scale": [s.x, s.y, s.z],
    }


def object_transform(matrix_world) -> dict:
    """The kiln transform (TRS, glTF frame) of a mesh object with this world matrix."""
    c = axis_matrix()
    return _trs(c @ matrix_world @ c.inverted())


def light_placement(matrix_world) -> tuple[list[float], list[float]]:
    """A light object's position and rotation quaternion [x, y, z, w] in kiln's frame."""
    c = axis_matrix()
    m = c @ (matrix_world @ light_correction()) @ c.inverted()
    t, r, _ = m.decompose()
    return [t.x, t.y, t.z], [r.x, r.y, r.z, r.w]


def point(v) -> list[float]:
    """A Blender position or direction in kiln's frame."""
    return [v[0], v[2], -v[1]]


def light_intensity(light) -> dict:
    """kiln's intensity of a Blender light: `candela` (point, spot) or `lux` (sun)."""
    exposure = 2.0 ** getattr(light, "exposure", 0.0)
    if light.type == "SUN":
        return {"lux": light.energy * WATTS_TO_LUMENS * exposure}
    return {"candela": light.energy / (4 * math.pi) * WATTS_TO_LUMENS * exposure}


def light_color(light) -> list[float]:
    c = list(light.color)
    if getattr(light, "use_temperature", False):
        t = light.temperature_color
        c = [c[i] * t[i] for i in range(3)]
    return c[:3]


def spot_profile(light) -> dict | None:
    if light.type != "SPOT":
        return None
    outer = light.spot_size * 0.5
    return {"kind": "spot", "inner_cone": outer - outer * light.spot_blend, "outer_cone": outer}


def uses_nodes(material) -> bool:
    """Whether the material is a node tree (always from Blender 5.0 on, where the switch
    is going away)."""
    import bpy

    if bpy.app.version >= (5, 0, 0):
        return material.node_tree is not None
    return material.use_nodes and material.node_tree is not None


def principled(material):
    """The material's Principled BSDF node, or None."""
    if material is None or not uses_nodes(material):
        return None
    for n in material.node_tree.nodes:
        if n.type == "BSDF_PRINCIPLED":
            return n
    return None


def material_values(material) -> tuple[list[float] | None, list[float] | None]:
    """(albedo, emission) as kiln reads them; None where a texture drives the input (the
    server keeps what the upload gave) or there is no Principled BSDF."""
    bsdf = principled(material)
    if bsdf is None:
        return None, None
    base = bsdf.inputs["Base Color"]
    albedo = None if base.is_linked else list(base.default_value)[:3]
    emission = None
    colour = bsdf.inputs.get("Emission Color")
    strength = bsdf.inputs.get("Emission Strength")
    if colour is not None and strength is not None and not colour.is_linked:
        s = strength.default_value
        emission = [v * s for v in list(colour.default_value)[:3]]
    return albedo, emission
