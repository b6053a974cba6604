"""Video enrolment in the API process: a cheap probe (container, streams, duration) and the job's input.
Tracking itself (mediapipe) runs in the enrolment worker (service.worker -> enrolment.video.track_video_clip);
nothing here imports mediapipe or torch."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from imitator.enrolment.video import MIN_SPEECH_AFTER_HOLD_S  # the worker checks it too

from .enrolment_input import check_total_seconds
from .jobs import discard_job_input, queue_enrolment
from .problems import ProblemError
from .storage import ProfileRecord, new_id

if TYPE_CHECKING:
    from imitator.enrolment.video import VideoProblem
    from imitator.tracking.video import VideoError

    from .deps import Services

VIDEO_SUFFIXES = (".mp4", ".mov", ".webm", ".mkv", ".m4v")
INPUT_NAME = "input.video"
MODEL_VERTICES = 468


def is_video_upload(data: bytes, filename: str | None) -> bool:
    from imitator.tracking.video import looks_like_video

    if data[:2] == b"PK":  # NPZ (zip)
        return False
    return looks_like_video(data) or (filename or "").lower().endswith(VIDEO_SUFFIXES)


def problem_from_video_error(e: VideoError | VideoProblem) -> ProblemError:
    return ProblemError(422, e.code, str(e), e.title)


def job_problem(error: str | None) -> tuple[str | None, dict | None]:
    """A job error stored by the worker as JSON {"problem": {...}} -> (detail, problem body)."""
    if not error or not error.startswith('{"problem"'):
        return error, None
    try:
        p = json.loads(error)["problem"]
        return p["detail"], p
    except (ValueError, KeyError, TypeError):
        return error, None


def encode_job_problem(slug: str, title: str, detail: str) -> str:
    from .problems import problem_body

    return json.dumps({"problem": problem_body(422, slug, detail, title)})


MAX_NEUTRAL_SECONDS = 3.0


def check_neutral_seconds(neutral_seconds: float) -> float:
    """The enrolment's ``neutral_seconds`` form field: each video starts with that long a relaxed, silent face."""
    import math

    if not math.isfinite(neutral_seconds) or not 0.0 <= neutral_seconds <= MAX_NEUTRAL_SECONDS:
        raise ProblemError(
            422,
            "validation-error",
            f"neutral_seconds: {neutral_seconds:g} is outside 0 to "
            f"{MAX_NEUTRAL_SECONDS:g} s (the relaxed face held at the start of each video; 0: none)",
            "Invalid request",
        )
    if 0.0 < neutral_seconds < 0.5:
        raise ProblemError(
            422,
            "validation-error",
            f"neutral_seconds: {neutral_seconds:g} s is too short to measure "
            "the face; hold it for at least 0.5 s, or send 0 (no hold)",
            "Invalid request",
        )
    return float(neutral_seconds)


def queue_video_enrolment(
    svc: Services,
    owner: str,
    profile: ProfileRecord,
    videos: list[bytes],
    filenames: list[str | None],
    num_vertices: int,
    neutral_seconds: float = 0.0,
) -> str:
    """Probe every video (container, streams, duration) and queue one job for all of them. ``neutral_seconds``:
    each video starts with that long a hold of the person's relaxed, silent face (checked: 0 or 0.5-3 s)."""
    from imitator.tracking.video import VideoError, probe

    s = svc.settings
    if num_vertices != MODEL_VERTICES:
        raise ProblemError(
            422,
            "wrong-topology",
            f"video enrolment tracks the {MODEL_VERTICES}-vertex MediaPipe "
            f"face mesh, but this model's topology has {num_vertices} vertices; send an NPZ clip "
            "in the model topology",
            "Wrong topology",
        )
    n = len(videos)
    where = (lambda i: f"clip {i + 1} of {n}: ") if n > 1 else (lambda i: "")
    durations = []
    for i, data in enumerate(videos):
        if not data:
            raise ProblemError(422, "empty-clip", f"{where(i)}the clip upload is empty (0 bytes)", "Empty clip")
        try:
            info = probe(data, min_seconds=s.min_clip_seconds, max_seconds=s.max_clip_seconds)
        except VideoError as e:
            raise ProblemError(422, e.code, f"{where(i)}{e}", e.title) from None
        except Exception as e:  # anything PyAV did not wrap: still the client's file
            raise ProblemError(
                422, "invalid-video", f"{where(i)}the video could not be read ({type(e).__name__})", "Unreadable video"
            ) from None
        # a duration of 0: not in the header (browser recordings); the worker checks what is left after the hold
        speech_s = max(s.min_clip_seconds, MIN_SPEECH_AFTER_HOLD_S)
        if neutral_seconds and 0 < info.duration_s < neutral_seconds + speech_s:
            raise ProblemError(
                422,
                "clip-too-short",
                f"{where(i)}the video is {info.duration_s:.1f} s long: after "
                f"its {neutral_seconds:g} s neutral hold that leaves too little speech (at least "
                f"{speech_s:g} s)",
                "Clip too short",
            )
        durations.append(info.duration_s)  # 0 when the header has none: the worker's tracking bounds those
    check_total_seconds(durations, s.max_clip_seconds)
    job_id = new_id()
    names = [INPUT_NAME] + [f"input.{i}.video" for i in range(1, n)]
    meta = {
        "kind": "video",
        "filenames": [f or "" for f in filenames],
        "inputs": names,
        "neutral_seconds": float(neutral_seconds),
    }
    try:
        for name, data in zip(names, videos, strict=True):
            svc.blobs.put_bytes(f"jobs/{job_id}/{name}", data)
        svc.blobs.put_bytes(f"jobs/{job_id}/input.json", json.dumps(meta).encode())
    except BaseException:  # a part stored and the rest refused: nothing of the job may stay
        discard_job_input(svc.blobs, job_id)
        raise
    queue_enrolment(svc, owner, profile.id, job_id, f"jobs/{job_id}/{INPUT_NAME}")
    return job_id


def read_video_meta(meta_json: bytes | None) -> tuple[list[str], float]:
    """The job's video file names, in upload order, and the neutral hold at the start of each video. Jobs queued
    before several clips: one video; before holds: none."""
    try:
        meta = json.loads(meta_json) if meta_json else {}
        return list(meta.get("inputs") or [INPUT_NAME]), float(meta.get("neutral_seconds") or 0.0)
    except (ValueError, AttributeError, TypeError):
        return [INPUT_NAME], 0.0
