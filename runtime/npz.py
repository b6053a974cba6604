"""Animation -> .npz bytes (numpy arrays for downstream tools)."""

from __future__ import annotations

import io

import numpy as np

from .animation import Animation


def write_npz(anim: Animation, phones=None, phone_times=None, arkit=None) -> bytes:
    """Keys: vertices (T,V,3) f32, faces (F,3) i32, fps (int), template (V,3) f32, base (V,3) f32,
    weights (T,K) f32, basis (K,V,3) f32, inner_lip_pair (2,) i32; with a used transcript also phones (N,)
    str (ARPAbet, 'sil') and phone_times (N,2) f64 seconds; with `arkit` (T,52) also arkit and arkit_names."""
    buf = io.BytesIO()
    extra = (
        {}
        if phones is None
        else {
            "phones": np.asarray(list(phones), dtype=str),
            "phone_times": np.asarray(phone_times, np.float64).reshape(-1, 2),
        }
    )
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
