"""Imitator for Blender: speech audio -> ARKit weights (Imitator service or local CLI) -> shape-key keys.

One panel in the 3D view's sidebar (N panel, "Imitator" tab). GPL-3.0-or-later like every Blender add-on
that uses bpy (see README.md).
"""

from __future__ import annotations

bl_info = {
    "name": "Imitator: speech to face animation",
    "author": "Imitator",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D Viewport > Sidebar > Imitator",
    "description": "Animates the active object's ARKit-named (or CC4 / VRoid / MetaHuman / Ready Player Me) "
    "shape keys from speech audio, through the Imitator service or the local imitator CLI",
    "category": "Animation",
}

import bpy  # noqa: E402

from . import ui  # noqa: E402

_CLASSES = ui.CLASSES


def register():
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.imitator = bpy.props.PointerProperty(type=ui.ImitatorSceneSettings)


def unregister():
    del bpy.types.Scene.imitator
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
