# A small textured scene exported by Blender's own glTF exporter: a floor plane with a
# checker image texture (8×8 squares, 64 px), a cube with a flat colour, a point light and a
# camera looking down at the floor.
#   python textured_floor.py OUT.glb   (with `bpy` 5.0.x from PyPI)
import bpy, math, os, sys, tempfile
CHECKER = os.path.join(tempfile.mkdtemp(), "checker.png")
bpy.ops.wm.read_factory_settings(use_empty=True)
img = bpy.data.images.new("checker", width=64, height=64, alpha=False)
px = []
for y in range(64):
    for x in range(64):
        on = ((x // 8) + (y // 8)) % 2 == 0
        c = (0.8, 0.8, 0.8) if on else (0.05, 0.2, 0.6)
        px += [c[0], c[1], c[2], 1.0]
img.pixels = px
img.filepath_raw = CHECKER
img.file_format = "PNG"
img.save()
bpy.ops.mesh.primitive_plane_add(size=4.0, location=(0, 0, 0))
floor = bpy.context.active_object
floor.name = "floor"
mat = bpy.data.materials.new("Checker")
mat.use_nodes = True
bsdf = mat.node_tree.nodes["Principled BSDF"]
tex = mat.node_tree.nodes.new("ShaderNodeTexImage")
tex.image = bpy.data.images.load(CHECKER)
mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
bsdf.inputs["Roughness"].default_value = 1.0
floor.data.materials.append(mat)
bpy.ops.mesh.primitive_cube_add(size=0.6, location=(0.5, 0.3, 0.3))
cube = bpy.context.active_object
cube.name = "cube"
m2 = bpy.data.materials.new("Orange")
m2.use_nodes = True
m2.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.35, 0.1, 1)
cube.data.materials.append(m2)
bpy.ops.object.light_add(type="POINT", location=(0, 0, 2.5))
light = bpy.context.active_object
light.name = "lamp"
light.data.energy = 200.0
bpy.ops.object.camera_add(location=(0, -5.0, 4.0), rotation=(math.radians(52), 0, 0))
bpy.context.active_object.name = "view"
bpy.ops.export_scene.gltf(filepath=sys.argv[-1], export_format="GLB", export_lights=True, export_cameras=True, export_yup=True)
