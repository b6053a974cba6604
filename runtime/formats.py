"""Named-blendshape outputs of an animation: ARKit-52 JSON, Live Link Face CSV, Oculus visemes JSON.

All come from the same animation: the ARKit weights are solved from its vertices (runtime/blendshapes.py),
the visemes from the audio model's phone probabilities (or, with a used transcript, its aligned phones).
"""

from __future__ import annotations

import io
import json

import numpy as np

from imitator.face.arkit import ARKIT_NAMES, LIVE_LINK_EXTRA, LIVE_LINK_NAMES

from .blendshapes import OCULUS_VISEMES, PHONE_VISEME, viseme_segments, viseme_weights


def timecode(frame: int, fps: int) -> str:
    """Live Link Face's timecode HH:MM:SS:FF.fff, as its exports write it (frame 1: 00:00:00:01.001; the part
    after the dot repeats the frame number within the second, in thousandths)."""
    s, f = divmod(int(frame), int(fps))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{sec:02d}:{f:02d}.{f:03d}"


def arkit_document(weights: np.ndarray, fps: int) -> dict:
    """`format=arkit`: names (the 52 ARKit names, camelCase, Apple's order), fps, frames (T x 52), timecodes."""
    w = np.asarray(weights, np.float32)
    if w.ndim != 2 or w.shape[1] != len(ARKIT_NAMES):
        raise ValueError(f"ARKit weights must be (T, {len(ARKIT_NAMES)}), got {w.shape}")
    return {
        "names": list(ARKIT_NAMES),
        "fps": int(fps),
        "frame_count": int(w.shape[0]),
        "frames": np.round(w, 5).tolist(),
        "timecodes": [timecode(t, fps) for t in range(w.shape[0])],
        "times": [round(t / fps, 5) for t in range(w.shape[0])],
    }


def livelink_csv(weights: np.ndarray, fps: int) -> str:
    """`format=livelink`: Live Link Face's CSV. Timecode, BlendShapeCount (61), the 52 PascalCase names in
    Live Link's own order, then head and eye rotations (zero: the model does not move them)."""
    w = np.asarray(weights, np.float32)
    order = [ARKIT_NAMES.index(n[0].lower() + n[1:]) for n in LIVE_LINK_NAMES]
    buf = io.StringIO()
    buf.write(",".join(["Timecode", "BlendShapeCount", *LIVE_LINK_NAMES, *LIVE_LINK_EXTRA]) + "\n")
    zeros = ",".join(["0"] * len(LIVE_LINK_EXTRA))
    count = len(LIVE_LINK_NAMES) + len(LIVE_LINK_EXTRA)
    for t in range(w.shape[0]):
        vals = ",".join(f"{v:.6f}" for v in w[t, order])
        buf.write(f"{timecode(t, fps)},{count},{vals},{zeros}\n")
    return buf.getvalue()


def visemes_document(anim, phones=None, phone_times=None) -> dict:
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
