"""Keys an ARKit (and optionally visemes) document onto an object's shape keys, as one action."""

from __future__ import annotations

from collections.abc import Callable

import bpy

from . import names


def _check(doc: dict, what: str) -> tuple[list, list, int]:
    try:
        doc_names, frames, fps = list(doc["names"]), doc["frames"], int(doc["fps"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"not an Imitator {what} document (names, frames, fps)") from None
    if fps <= 0 or any(len(f) != len(doc_names) for f in frames):
        raise ValueError(f"malformed {what} document: every frame needs {len(doc_names)} values and fps > 0")
    return doc_names, frames, fps


def set_scene_timing(scene, fps: int, start: int, count: int) -> None:
    """Before keying: Blender's default is 24 fps, and keys at 30 fps frame numbers would play 25 % slow."""
    scene.render.fps = fps
    scene.render.fps_base = 1.0
    scene.frame_start = start
    scene.frame_end = start + max(count, 1) - 1


def _fcurve(action, key_name: str):
    path = f'key_blocks["{bpy.utils.escape_identifier(key_name)}"].value'
    old = action.fcurves.find(path)
    if old is not None:
        action.fcurves.remove(old)
    return action.fcurves.new(data_path=path)


def _key(fc, start: int, values: list) -> None:
    pts = fc.keyframe_points
    pts.add(len(values))
    co = [0.0] * (2 * len(values))
    co[0::2] = [float(start + t) for t in range(len(values))]
    co[1::2] = values
    pts.foreach_set("co", co)
    pts.foreach_set(
        "interpolation",
        [bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value] * len(values),
    )
    fc.update()


def apply(
    obj,
    arkit: dict,
    scene,
    start: int = 1,
    visemes: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Keys every matched shape key of `obj` from frame `start`; returns the report
    {frames, fps, start, keyed: {key: rig}, unmatched, arkit_unused, action}."""
    keys = getattr(obj.data, "shape_keys", None) if obj is not None else None
    if keys is None or len(keys.key_blocks) < 2:
        raise ValueError("the active object has no shape keys to animate")
    doc_names, frames, fps = _check(arkit, "ARKit")
    index = {n: i for i, n in enumerate(doc_names)}
    p = names.plan([kb.name for kb in keys.key_blocks if kb != keys.reference_key])
    vis_index, vis_frames = {}, []
    if visemes is not None and p.visemes:
        vnames, vis_frames, vfps = _check(visemes, "visemes")
        if vfps != fps or len(vis_frames) != len(frames):
            raise ValueError("the visemes document does not match the ARKit one (frames, fps)")
        vis_index = {n: i for i, n in enumerate(vnames)}
    set_scene_timing(scene, fps, start, len(frames))

    if keys.animation_data is None:
        keys.animation_data_create()
    action = keys.animation_data.action or bpy.data.actions.new(f"{obj.name}_imitator")
    keys.animation_data.action = action
    jobs = [(k, [names.evaluate(src, f, index) for f in frames]) for k, src in p.arkit.items()]
    if vis_index:
        jobs += [(k, [float(f[vis_index[v]]) for f in vis_frames]) for k, v in p.visemes.items() if v in vis_index]
    for i, (key_name, values) in enumerate(jobs):
        _key(_fcurve(action, key_name), start, values)
        if progress is not None:
            progress(i + 1, len(jobs))
    keyed = {k: p.rig[k] for k, _ in jobs}
    not_keyed = [k for k in p.visemes if k not in keyed]  # viseme keys while ARKit drives the mouth
    return {
        "frames": len(frames),
        "fps": fps,
        "start": start,
        "end": start + len(frames) - 1,
        "keyed": keyed,
        "unmatched": p.unmatched,
        "visemes_not_keyed": not_keyed,
        "arkit_unused": p.arkit_unused,
        "action": action.name,
    }
