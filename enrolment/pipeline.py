"""A job's reference clips -> an adapted profile in a directory: adapt (model.adapt.adapt_profile), export
(export.profile.export_profile), and check that the runtime animates the result."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from imitator.runtime.animator import Animator

    from .nonverbal import NonverbalTracks

Progress = Callable[[str, float], None]
# returns a runtime Animator of the model directory (a job's cached loader); None: one is loaded where needed
AnimatorProvider = Callable[[], "Animator"] | None

# adapt_profile reports each of its stages from 0 to 1; map them onto the job's overall 0.05..0.80.
ADAPT_STAGE_SPANS = {"visemes": (0.05, 0.10), "stage1": (0.10, 0.45), "stage2": (0.45, 0.80)}

# A tracked video under-reads the lips' horizontal motion and depth, and a profile learns what it is shown, so
# a video enrolment moves the motion basis less (measured: docs/results.md, "Video enrolment's basis step").
VIDEO_ADAPT_CONFIG = {"lr_basis": 5e-5}


class UserFacingError(Exception):
    """A failure whose message is safe and useful to show in GET /v1/jobs/{id}."""


@dataclass
class EnrolmentClip:
    """One validated reference clip of a job (numpy only): the pipelines take a list of them."""

    vertices: np.ndarray  # (T,V,3) m, 30 fps
    audio: np.ndarray  # 16 kHz float32
    template: np.ndarray | None = None
    # a video's non-verbal tracks (enrolment.nonverbal.NonverbalTracks, from the tracker's raw landmarks and head
    # pose); None: measured from `vertices` (a mesh clip)
    nonverbal: NonverbalTracks | None = None


def adapt_config_for(video: bool, configured: dict | None) -> dict:
    """The adaptation settings of a job: the service's (IMITATOR_ADAPT_CONFIG), over VIDEO_ADAPT_CONFIG for a video
    enrolment (a setting the service names wins)."""
    return {**(VIDEO_ADAPT_CONFIG if video else {}), **(configured or {})}


def adapt_progress(stage: str, frac: float) -> float:
    lo, hi = ADAPT_STAGE_SPANS.get(stage, (0.05, 0.80))
    return lo + (hi - lo) * min(1.0, max(0.0, float(frac)))


def adapt_and_export(
    run_dir: Path,
    model_dir: Path,
    clips: list[EnrolmentClip],
    out_dir: Path,
    progress: Progress,
    adapt_config: dict | None = None,
) -> None:
    """The real pipeline: torch adaptation, then ONNX export of the profile into out_dir."""
    from imitator.model.adapt import ReferenceClip, adapt_profile  # torch
    from imitator.model.config import AdaptConfig

    refs = [ReferenceClip(vertices=c.vertices, audio=c.audio, template=c.template) for c in clips]
    # adapt_profile writes the Profile (runtime/profile.py) into out_dir ...
    cfg = AdaptConfig.from_dict(adapt_config) if adapt_config else None
    adapt_profile(
        Path(run_dir),
        refs,
        out_dir,
        config=cfg,
        progress=lambda stage, frac: progress(f"adapting: {stage}", adapt_progress(stage, frac)),
    )
    progress("exporting", 0.82)
    # ... and export_profile(run_dir, out_dir) adds the profile's motion_decoder.onnx beside them.
    from imitator.export.profile import export_profile  # torch

    export_profile(Path(run_dir), out_dir)


def import_adaptation() -> None:
    """What adapt_and_export and a video job import, done by a standby worker before its job arrives (torch alone
    is ~1 s on a fast 2-core VM, 3 s on a slow one)."""
    import logging

    import imitator.export.profile  # noqa: F401  torch
    import imitator.model.adapt  # noqa: F401
    import imitator.tracking.lift  # noqa: F401
    import imitator.tracking.video  # noqa: F401

    try:  # video jobs only (tracking.video imports these where it uses them); a broken install fails those jobs
        import av  # noqa: F401
        import cv2  # noqa: F401
        import mediapipe.python.solutions.face_mesh  # noqa: F401
        import scipy.ndimage  # noqa: F401
        import scipy.spatial.transform  # noqa: F401
    except Exception:
        logging.getLogger("imitator.worker").warning(
            "standby: the video tracking libraries could not be imported; video enrolments will fail", exc_info=True
        )


adapt_and_export.warm_up = import_adaptation  # type: ignore[attr-defined]


def runtime_animator(model_dir: Path, provider: AnimatorProvider = None) -> Animator:
    """The job's runtime Animator of model_dir from ``provider`` (a cached loader), or a new one."""
    if provider is not None:
        return provider()
    from imitator.runtime.animator import Animator

    return Animator(model_dir, threads=1)


def smoke_test_profile(model_dir: Path, profile_dir: Path, audio: np.ndarray, runtime: AnimatorProvider = None) -> None:
    """Load the new profile with the runtime and animate a second of the clip's audio. ``runtime``: returns the
    job's runtime Animator of model_dir (None: one is loaded here)."""
    from imitator.runtime.profile import BASIS_FILE, MOTION_FILE

    for name in (MOTION_FILE, BASIS_FILE):
        if not (profile_dir / name).exists():
            raise UserFacingError(f"adaptation produced no {name}")
    anim = runtime_animator(model_dir, runtime).animate(audio[:16000].astype(np.float32), profile_dir=profile_dir)
    if not np.all(np.isfinite(anim.vertices)):
        raise UserFacingError("the adapted profile produces non-finite vertices; try a different clip")
