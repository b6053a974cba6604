"""The living face on `/v1/stream`: the start message's `gestures` and `emotion` fields (the REST API's values,
parsed by the same functions: runtime/living.py) and the frames they add (runtime/stream_layers.py StreamFace):
the layer in the ARKit and basis weights and a `head` pose per frame.

A stream that asks for neither is today's stream (no layer, the same frames and names): clients that drive a
GLB's morph targets by index from the basis weights keep working, and the stream's equality with the engine's
frames holds. docs/streaming.md has the fields and the frame format.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from imitator.runtime.stream_layers import FaceBlock, StreamFace, StreamFaceConfig

if TYPE_CHECKING:
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.streaming import AnimationStream

    from .streams import StartMessage

HEAD_NAMES = ["yaw", "pitch", "roll"]  # degrees, face/gestures.py's convention (docs/gestures.md)


def face_config(gestures: Any, emotion: Any) -> StreamFaceConfig | None:
    """The start message's fields -> the layers (None: neither asked for, or both off / neutral). A bad value
    raises StreamError invalid-gestures / invalid-emotion (close 1008) whose detail starts with the field."""
    from imitator.face.emotion import EmotionError
    from imitator.face.gestures import GestureConfigError
    from imitator.runtime.living import emotion_from_field, gestures_from_field

    from .streams import StreamError

    if gestures is None and emotion is None:
        return None
    if isinstance(gestures, bool):  # JSON true / false
        gestures = "on" if gestures else "off"
    try:
        g = gestures_from_field(gestures) if gestures is not None else None
    except GestureConfigError as e:
        raise StreamError("invalid-gestures", f"start message: {e}") from None
    try:
        keys = emotion_from_field(emotion) if emotion is not None else []
    except EmotionError as e:
        raise StreamError("invalid-emotion", f"start message: {e}") from None
    cfg = StreamFaceConfig(g if g is not None and g.enabled else None, tuple(keys))
    return cfg if cfg.on else None


def open_face(
    start: StartMessage,
    stream: AnimationStream,
    arkit_solver: ArkitSolver,
    profile_dir: Any,
    runtime: Any,
) -> StreamFace | None:
    """The stream's StreamFace, None for a speech-only stream. The profile's measured non-verbal style applies as
    offline (runtime/living.py with_style)."""
    from dataclasses import replace

    from imitator.runtime.living import with_style

    from .streams import StreamError

    cfg = face_config(start.gestures, start.emotion)
    if cfg is None:
        return None
    if cfg.gestures is not None and start.frame_format == "f16":
        raise StreamError("bad-start", "start message: gestures: the head pose is not in the f16 layout; use json")
    if cfg.gestures is not None:
        cfg = replace(cfg, gestures=with_style(cfg.gestures, profile_dir))
    tpl = stream.template
    protected = None
    if "basis" in start.outputs:
        layers = getattr(runtime, "layers", None)
        if layers is None and hasattr(runtime, "require_ready"):
            layers = runtime.require_ready().layers
        if layers is None:
            raise ValueError("the stream's runtime has no FaceLayers (runtime/living.py)")
        protected = layers.targets(tpl)
    gesture_basis = arkit_solver.gesture_basis(tpl) if "arkit" in start.outputs else None
    return StreamFace(
        cfg,
        stream.fps,
        start.lookahead_ms,
        tpl,
        stream.animator.topology.inner_lip_pair,
        gesture_basis=gesture_basis,
        protected=protected,
    )


def face_names(face: StreamFace, names: dict) -> dict:
    """The header's names with the layer's basis channels appended and the head's angles."""
    out = dict(names)
    if "basis" in out:
        out["basis"] = list(out["basis"]) + face.channel_names
    if face.gestures_on:
        out["head"] = list(HEAD_NAMES)
    return out


def face_message(fb: FaceBlock, fps: int, sample_rate: int, outputs: Sequence[str]) -> dict:
    """A frames message of a layered block (the same fields as LiveStream's, plus `head`)."""
    b, n = fb.block, fb.block.count
    msg: dict[str, Any] = {
        "type": "frames",
        "start": b.start,
        "t": [round((b.start + i) / fps, 4) for i in range(n)],
        "audio_s": round(b.audio_samples / sample_rate, 5),
    }
    if fb.arkit is not None:
        msg["arkit"] = np.round(fb.arkit, 4).tolist()
    if "basis" in outputs:
        msg["basis"] = np.round(fb.basis, 5).tolist()
    if fb.head is not None:
        msg["head"] = np.round(fb.head, 3).tolist()
    return msg
