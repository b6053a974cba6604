"""Helpers for the video-enrolment tests (no tests here): an enrolment pipeline that records what the
worker's tracking produced and fails with a recognisable message (no model needed)."""
from __future__ import annotations

import numpy as np


def record_pipeline(run_dir, model_dir, vertices, audio, template, out_dir, progress, **kw):
    import time
    progress("adapting: stage1", 0.5)
    time.sleep(0.6)   # let the test's poll see the stage
    ok = (vertices.ndim == 3 and vertices.shape[1:] == (468, 3) and template is not None
          and template.shape == (468, 3) and np.isfinite(vertices).all())
    frames_from_audio = int(round(audio.size / 16000 * 30))
    raise ValueError(f"RECORDED frames={vertices.shape[0]} audio_frames={frames_from_audio} ok={ok}")
