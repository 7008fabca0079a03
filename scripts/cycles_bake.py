"""Bake the same lightmap as kiln with Blender Cycles, for the bake-time comparison.

Run by scripts/cycles_bench.sh inside a venv with bpy (Blender as a Python module). Input: a
GLB written by `kiln bake --glb` (every lightmapped object carries the lightmap UVs, in [0, 1]
of the atlas page), the scene's own GLB (`kiln scene export`: its lights), the page's width
and height in texels, the samples and the output path. Every material becomes a plain
Diffuse BSDF of its base colour; KHR_lights_punctual lights come in through Blender's glTF
importer; kiln's area lights (node extras `kiln_area_light`, rectangle or disk, Lambertian)
are made into Cycles area lights of the same power. Cycles then bakes the diffuse direct +
indirect light (no colour: the irradiance the lightmap holds, in Blender's units) into one
image of the page's size, with as many texels as kiln's page. Prints one JSON line with the
bake's seconds (the bake call alone, not import or set-up) and writes the image as EXR.
"""

import json
import math
import sys
import time

import bpy


def main():
    glb, lights_glb = sys.argv[1], sys.argv[2]
    width, height, samples, out = int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # The lights come from the scene's own export (the lightmapped GLB carries meshes only).
    bpy.ops.import_scene.gltf(filepath=lights_glb)
    for obj in list(bpy.context.scene.objects):
        if obj.type == "MESH":
            bpy.data.objects.remove(obj, do_unlink=True)
    bpy.ops.import_scene.gltf(filepath=glb)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    world = bpy.data.worlds.new("black")
    world.color = (0.0, 0.0, 0.0)
    world.use_nodes = True
    for node in world.node_tree.nodes:
        if node.type == "BACKGROUND":
            node.inputs["Strength"].default_value = 0.0
    scene.world = world

    # Area lights from kiln's node extras (watts at Blender's 683 lm/W, as its glTF importer).
    for obj in list(scene.objects):
        area = obj.get("kiln_area_light")
        if area is None:
            continue
        area = area.to_dict() if hasattr(area, "to_dict") else dict(area)
        shape = area.get("shape")
        if shape not in ("rectangle", "disk"):
            continue
        light = bpy.data.lights.new(obj.name + "_area", type="AREA")
        if shape == "rectangle":
            light.shape = "RECTANGLE"
            light.size, light.size_y = float(area["width"]), float(area["height"])
            a = light.size * light.size_y
        else:
            light.shape = "DISK"
            light.size = 2.0 * float(area["radius"])
            a = math.pi * float(area["radius"]) ** 2
        lumens = area.get("lumens")
        if lumens is None:
            lumens = float(area["candela"]) * math.pi
        light.energy = float(lumens) / 683.0
        light.color = [float(c) for c in area.get("color", [1, 1, 1])][:3]
        holder = bpy.data.objects.new(light.name, light)
        holder.matrix_world = obj.matrix_world
        scene.collection.objects.link(holder)
        del a

    image = bpy.data.images.new("lightmap", width=width, height=height, float_buffer=True)
    # Plain numbers, no display transform: the EXR must hold the linear bake, as kiln's does.
    image.colorspace_settings.name = "Non-Color"
    meshes = [o for o in scene.objects if o.type == "MESH"]
    for obj in meshes:
        if obj.data.uv_layers:
            obj.data.uv_layers.active = obj.data.uv_layers[-1]
        for slot in obj.material_slots:
            mat = slot.material
            if mat is None:
                continue
            colour = (0.8, 0.8, 0.8, 1.0)
            if mat.use_nodes:
                for node in mat.node_tree.nodes:
                    if node.type == "BSDF_PRINCIPLED":
                        colour = tuple(node.inputs["Base Color"].default_value)
            mat.use_nodes = True
            nodes = mat.node_tree.nodes
            nodes.clear()
            diffuse = nodes.new("ShaderNodeBsdfDiffuse")
            diffuse.inputs["Color"].default_value = colour
            output = nodes.new("ShaderNodeOutputMaterial")
            mat.node_tree.links.new(diffuse.outputs["BSDF"], output.inputs["Surface"])
            tex = nodes.new("ShaderNodeTexImage")
            tex.image = image
            nodes.active = tex
    bpy.ops.object.select_all(action="DESELECT")
    for obj in meshes:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = meshes[0]
    bake = scene.render.bake
    bake.use_pass_direct = True
    bake.use_pass_indirect = True
    bake.use_pass_color = False
    bake.margin = 2
    t = time.perf_counter()
    bpy.ops.object.bake(type="DIFFUSE", pass_filter={"DIRECT", "INDIRECT"}, target="IMAGE_TEXTURES")
    seconds = time.perf_counter() - t
    image.filepath_raw = out
    image.file_format = "OPEN_EXR"
    image.use_half_precision = False
    image.save()
    pixels = image.pixels[:]
    lit = [pixels[i] for i in range(0, len(pixels), 4) if pixels[i] > 0.0]
    lights = [o for o in scene.objects if o.type == "LIGHT"]
    print(json.dumps({
        "cycles_bake_s": seconds,
        "samples": samples,
        "texels": width * height,
        "objects": len(meshes),
        "lights": len(lights),
        "lit_texels": len(lit),
        "mean_red_of_lit": sum(lit) / max(len(lit), 1),
    }))


main()
