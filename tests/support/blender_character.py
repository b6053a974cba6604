"""Run as a script in a Python with bpy (Blender 4.2 headless): build a character whose topology is not ours and
export it as GLB. python tests/support/blender_character.py OUT.glb [--no-arkit]

A UV sphere (32 x 16, 482 vertices: not the 468-vertex MediaPipe mesh) parented to an empty named "Head", with
shape keys: jawOpen (the lower half drops), mouthClose, mouthPressLeft / mouthPressRight, eyeBlinkLeft, a CC4
name (Mouth_Smile_L) and one no table knows (custom_wrinkle). --no-arkit: only unknown names."""

import os
import sys

import bpy

out = sys.argv[1]
no_arkit = "--no-arkit" in sys.argv
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16, radius=0.1)
face = bpy.context.active_object
face.name = "UserFace"
face.shape_key_add(name="Basis")
names = ["custom_wrinkle", "other_shape"] if no_arkit else [
    "jawOpen", "mouthClose", "mouthPressLeft", "mouthPressRight", "eyeBlinkLeft", "Mouth_Smile_L", "custom_wrinkle",
]  # fmt: skip
for i, name in enumerate(names):
    key = face.shape_key_add(name=name)
    for v, kv in zip(face.data.vertices, key.data, strict=True):
        x, y, z = v.co
        if name == "jawOpen" and z < 0:
            kv.co = (x, y, z - 0.03 * (-z / 0.1))
        elif z > 0.05 * (i % 3 - 1):
            kv.co = (x + 0.002 * (i + 1), y, z)
head = bpy.data.objects.new("Head", None)
bpy.context.scene.collection.objects.link(head)
head.location = (0.0, 0.0, 1.6)
face.parent = head
bpy.ops.export_scene.gltf(filepath=out, export_format="GLB", export_morph=True, export_animations=False)
print("exported", out, flush=True)
os._exit(0)  # bpy 4.2 from PyPI can crash in its own teardown after the work is done
