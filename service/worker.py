"""Enrolment worker: ``python -m service.worker --job ID --data-dir D --run-dir R --model-dir M``
(or ``--standby``: started ahead by the dispatcher, it does its imports, then reads the job id from stdin).

Runs in its own process (started by service.jobs.JobDispatcher), so it is the only place torch is
imported. Steps: load the validated job input -> adapt (model.adapt.adapt_profile) -> export the
profile (motion_decoder.onnx + basis.npz) into a staging directory -> smoke-test it with the runtime
-> publish the directory under a new key -> swap the profile's current version in one transaction.
Until that transaction commits, the profile's previous version keeps serving; any failure (or a kill)
leaves it untouched. Started with ``--parent-pid`` (as the dispatcher does), the worker stops when that
process dies, even by SIGKILL, rather than run on without a server (``stop_with_parent``).
"""
from __future__ import annotations

import argparse
import ctypes
import functools
import importlib
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from .sql_store import open_store
from .blobs import BlobConfig, BlobStore, open_blob_store

if TYPE_CHECKING:   # the tracking imports OpenCV: loaded where a video job needs it
    from imitator.tracking.lift import LiftConfig

log = logging.getLogger("imitator.worker")

Progress = Callable[[str, float], None]


class UserFacingError(Exception):
    """A failure whose message is safe and useful to show in GET /v1/jobs/{id}."""


class JobCancelled(Exception):
    pass


class Stopped(BaseException):
    """SIGTERM: the dispatcher stopped the job (timeout, cancel, shutdown) and records why, or the server died
    and its next start does. Either way the worker only cleans up."""


PR_SET_PDEATHSIG = 1   # linux/prctl.h


class StopSignal:
    """SIGTERM as Stopped, raised in the main thread wherever it is, except inside a store or blob call (``guard``):
    a query cut off half-way leaves the driver's connection broken, and the error that then surfaces (psycopg's
    ProgrammingError, seen in CI when a fleet worker was killed) would be taken for the job's own failure and fail a
    job another worker was about to take over. Such a call finishes first; Stopped is raised as it returns."""

    def __init__(self) -> None:
        self.requested = False
        self._depth = 0
        self._pending = False

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self._on_term)

    def _on_term(self, signum, frame) -> None:
        if self.requested:          # one clean-up, not cut short by a second SIGTERM
            return
        self.requested = True
        if self._depth:
            self._pending = True
            return
        raise Stopped()

    @contextmanager
    def shielded(self):
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self._pending and not self._depth:
            self._pending = False
            raise Stopped()

    def guard(self, target):
        """target (a store, a blob store) with every method call shielded."""
        return _Shielded(target, self)


class _Shielded:
    def __init__(self, target, stop: StopSignal) -> None:
        self._target, self._stop = target, stop

    def __getattr__(self, name):
        attr = getattr(self._target, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            with self._stop.shielded():
                return attr(*args, **kwargs)
        return call


def stop_with_parent(parent_pid: int, stop: StopSignal) -> None:
    """Turn SIGTERM into Stopped (so the finally blocks delete the user's inputs and the staging directory),
    and get SIGTERM when the server process parent_pid dies: from the kernel on Linux, else from a watcher."""
    stop.install()
    if sys.platform.startswith("linux"):
        # Strictly the *thread* that started us: the dispatcher's, which lives as long as the dispatcher.
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    # Elsewhere than Linux, and for a parent that died before prctl: once reparented, the server is gone.
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(10)   # a main thread stuck in native code never runs the clean-up: do not linger regardless
    os._exit(1)


# adapt_profile reports each of its stages from 0 to 1; map them onto the job's overall 0.05..0.80.
ADAPT_STAGE_SPANS = {"visemes": (0.05, 0.10), "stage1": (0.10, 0.45), "stage2": (0.45, 0.80)}


# A tracked video is a noisier reference than a captured mesh: its motion under-reads the lips' horizontal motion
# and their depth (docs/enrolment.md, "Full-resolution lip flow"), and a profile learns what it is shown. So a video
# enrolment moves the motion basis less from the generic one (the style code adapts as for meshes). Measured in
# process on bench-enrol's 8 hold videos: video profiles 0.874 / 0.863 / 0.857 / 0.854 / 0.858 mm at a basis
# learning rate of 2e-4 (the mesh default) / 1e-4 / 5e-5 / 2.5e-5 / 1e-5 (seed 7717); seed 4242: 1.034 / 1.028 /
# 1.033 at 2e-4 / 5e-5 / 2.5e-5. For mesh references it is no better (joined clips: 0.681 -> 0.675 mm on seed 7717,
# 0.810 -> 0.815 on 4242 at 2.5e-5), so they keep AdaptConfig's default.
VIDEO_ADAPT_CONFIG = {"lr_basis": 5e-5}


def adapt_config_for(video: bool, configured: dict | None) -> dict:
    """The adaptation settings of a job: the service's (IMITATOR_ADAPT_CONFIG), over VIDEO_ADAPT_CONFIG for a video
    enrolment (a setting the service names wins)."""
    return {**(VIDEO_ADAPT_CONFIG if video else {}), **(configured or {})}


def adapt_progress(stage: str, frac: float) -> float:
    lo, hi = ADAPT_STAGE_SPANS.get(stage, (0.05, 0.80))
    return lo + (hi - lo) * min(1.0, max(0.0, float(frac)))


@dataclass
class EnrolmentClip:
    """One validated reference clip of a job (numpy only): the worker's pipelines take a list of them."""
    vertices: np.ndarray            # (T,V,3) m, 30 fps
    audio: np.ndarray               # 16 kHz float32
    template: np.ndarray | None = None


def adapt_and_export(run_dir: Path, model_dir: Path, clips: list[EnrolmentClip], out_dir: Path,
                     progress: Progress, adapt_config: dict | None = None) -> None:
    """The real pipeline: torch adaptation, then ONNX export of the profile into out_dir."""
    from imitator.model.adapt import ReferenceClip, adapt_profile  # torch
    from imitator.model.config import AdaptConfig

    refs = [ReferenceClip(vertices=c.vertices, audio=c.audio, template=c.template) for c in clips]
    # adapt_profile writes the Profile (runtime/profile.py) into out_dir ...
    cfg = AdaptConfig.from_dict(adapt_config) if adapt_config else None
    adapt_profile(Path(run_dir), refs, out_dir, config=cfg,
                  progress=lambda stage, frac: progress(f"adapting: {stage}", adapt_progress(stage, frac)))
    progress("exporting", 0.82)
    # ... and export_profile(run_dir, out_dir) adds the profile's motion_decoder.onnx beside them.
    from imitator.export.profile import export_profile  # torch
    export_profile(Path(run_dir), out_dir)


def _import_adaptation() -> None:
    """What adapt_and_export and a video job import, done by a standby worker before its job arrives (torch alone
    is ~1 s on a fast 2-core VM, 3 s on a slow one)."""
    import imitator.export.profile  # noqa: F401  torch
    import imitator.model.adapt  # noqa: F401
    import imitator.tracking.lift  # noqa: F401
    import imitator.tracking.video  # noqa: F401
    try:   # video jobs only (tracking.video imports these where it uses them); a broken install fails those jobs
        import av  # noqa: F401
        import cv2  # noqa: F401
        import mediapipe.python.solutions.face_mesh  # noqa: F401
        import scipy.ndimage  # noqa: F401
        import scipy.spatial.transform  # noqa: F401
    except Exception:
        log.warning("standby: the video tracking libraries could not be imported; video enrolments will fail",
                    exc_info=True)


adapt_and_export.warm_up = _import_adaptation


def load_npz_clips(path: Path) -> list[EnrolmentClip]:
    """The API's validated job input: n_clips + vertices_i/audio_i[/template_i] (older jobs: one clip,
    vertices/audio[/template])."""
    with np.load(path, allow_pickle=False) as z:
        if "n_clips" not in z.files:
            return [EnrolmentClip(z["vertices"].astype(np.float32), z["audio"].astype(np.float32),
                                  z["template"].astype(np.float32) if "template" in z.files else None)]
        return [EnrolmentClip(z[f"vertices_{i}"].astype(np.float32), z[f"audio_{i}"].astype(np.float32),
                              z[f"template_{i}"].astype(np.float32) if f"template_{i}" in z.files else None)
                for i in range(int(z["n_clips"]))]


def enrolment_result(profile_dir: Path) -> dict | None:
    """What the finished job reports: the profile's gain on the references' held-out part."""
    try:
        info = json.loads((profile_dir / "profile.json").read_text())
    except (OSError, ValueError):
        return None
    keys = ("gain", "n_clips", "n_uploaded_clips", "clip_seconds", "seconds", "template_sealing")
    return {k: info[k] for k in keys if k in info} or None


class VideoProblem(Exception):
    """The uploaded video is unusable (no face, several faces, face lost, no audio, too short ...)."""

    def __init__(self, code: str, title: str, message: str):
        super().__init__(message)
        self.code, self.title = code, title


def track_video_clip(path: Path, model_dir: Path, progress: Progress, generic_animator: Callable | None = None,
                     neutral_seconds: float = 0.0, lift_config: LiftConfig | None = None):
    """Video file -> (vertices (T,468,3) 30 fps, audio 16 kHz, neutral template) with tracking.video
    (PyAV + mediapipe). Progress: decoding 0.02, tracking 0.02..0.24. ``generic_animator``: returns a runtime
    Animator of model_dir, for the generic style's level; called only when the model has an expression basis
    (a job with several clips passes one cached provider, so the model loads once; None: loaded here if needed).
    ``neutral_seconds``: the clip starts with that long a hold of the person's relaxed, silent face
    (neutral_from_hold): its mean is the neutral face and the rest is the clip; 0: the neutral is estimated.
    ``lift_config``: the tracking's settings (None: its defaults)."""
    from imitator.face.topology import Topology
    from imitator.tracking.lift import LiftConfig, blend_neutral_level, load_basis
    from imitator.tracking.video import VideoError, track_video

    lift_config = lift_config or LiftConfig()
    template = Topology.load(model_dir / "topology.npz").template
    basis = load_basis(model_dir)   # absent (older models): mediapipe's own 3-D landmarks are used
    progress("decoding", 0.02)

    def on_progress(stage: str, frac: float) -> None:
        progress(stage, 0.02 + 0.22 * float(frac) if stage == "tracking" else 0.02)

    try:
        clip = track_video(path, template=template, progress=on_progress, basis=basis, lift_config=lift_config)
    except VideoError as e:
        raise VideoProblem(e.code, e.title, str(e))
    log.info("tracked video: %s", {k: v for k, v in clip.info.items() if k != "source"})
    if neutral_seconds > 0:
        vertices, audio, neutral = held_neutral_motion(clip.vertices, clip.audio, neutral_seconds, basis, lift_config)
        progress("tracking", 0.25)
        return vertices, audio, neutral
    neutral = clip.template
    share = lift_config.generic_level_share
    if basis is not None and share > 0:
        # The video never shows the neutral face: part of where it lies is taken from what the generic style
        # does on this clip's speech (tracking.lift.LiftConfig.generic_level_share).
        generic = _runtime(model_dir, generic_animator).animate(clip.audio)
        neutral = blend_neutral_level(clip.vertices, clip.template, generic.vertices - generic.template[None], share)
    progress("tracking", 0.25)
    return clip.vertices, clip.audio, neutral


def held_neutral_motion(vertices: np.ndarray, audio: np.ndarray, neutral_seconds: float, basis,
                        lift_config: LiftConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tracked clip that starts with a neutral hold -> (speech part's vertices, its audio, neutral face): the hold's
    mean is the neutral (neutral_from_hold), and with an expression basis the motion's depth is predicted again from
    its x/y against that seen neutral (tracking.lift.depth_from_image_motion), which predicts it better than the
    lift did."""
    from imitator.tracking.lift import depth_from_image_motion
    vertices, audio, neutral = neutral_from_hold(vertices, audio, neutral_seconds)
    if basis is not None and lift_config.depth_from_xy_sigma_mm > 0:
        vertices = depth_from_image_motion(vertices, neutral, basis, lift_config.components,
                                           lift_config.depth_from_xy_sigma_mm)
    return vertices, audio, neutral


HOLD_EDGE_SHARE = 1 / 6        # of the hold, left out at each end: the recording's start, the move to speech
HOLD_SPEECH_RATIO = 0.25       # hold loudness over the speech's (90th percentiles of 20 ms RMS): speech heard


def neutral_from_hold(vertices: np.ndarray, audio: np.ndarray, seconds: float, fps: int = 30,
                      sr: int = 16000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A clip that starts with ``seconds`` of the person's relaxed, silent face -> (speech part's vertices, its
    audio, neutral face). A speaking video never shows the neutral face, and where it lies was estimated
    (tracking.lift's neutral level) with errors of about 1 mm on the lips; a calibration hold shows it, as
    face-capture apps calibrate a neutral pose. Measured in docs/enrolment.md ("A neutral hold"). A hold that
    cannot be used raises VideoProblem (the job's problem)."""
    from .video_enrolment import MIN_SPEECH_AFTER_HOLD_S
    hold = int(round(seconds * fps))
    edge = max(2, int(round(hold * HOLD_EDGE_SHARE)))
    if hold - 2 * edge < 5:
        raise VideoProblem("neutral-hold-too-short", "Neutral hold too short",
                           f"a neutral hold of {seconds:g} s is too short to measure the face; hold it for "
                           "at least 0.5 s")
    if len(vertices) - hold < MIN_SPEECH_AFTER_HOLD_S * fps:
        raise VideoProblem("clip-too-short", "Clip too short",
                           f"after the {seconds:g} s neutral hold the video has "
                           f"{max(0, len(vertices) - hold) / fps:.1f} s of speech; record more speech")
    split = int(round(hold * sr / fps))
    frame = sr // 50
    rms = lambda x: np.sqrt(np.mean(x[: len(x) // frame * frame].reshape(-1, frame).astype(np.float64) ** 2, axis=1))  # noqa: E731
    held, spoken = rms(audio[:split]), rms(audio[split:])
    loud = float(np.percentile(spoken, 90)) if len(spoken) else 0.0
    if loud > 0 and len(held) and float(np.percentile(held, 90)) > HOLD_SPEECH_RATIO * loud:
        at = float(np.argmax(held > HOLD_SPEECH_RATIO * loud)) * frame / sr
        raise VideoProblem("speech-in-neutral-hold", "Speech during the neutral hold",
                           f"speech was heard at {at:.2f} s, inside the {seconds:g} s neutral hold at the "
                           "start: hold a relaxed, closed mouth in silence that long before speaking, or "
                           "send a shorter neutral_seconds (0: no hold)")
    neutral = np.asarray(vertices[edge: hold - edge], np.float64).mean(0).astype(np.float32)
    return vertices[hold:], audio[split:], neutral


def _load_pipeline(spec: str) -> Callable:
    mod, _, fn = spec.partition(":")
    return getattr(importlib.import_module(mod), fn)


def _runtime(model_dir: Path, provider: Callable | None):
    """The job's runtime Animator of model_dir from ``provider`` (run_job's cached loader), or a new one."""
    if provider is not None:
        return provider()
    from imitator.runtime.animator import Animator
    return Animator(model_dir, threads=1)


def smoke_test_profile(model_dir: Path, profile_dir: Path, audio: np.ndarray, runtime: Callable | None = None) -> None:
    """Load the new profile with the runtime and animate a second of the clip's audio. ``runtime``: returns the
    job's runtime Animator of model_dir (None: one is loaded here)."""
    from imitator.runtime.profile import BASIS_FILE, MOTION_FILE
    for name in (MOTION_FILE, BASIS_FILE):
        if not (profile_dir / name).exists():
            raise UserFacingError(f"adaptation produced no {name}")
    anim = _runtime(model_dir, runtime).animate(audio[:16000].astype(np.float32), profile_dir=profile_dir)
    if not np.all(np.isfinite(anim.vertices)):
        raise UserFacingError("the adapted profile produces non-finite vertices; try a different clip")


def run_job(job_id: str, data_dir: Path, run_dir: Path, model_dir: Path, pipeline: str,
            adapt_config: dict | None = None, lease_owner: str | None = None, attempt: int = 1,
            stop: StopSignal | None = None) -> int:
    """lease_owner: fleet mode (service/fleet_worker.py started us for that worker's claim, attempt `attempt`).
    Then a stop keeps the job's inputs (the job may be claimed again, by any worker) and every write to the job
    is conditional on still holding it. stop: the installed SIGTERM handler (stop_with_parent), if any."""
    stop = stop or StopSignal()
    # the server's database: its IMITATOR_DATABASE_URL (the dispatcher sets it for us), else its SQLite file
    store = stop.guard(open_store(os.environ.get("IMITATOR_DATABASE_URL"), Path(data_dir) / "imitator.sqlite3"))
    blobs = stop.guard(open_blob_store(Path(data_dir), BlobConfig.from_env()))   # the server's (blobs.blob_env)
    job = store.get_job(job_id)
    if job is None or job.status != "running" or (lease_owner is not None and job.lease_owner != lease_owner):
        log.error("job %s is not running (%s) for us; nothing to do", job_id, job and job.status)
        return 0
    fail = lambda error: store.fail_job(job_id, error, lease_owner=lease_owner)  # noqa: E731

    def progress(stage: str, frac: float) -> None:
        if not store.update_job_progress(job_id, stage, frac):
            raise JobCancelled()

    staging = None
    try:
        progress("loading input", 0.01)
        pipeline_progress = progress
        from imitator.runtime.animator import Animator
        # the runtime, loaded once on first use: the generic style's level of every video clip (models without
        # an expression basis never need it) and the new profile's smoke test
        runtime_animator = functools.cache(lambda: Animator(Path(model_dir), threads=1))
        if job.input_key.endswith("/input.video"):   # video enrolment: track the faces here, not in the API
            from .video_enrolment import read_video_meta
            names, neutral_seconds = read_video_meta(blobs.get_bytes(f"jobs/{job_id}/input.json"))
            clips = []
            for i, name in enumerate(names):
                span = (0.25 * i / len(names), 0.25 * (i + 1) / len(names))
                clip_progress = lambda stage, frac, lo=span[0], hi=span[1]: progress(  # noqa: E731
                    stage if len(names) == 1 else f"{stage} (clip {i + 1} of {len(names)})",
                    lo + (hi - lo) * min(1.0, max(0.0, (frac - 0.02) / 0.23)))
                try:
                    clips.append(EnrolmentClip(*track_video_clip(blobs.local_path(f"jobs/{job_id}/{name}"),
                                                                 Path(model_dir), clip_progress, runtime_animator,
                                                                 neutral_seconds=neutral_seconds)))
                except VideoProblem as e:
                    if len(names) > 1:
                        raise VideoProblem(e.code, e.title, f"clip {i + 1} of {len(names)}: {e}")
                    raise
            pipeline_progress = lambda stage, frac: progress(stage, min(0.9, 0.25 + 0.7 * float(frac)))  # noqa: E731
        else:
            clips = load_npz_clips(blobs.local_path(job.input_key))
        previous = store.get_profile(job.owner, job.profile_id)
        if previous is None:
            raise JobCancelled()
        staging = blobs.new_staging_dir(job_id)   # named after the job: the dispatcher removes it if we are killed
        _load_pipeline(pipeline)(Path(run_dir), Path(model_dir), clips, staging, pipeline_progress,
                                adapt_config=adapt_config_for(job.input_key.endswith("/input.video"), adapt_config))
        progress("verifying", 0.92)
        smoke_test_profile(Path(model_dir), staging, clips[0].audio, runtime_animator)
        result = enrolment_result(staging)
        if job.input_key.endswith("/input.video") and result is not None:
            # where each video's neutral face came from (docs/video.md, the neutral level)
            result["neutral_face"] = (f"the first {neutral_seconds:g} s of each video (a neutral hold)"
                                      if neutral_seconds > 0 else "estimated (the video shows no neutral hold)")
        (staging / "profile.json").exists() or (staging / "profile.json").write_text(
            json.dumps({"profile_id": job.profile_id, "job_id": job_id}))
        progress("publishing", 0.97)
        # one directory per attempt: a redelivered job never publishes over what an earlier attempt left
        key = f"profiles/{job.profile_id}/versions/{job_id}" + (f".{attempt}" if attempt > 1 else "")
        blobs.publish_dir(staging, key)
        staging = None
        version = store.complete_enrolment(job_id, key, result=result, lease_owner=lease_owner)
        if version is None:  # cancelled, profile deleted, or (fleet) completed or taken over by another attempt
            blobs.delete(key)
            return 0
        _prune_versions(blobs, job.profile_id, keep={key, previous.version_key})
        log.info("job %s: profile %s now at version %d", job_id, job.profile_id, version)
        return 0
    except JobCancelled:
        log.info("job %s cancelled", job_id)
        return 0
    except Stopped:
        log.info("job %s: worker stopped (SIGTERM)", job_id)
        return 128 + signal.SIGTERM
    except BaseException as e:
        if stop.requested:   # whatever the stop broke on its way out is not the job's failure: the stopper records it
            log.info("job %s: worker stopped (SIGTERM; then %s)", job_id, type(e).__name__)
            return 128 + signal.SIGTERM
        return _fail_for(e, fail)
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if lease_owner is None:
            blobs.delete(f"jobs/{job_id}")  # the user's clip and speech are not kept after the job
        # fleet mode: the worker that started us deletes them once the job has ended (a stopped attempt needs them)


def _fail_for(e: BaseException, fail: Callable[[str], object]) -> int:
    """Record why the job failed: the message a user can act on where there is one."""
    if isinstance(e, UserFacingError):
        fail(str(e))
        return 0
    if isinstance(e, VideoProblem):
        from .video_enrolment import encode_job_problem
        fail(encode_job_problem(e.code, e.title, str(e)))
        return 0
    traceback.print_exc()
    if isinstance(e, (ValueError, RuntimeError)):
        fail(f"enrolment failed: {e}"[:500])
        return 0
    fail(f"enrolment failed with an internal error ({type(e).__name__}); see the server log")
    return 1


def _prune_versions(blobs: BlobStore, profile_id: str, keep: set) -> None:
    for name in blobs.children(f"profiles/{profile_id}/versions"):
        if f"profiles/{profile_id}/versions/{name}" not in keep:
            blobs.delete(f"profiles/{profile_id}/versions/{name}")


def wait_for_job(pipeline: str) -> tuple[str, int | None] | None:
    """Standby: do the imports the job will need, then wait for the job, one line on stdin (service/standby.py):
    "JOB_ID" or, from a fleet worker, "JOB_ID ATTEMPT". None when stdin closes first (the dispatcher stopped)."""
    from imitator.runtime.animator import Animator  # noqa: F401  onnxruntime, for every job
    warm_up = getattr(_load_pipeline(pipeline), "warm_up", None)
    if warm_up is not None:
        warm_up()
    parts = sys.stdin.readline().split()
    if not parts:
        return None
    return parts[0], int(parts[1]) if len(parts) > 1 else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.worker")
    job = ap.add_mutually_exclusive_group(required=True)
    job.add_argument("--job")
    job.add_argument("--standby", action="store_true",
                     help="import what a job needs, then read its id from stdin (service.jobs.JobDispatcher)")
    ap.add_argument("--data-dir", required=True, type=Path)
    ap.add_argument("--run-dir", required=True, type=Path)
    ap.add_argument("--model-dir", required=True, type=Path)
    ap.add_argument("--pipeline", default="imitator.service.worker:adapt_and_export")
    ap.add_argument("--adapt-config", default="{}", help="AdaptConfig overrides (JSON)")
    ap.add_argument("--parent-pid", type=int, help="stop when this process (the API server) dies")
    ap.add_argument("--lease-owner", help="fleet mode: the `imitator worker` whose claim this is")
    ap.add_argument("--attempt", type=int, default=1, help="fleet mode: which claim of the job this is")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(levelname)s %(message)s")
    stop = StopSignal()
    if a.parent_pid is not None:
        stop_with_parent(a.parent_pid, stop)
    job_id, attempt = a.job, a.attempt
    if a.standby:
        try:
            handed = wait_for_job(a.pipeline)
        except Stopped:
            return 128 + signal.SIGTERM
        if handed is None:
            log.info("standby: no job came (stdin closed)")
            return 0
        job_id, attempt = handed[0], handed[1] or a.attempt
        log.info("standby: took job %s", job_id)
    return run_job(job_id, a.data_dir, a.run_dir, a.model_dir, a.pipeline, json.loads(a.adapt_config),
                   lease_owner=a.lease_owner, attempt=attempt, stop=stop)


if __name__ == "__main__":
    sys.exit(main())
