"""Named-blendshape outputs of an animation: ARKit-52 JSON, Live Link Face CSV, Oculus visemes JSON.

All come from the same animation: the ARKit weights are solved from its vertices (runtime/blendshapes.py),
the visemes from the audio model's phone probabilities (or, with a used transcript, its aligned phones).
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from imitator.face.arkit import ARKIT_NAMES, LIVE_LINK_EXTRA, LIVE_LINK_NAMES

from .blendshapes import OCULUS_VISEMES, PHONE_VISEME, viseme_segments, viseme_weights

if TYPE_CHECKING:
    from .animation import Animation


def timecode(frame: int, fps: int) -> str:
    """Live Link Face's timecode HH:MM:SS:FF.fff, as its exports write it (frame 1: 00:00:00:01.001; the part
    after the dot repeats the frame number within the second, in thousandths)."""
    s, f = divmod(int(frame), int(fps))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{sec:02d}:{f:02d}.{f:03d}"


def arkit_document(
    weights: np.ndarray, fps: int, head_pose: np.ndarray | None = None, gaze: np.ndarray | None = None
) -> dict:
    """`format=arkit`: names (the 52 ARKit names, camelCase, Apple's order), fps, frames (T x 52), timecodes.
    With gestures also `head_pose` (T x [yaw, pitch, roll] degrees) and `gaze` (T x [left yaw, left pitch, right
    yaw, right pitch] degrees), in docs/gestures.md's conventions, and `head_pose_convention` naming them."""
    w = np.asarray(weights, np.float32)
    if w.ndim != 2 or w.shape[1] != len(ARKIT_NAMES):
        raise ValueError(f"ARKit weights must be (T, {len(ARKIT_NAMES)}), got {w.shape}")
    doc = {
        "names": list(ARKIT_NAMES),
        "fps": int(fps),
        "frame_count": int(w.shape[0]),
        "frames": np.round(w, 5).tolist(),
        "timecodes": [timecode(t, fps) for t in range(w.shape[0])],
        "times": [round(t / fps, 5) for t in range(w.shape[0])],
    }
    if head_pose is not None:
        doc["head_pose"] = np.round(np.asarray(head_pose, np.float32), 4).tolist()
        doc["head_pose_convention"] = HEAD_POSE_CONVENTION
    if gaze is not None:
        doc["gaze"] = np.round(np.asarray(gaze, np.float32), 4).tolist()
        doc["gaze_convention"] = GAZE_CONVENTION
    return doc


HEAD_POSE_CONVENTION = (
    "degrees [yaw, pitch, roll]; mesh axes +x the subject's left, +y up, +z towards the viewer; yaw about +y "
    "(positive turns the face to the subject's left), pitch about +x (positive tips the nose down), roll about +z "
    "(positive lifts the subject's left side); R = Ry(yaw) Rx(pitch) Rz(roll)"
)
GAZE_CONVENTION = (
    "degrees [left yaw, left pitch, right yaw, right pitch]; yaw positive towards the subject's left, pitch positive up"
)


def livelink_rotations(head_pose: np.ndarray | None, gaze: np.ndarray | None, num_frames: int) -> np.ndarray:
    """(T,9) Live Link Face's HeadYaw, HeadPitch, HeadRoll, LeftEye{Yaw,Pitch,Roll}, RightEye{...}: radians, with
    Live Link Face's signs, which mirror our x axis (its takes show eye yaw negative looking towards the subject's
    left and pitch positive looking down): yaw = -ours, pitch = -ours for the eyes (ours is positive up) and
    +ours for the head (ours is positive nose down), roll = -ours. Zeros where there is no pose."""
    out = np.zeros((num_frames, len(LIVE_LINK_EXTRA)), np.float64)
    if head_pose is not None:
        h = np.radians(np.asarray(head_pose, np.float64))
        out[:, 0], out[:, 1], out[:, 2] = -h[:, 0], h[:, 1], -h[:, 2]
    if gaze is not None:
        e = np.radians(np.asarray(gaze, np.float64))
        out[:, 3], out[:, 4] = -e[:, 0], -e[:, 1]
        out[:, 6], out[:, 7] = -e[:, 2], -e[:, 3]
    return out


def livelink_csv(
    weights: np.ndarray, fps: int, head_pose: np.ndarray | None = None, gaze: np.ndarray | None = None
) -> str:
    """`format=livelink`: Live Link Face's CSV. Timecode, BlendShapeCount (61), the 52 PascalCase names in
    Live Link's own order, then head and eye rotations (`livelink_rotations`; zero without gestures)."""
    w = np.asarray(weights, np.float32)
    order = [ARKIT_NAMES.index(n[0].lower() + n[1:]) for n in LIVE_LINK_NAMES]
    buf = io.StringIO()
    buf.write(",".join(["Timecode", "BlendShapeCount", *LIVE_LINK_NAMES, *LIVE_LINK_EXTRA]) + "\n")
    zeros = ",".join(["0"] * len(LIVE_LINK_EXTRA))
    rot = livelink_rotations(head_pose, gaze, w.shape[0]) if head_pose is not None or gaze is not None else None
    count = len(LIVE_LINK_NAMES) + len(LIVE_LINK_EXTRA)
    for t in range(w.shape[0]):
        vals = ",".join(f"{v:.6f}" for v in w[t, order])
        extra = zeros if rot is None else ",".join(f"{v:.6f}" for v in rot[t])
        buf.write(f"{timecode(t, fps)},{count},{vals},{extra}\n")
    return buf.getvalue()


def visemes_document(
    anim: Animation, phones: Sequence[str] | None = None, phone_times: np.ndarray | None = None
) -> dict:
    """`format=visemes`: the 15 Oculus visemes per frame and the dominant viseme's segments. From the
    aligned phones when a transcript was used (one-hot per frame), else the audio model's phone probabilities."""
    T, fps = anim.num_frames, anim.fps
    if phones is not None:
        w = np.zeros((T, len(OCULUS_VISEMES)), np.float32)
        t = (np.arange(T) + 0.5) / fps
        times = np.asarray(phone_times).reshape(-1, 2)
        idx = np.searchsorted(times[:, 1], t, side="right").clip(0, len(phones) - 1)
        w[np.arange(T), [OCULUS_VISEMES.index(PHONE_VISEME.get(phones[i], "sil")) for i in idx]] = 1.0
        source = "transcript"
    elif anim.phone_probs is not None:
        w, source = viseme_weights(anim.phone_probs, anim.phone_names), "audio model"
    else:
        raise ValueError("this model exports no phone probabilities (re-export it) and no transcript was given")
    return {
        "names": list(OCULUS_VISEMES),
        "fps": int(fps),
        "source": source,
        "frames": np.round(w, 4).tolist(),
        "segments": viseme_segments(w, fps),
    }


def to_json_bytes(doc: dict) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()
