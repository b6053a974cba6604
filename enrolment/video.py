"""A video enrolment's clip: video file -> (vertices (T,468,3) 30 fps, audio 16 kHz, neutral face), tracked with
tracking.video (PyAV + mediapipe); the neutral face from a calibration hold at the start, or estimated."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .pipeline import AnimatorProvider, EnrolmentClip, Progress, runtime_animator

if TYPE_CHECKING:  # the tracking imports OpenCV: loaded where a video job needs it
    from imitator.tracking.lift import ExpressionBasis, LiftConfig

log = logging.getLogger("imitator.worker")

MIN_SPEECH_AFTER_HOLD_S = 2.0  # what a video must have left after its neutral hold (the API checks it too)
HOLD_EDGE_SHARE = 1 / 6  # of the hold, left out at each end: the recording's start, the move to speech
HOLD_SPEECH_RATIO = 0.25  # hold loudness over the speech's (90th percentiles of 20 ms RMS): speech heard


class VideoProblem(Exception):
    """The uploaded video is unusable (no face, several faces, face lost, no audio, too short ...)."""

    def __init__(self, code: str, title: str, message: str):
        super().__init__(message)
        self.code, self.title = code, title


def track_video_clip(
    path: Path,
    model_dir: Path,
    progress: Progress,
    generic_animator: AnimatorProvider = None,
    neutral_seconds: float = 0.0,
    lift_config: LiftConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices, audio, neutral) of track_video_enrolment's clip."""
    clip = track_video_enrolment(path, model_dir, progress, generic_animator, neutral_seconds, lift_config)
    return clip.vertices, clip.audio, clip.template


def track_video_enrolment(
    path: Path,
    model_dir: Path,
    progress: Progress,
    generic_animator: AnimatorProvider = None,
    neutral_seconds: float = 0.0,
    lift_config: LiftConfig | None = None,
) -> EnrolmentClip:
    """Video file -> EnrolmentClip: vertices (T,468,3) 30 fps, audio 16 kHz, neutral template, and the non-verbal
    tracks (enrolment.nonverbal, from the tracker's raw landmarks and head pose of the speech part), with
    tracking.video (PyAV + mediapipe). Progress: decoding 0.02, tracking 0.02..0.24. ``generic_animator``: returns a
    runtime Animator of model_dir, for the generic style's level; called only when the model has an expression basis
    (a job with several clips passes one cached provider, so the model loads once; None: loaded here if needed).
    ``neutral_seconds``: the clip starts with that long a hold of the person's relaxed, silent face
    (neutral_from_hold): its mean is the neutral face and the rest is the clip; 0: the neutral is estimated.
    ``lift_config``: the tracking's settings (None: its defaults)."""
    from imitator.face.topology import Topology
    from imitator.tracking.lift import LiftConfig, blend_neutral_level, load_basis
    from imitator.tracking.video import VideoError, track_video

    from .nonverbal import tracks_from_video

    lift_config = lift_config or LiftConfig()
    template = Topology.load(model_dir / "topology.npz").template
    basis = load_basis(model_dir)  # absent (older models): mediapipe's own 3-D landmarks are used
    progress("decoding", 0.02)

    def on_progress(stage: str, frac: float) -> None:
        progress(stage, 0.02 + 0.22 * float(frac) if stage == "tracking" else 0.02)

    try:
        clip = track_video(path, template=template, progress=on_progress, basis=basis, lift_config=lift_config)
    except VideoError as e:
        raise VideoProblem(e.code, e.title, str(e)) from e
    log.info("tracked video: %s", {k: v for k, v in clip.info.items() if k != "source"})
    if neutral_seconds > 0:
        vertices, audio, neutral = held_neutral_motion(clip.vertices, clip.audio, neutral_seconds, basis, lift_config)
        cut = len(clip.vertices) - len(vertices)  # the hold: the style is measured on the speech after it
        raw = {k: v[cut:] if isinstance(v, np.ndarray) else v for k, v in clip.raw.items()}
        progress("tracking", 0.25)
        return EnrolmentClip(vertices, audio, neutral, tracks_from_video(raw, audio))
    neutral = clip.template
    share = lift_config.generic_level_share
    if basis is not None and share > 0:
        # The video never shows the neutral face: part of where it lies is taken from what the generic style
        # does on this clip's speech (tracking.lift.LiftConfig.generic_level_share).
        generic = runtime_animator(model_dir, generic_animator).animate(clip.audio)
        neutral = blend_neutral_level(clip.vertices, clip.template, generic.vertices - generic.template[None], share)
    progress("tracking", 0.25)
    return EnrolmentClip(clip.vertices, clip.audio, neutral, tracks_from_video(clip.raw, clip.audio))


def held_neutral_motion(
    vertices: np.ndarray,
    audio: np.ndarray,
    neutral_seconds: float,
    basis: ExpressionBasis | None,
    lift_config: LiftConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tracked clip that starts with a neutral hold -> (speech part's vertices, its audio, neutral face): the hold's
    mean is the neutral (neutral_from_hold), and with an expression basis the motion's depth is predicted again from
    its x/y against that seen neutral (tracking.lift.depth_from_image_motion), which predicts it better than the
    lift did."""
    from imitator.tracking.lift import depth_from_image_motion

    vertices, audio, neutral = neutral_from_hold(vertices, audio, neutral_seconds)
    if basis is not None and lift_config.depth_from_xy_sigma_mm > 0:
        vertices = depth_from_image_motion(
            vertices, neutral, basis, lift_config.components, lift_config.depth_from_xy_sigma_mm
        )
    return vertices, audio, neutral


def neutral_from_hold(
    vertices: np.ndarray, audio: np.ndarray, seconds: float, fps: int = 30, sr: int = 16000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A clip that starts with ``seconds`` of the person's relaxed, silent face -> (speech part's vertices, its
    audio, neutral face). A speaking video never shows the neutral face, and where it lies was estimated
    (tracking.lift's neutral level) with errors of about 1 mm on the lips; a calibration hold shows it, as
    face-capture apps calibrate a neutral pose. Measured in docs/results/enrolment-history.md
    ("A neutral hold"). A hold that
    cannot be used raises VideoProblem (the job's problem)."""
    hold = int(round(seconds * fps))
    edge = max(2, int(round(hold * HOLD_EDGE_SHARE)))
    if hold - 2 * edge < 5:
        raise VideoProblem(
            "neutral-hold-too-short",
            "Neutral hold too short",
            f"a neutral hold of {seconds:g} s is too short to measure the face; hold it for at least 0.5 s",
        )
    if len(vertices) - hold < MIN_SPEECH_AFTER_HOLD_S * fps:
        raise VideoProblem(
            "clip-too-short",
            "Clip too short",
            f"after the {seconds:g} s neutral hold the video has "
            f"{max(0, len(vertices) - hold) / fps:.1f} s of speech; record more speech",
        )
    split = int(round(hold * sr / fps))
    frame = sr // 50
    rms = lambda x: np.sqrt(np.mean(x[: len(x) // frame * frame].reshape(-1, frame).astype(np.float64) ** 2, axis=1))  # noqa: E731
    held, spoken = rms(audio[:split]), rms(audio[split:])
    loud = float(np.percentile(spoken, 90)) if len(spoken) else 0.0
    if loud > 0 and len(held) and float(np.percentile(held, 90)) > HOLD_SPEECH_RATIO * loud:
        at = float(np.argmax(held > HOLD_SPEECH_RATIO * loud)) * frame / sr
        raise VideoProblem(
            "speech-in-neutral-hold",
            "Speech during the neutral hold",
            f"speech was heard at {at:.2f} s, inside the {seconds:g} s neutral hold at the "
            "start: hold a relaxed, closed mouth in silence that long before speaking, or "
            "send a shorter neutral_seconds (0: no hold)",
        )
    neutral = np.asarray(vertices[edge : hold - edge], np.float64).mean(0).astype(np.float32)
    return vertices[hold:], audio[split:], neutral
