"""Every output format of an animation, from one place (the CLI and the service both call `render`).

glb       binary glTF: morph targets = our exact basis (default) or, targets="arkit", the 52 ARKit shapes
npz       arrays: vertices, weights, basis, ..., the ARKit weights, and (with a used transcript) phones; with
          gestures also head_pose, gaze, blink_frames
phones    JSON words and phones with times (transcript, else the audio model's phones)
arkit     JSON: the 52 ARKit names in Apple's order, fps, frames x 52 weights, timecodes; with gestures also
          head_pose and gaze
livelink  Live Link Face CSV (with gestures: head and eye rotations in radians)
visemes   JSON: 15 Oculus visemes per frame and the dominant viseme's segments
vrma      VRM Animation (VRMC_vrm_animation GLB): VRM expression presets and the head bone (runtime/vrma.py)
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .animation import Animation
    from .blendshapes import ArkitSolver
    from .text_alignment import TextAlignment

FORMATS = ("glb", "npz", "phones", "arkit", "livelink", "visemes", "vrma")
EXTENSIONS = {
    "glb": "glb",
    "npz": "npz",
    "phones": "json",
    "arkit": "json",
    "livelink": "csv",
    "visemes": "json",
    "vrma": "vrma",
}
MEDIA_TYPES = {
    "glb": "model/gltf-binary",
    "npz": "application/octet-stream",
    "phones": "application/json",
    "arkit": "application/json",
    "livelink": "text/csv",
    "visemes": "application/json",
    "vrma": "model/gltf-binary",
}
TARGETS = ("basis", "arkit")


class FormatUnavailable(ValueError):
    """This model cannot give that format (e.g. ARKit targets need the MediaPipe face mesh)."""


def arkit_available(anim: Animation) -> bool:
    """The ARKit targets are built on the 468-vertex MediaPipe mesh (face/arkit.py)."""
    from imitator.face import mediapipe_mesh as mm

    return anim.vertices.shape[1] == mm.NUM_VERTICES


def render(
    fmt: str,
    anim: Animation,
    alignment: TextAlignment | None = None,
    solver: ArkitSolver | None = None,
    targets: str = "basis",
    compress: bool = False,
) -> bytes:
    """The animation in `fmt`. `alignment`: a runtime.text_alignment.TextAlignment (or None); `solver`: a
    runtime.blendshapes.ArkitSolver (made here when None; reuse one to cache its targets); `compress`: a glb's
    mesh with KHR_mesh_quantization (runtime/compress.py)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    if compress and fmt != "glb":
        raise ValueError("compress applies to format glb only")
    if targets not in TARGETS:
        raise ValueError(f"targets must be one of {', '.join(TARGETS)}")
    used = alignment if alignment is not None and alignment.used else None  # the transcript's, when it was used
    needs_arkit = fmt in ("arkit", "livelink") or (fmt == "glb" and targets == "arkit")
    if needs_arkit and not arkit_available(anim):
        raise FormatUnavailable(
            f"ARKit output needs the 468-vertex MediaPipe face mesh; this model's topology has "
            f"{anim.vertices.shape[1]} vertices (use format=glb, npz, phones or visemes)"
        )
    arkit = None
    if needs_arkit or (fmt in ("npz", "vrma") and arkit_available(anim)):
        from .blendshapes import ArkitSolver
        from .living import arkit_weights

        # speech-only: the solve of the vertices; a living face: the speech's solve plus its layer
        arkit = arkit_weights(anim, solver or ArkitSolver())
    if fmt == "glb":
        from .gltf import write_glb

        data = write_glb(anim, targets=targets, arkit=arkit)
        if compress:
            from .compress import quantize_glb

            return quantize_glb(data)
        return data
    if fmt == "npz":
        from .npz import write_npz

        return write_npz(
            anim,
            phones=used.phones if used is not None else None,
            phone_times=used.phone_times if used is not None else None,
            arkit=arkit[0] if arkit is not None else None,
        )
    if fmt == "vrma":
        from .vrma import vrma_for_animation

        return vrma_for_animation(anim, arkit[0] if arkit is not None else None, alignment)
    if fmt == "phones":
        from .text_alignment import phones_document

        return json.dumps(phones_document(anim, alignment)).encode()
    from . import formats

    if fmt == "arkit":
        assert arkit is not None  # needs_arkit: solved above
        return formats.to_json_bytes(formats.arkit_document(arkit[0], anim.fps, anim.head_pose, anim.gaze))
    if fmt == "livelink":
        assert arkit is not None  # needs_arkit: solved above
        return formats.livelink_csv(arkit[0], anim.fps, anim.head_pose, anim.gaze).encode()
    try:
        return formats.to_json_bytes(
            formats.visemes_document(
                anim, used.phones if used is not None else None, used.phone_times if used is not None else None
            )
        )
    except ValueError as e:
        raise FormatUnavailable(str(e)) from None
