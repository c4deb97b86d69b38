"""Run under Blender's own Python (the ``bpy`` module from PyPI, in its own venv): import a USD
or glTF file with Blender's importers and print what Blender sees as JSON: each mesh object's
vertex count, the scene's frame range and fps, the evaluated vertex positions (world space) at
the frames asked for, and the images its materials use.

Usage: python blender_probe.py FILE FPS FRAME [FRAME ...]
(tests/test_export.py runs it; FPS is set on the scene before a glTF import, which has none.)
"""

import json
import sys

import bpy


def main() -> None:
    path, fps, frames = sys.argv[1], float(sys.argv[2]), [int(f) for f in sys.argv[3:]]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = round(fps), 1.0
    if path.endswith((".usd", ".usda", ".usdc")):
        bpy.ops.wm.usd_import(filepath=path, set_frame_range=True, import_usd_preview=True)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    result = {"fps": scene.render.fps / scene.render.fps_base,
              "frame_start": scene.frame_start, "frame_end": scene.frame_end,
              "objects": {},
              "action_ranges": {a.name: list(a.frame_range) for a in bpy.data.actions}}
    for obj in meshes:
        images = sorted({node.image.name for slot in obj.material_slots if slot.material and
                         slot.material.use_nodes for node in slot.material.node_tree.nodes
                         if node.type == "TEX_IMAGE" and node.image is not None})
        sizes = {name: list(bpy.data.images[name].size) for name in images}
        result["objects"][obj.name] = {"vertices": len(obj.data.vertices), "images": sizes,
                                       "positions": {}}
    for frame in frames:
        scene.frame_set(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        for obj in meshes:
            evaluated = obj.evaluated_get(depsgraph)
            mesh = evaluated.to_mesh()
            world = evaluated.matrix_world
            result["objects"][obj.name]["positions"][str(frame)] = [
                list(world @ v.co) for v in mesh.vertices]
            evaluated.to_mesh_clear()
    print("BLENDER_PROBE " + json.dumps(result))


main()
