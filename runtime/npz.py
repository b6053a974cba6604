"""Animation -> .npz bytes (numpy arrays for downstream tools)."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from .animation import Animation


def write_npz(
    anim: Animation,
    phones: Sequence[str] | None = None,
    phone_times: np.ndarray | None = None,
    arkit: np.ndarray | None = None,
) -> bytes:
    """Keys: vertices (T,V,3) f32, faces (F,3) i32, fps (int), template (V,3) f32, base (V,3) f32,
    weights (T,K) f32, basis (K,V,3) f32, inner_lip_pair (2,) i32; with a used transcript also phones (N,)
    str (ARPAbet, 'sil') and phone_times (N,2) f64 seconds; with `arkit` (T,52) also arkit and arkit_names.

    With gestures (a living face, runtime/living.py) also:
      head_pose (T,3) f32 degrees [yaw, pitch, roll], a rigid rotation NOT applied to `vertices`: right-handed
        about the mesh axes (+x the subject's left, +y up, +z towards the viewer), yaw about +y (positive turns
        the face to the subject's left), pitch about +x (positive tips the nose down), roll about +z (positive
        lifts the subject's left side), R = Ry(yaw) Rx(pitch) Rz(roll) (face.gestures.head_rotations), about
        `head_pivot` (3,) f32 metres: posed = (v - pivot) @ R.T + pivot;
      gaze (T,4) f32 degrees [left yaw, left pitch, right yaw, right pitch], yaw positive towards the subject's
        left, pitch positive up (the mesh has no eyeballs; the lids in `vertices` follow it a little);
      blink_frames (N,) i32 the first frame of each blink's close.
    The blinks, brows and emotion are in `vertices` (and `weights`/`basis`: the layer's channels appended)."""
    buf = io.BytesIO()
    extra = (
        {}
        if phones is None
        else {
            "phones": np.asarray(list(phones), dtype=str),
            "phone_times": np.asarray(phone_times, np.float64).reshape(-1, 2),
        }
    )
    if anim.head_pose is not None:
        from .gltf import head_pivot

        extra.update(
            head_pose=np.asarray(anim.head_pose, np.float32), head_pivot=head_pivot(anim.template).astype(np.float32)
        )
    if anim.gaze is not None:
        extra["gaze"] = np.asarray(anim.gaze, np.float32)
    if anim.blinks is not None:
        extra["blink_frames"] = np.asarray([b.frame for b in anim.blinks], np.int32)
    if arkit is not None:
        from imitator.face.arkit import ARKIT_NAMES

        extra.update(arkit=np.asarray(arkit, np.float32), arkit_names=np.asarray(ARKIT_NAMES, dtype=str))
    np.savez_compressed(
        buf,
        vertices=np.asarray(anim.vertices, np.float32),
        faces=np.asarray(anim.faces, np.int32),
        fps=np.asarray(anim.fps, np.int32),
        template=np.asarray(anim.template, np.float32),
        base=np.asarray(anim.base, np.float32),
        weights=np.asarray(anim.weights, np.float32),
        basis=np.asarray(anim.basis, np.float32),
        inner_lip_pair=np.asarray(anim.inner_lip_pair, np.int32),
        **extra,
    )
    return buf.getvalue()
