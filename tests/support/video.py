"""Helpers for the video-enrolment tests (no tests here): an enrolment pipeline that records what the
worker's tracking produced and fails with a recognisable message (no model needed)."""

from __future__ import annotations

import numpy as np


def record_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    import time

    progress("adapting: stage1", 0.5)
    time.sleep(0.6)  # let the test's poll see the stage
    ok = all(
        c.vertices.ndim == 3
        and c.vertices.shape[1:] == (468, 3)
        and c.template is not None
        and c.template.shape == (468, 3)
        and np.isfinite(c.vertices).all()
        for c in clips
    )
    frames = ",".join(str(c.vertices.shape[0]) for c in clips)
    audio_frames = ",".join(str(int(round(c.audio.size / 16000 * 30))) for c in clips)
    lr_basis = (kw.get("adapt_config") or {}).get("lr_basis")
    raise ValueError(
        f"RECORDED clips={len(clips)} frames={frames} audio_frames={audio_frames} ok={ok} lr_basis={lr_basis}"
    )
