"""Enrolment worker: ``python -m imitator.service.worker --job ID --data-dir D --run-dir R --model-dir M``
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
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from imitator.enrolment.nonverbal import save_profile_style
from imitator.enrolment.pipeline import (
    EnrolmentClip,
    UserFacingError,
    adapt_and_export,
    adapt_config_for,
    smoke_test_profile,
)
from imitator.enrolment.video import VideoProblem, track_video_enrolment

from .blobs import BlobStore, open_blob_store
from .settings import Settings
from .sql_store import open_store

log = logging.getLogger("imitator.worker")


class JobCancelled(Exception):
    pass


class Stopped(BaseException):
    """SIGTERM: the dispatcher stopped the job (timeout, cancel, shutdown) and records why, or the server died
    and its next start does. Either way the worker only cleans up."""


PR_SET_PDEATHSIG = 1  # linux/prctl.h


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

    def _on_term(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:  # one clean-up, not cut short by a second SIGTERM
            return
        self.requested = True
        if self._depth:
            self._pending = True
            return
        raise Stopped()

    @contextmanager
    def shielded(self) -> Iterator[None]:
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
    def __init__(self, target: Any, stop: StopSignal) -> None:
        self._target, self._stop = target, stop

    def __getattr__(self, name: str) -> Any:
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
    time.sleep(10)  # a main thread stuck in native code never runs the clean-up: do not linger regardless
    os._exit(1)


def load_npz_clips(path: Path) -> list[EnrolmentClip]:
    """The API's validated job input: n_clips + vertices_i/audio_i[/template_i] (older jobs: one clip,
    vertices/audio[/template])."""
    with np.load(path, allow_pickle=False) as z:
        if "n_clips" not in z.files:
            return [
                EnrolmentClip(
                    z["vertices"].astype(np.float32),
                    z["audio"].astype(np.float32),
                    z["template"].astype(np.float32) if "template" in z.files else None,
                )
            ]
        return [
            EnrolmentClip(
                z[f"vertices_{i}"].astype(np.float32),
                z[f"audio_{i}"].astype(np.float32),
                z[f"template_{i}"].astype(np.float32) if f"template_{i}" in z.files else None,
            )
            for i in range(int(z["n_clips"]))
        ]


def enrolment_result(profile_dir: Path) -> dict | None:
    """What the finished job reports: the profile's gain on the references' held-out part."""
    try:
        info = json.loads((profile_dir / "profile.json").read_text())
    except (OSError, ValueError):
        return None
    keys = ("gain", "n_clips", "n_uploaded_clips", "clip_seconds", "seconds", "template_sealing")
    return {k: info[k] for k in keys if k in info} or None


def resolve_pipeline(test_pipeline: str | None) -> Callable:
    """The enrolment pipeline a job runs: imitator.enrolment's adapt_and_export, or the test hook's stand-in
    ("module:function", Settings.test_enrolment_pipeline; never set in production)."""
    if not test_pipeline:
        return adapt_and_export
    mod, _, fn = test_pipeline.partition(":")
    return getattr(importlib.import_module(mod), fn)


def run_job(
    job_id: str,
    settings: Settings,
    pipeline: Callable,
    lease_owner: str | None = None,
    attempt: int = 1,
    stop: StopSignal | None = None,
) -> int:
    """settings: the server's (its database and blob store reach us in the environment: processes.start_worker).
    lease_owner: fleet mode (service/fleet_worker.py started us for that worker's claim, attempt `attempt`).
    Then a stop keeps the job's inputs (the job may be claimed again, by any worker) and every write to the job
    is conditional on still holding it. stop: the installed SIGTERM handler (stop_with_parent), if any."""
    stop = stop or StopSignal()
    data_dir, run_dir, model_dir, adapt_config = (
        settings.data_dir,
        settings.run_dir,
        settings.model_dir,
        settings.adapt_config,
    )
    store = stop.guard(open_store(settings.database_url, settings.db_path))
    blobs = stop.guard(open_blob_store(Path(data_dir), settings.blob_config))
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
        if job.input_key.endswith("/input.video"):  # video enrolment: track the faces here, not in the API
            from .video_enrolment import read_video_meta

            names, neutral_seconds = read_video_meta(blobs.get_bytes(f"jobs/{job_id}/input.json"))
            clips = []
            for i, name in enumerate(names):
                span = (0.25 * i / len(names), 0.25 * (i + 1) / len(names))

                def clip_progress(
                    stage: str, frac: float, lo: float = span[0], hi: float = span[1], clip: int = i + 1
                ) -> None:
                    progress(
                        stage if len(names) == 1 else f"{stage} (clip {clip} of {len(names)})",
                        lo + (hi - lo) * min(1.0, max(0.0, (frac - 0.02) / 0.23)),
                    )

                try:
                    clips.append(
                        track_video_enrolment(
                            blobs.local_path(f"jobs/{job_id}/{name}"),
                            Path(model_dir),
                            clip_progress,
                            runtime_animator,
                            neutral_seconds=neutral_seconds,
                        )
                    )
                except VideoProblem as e:
                    if len(names) > 1:
                        raise VideoProblem(e.code, e.title, f"clip {i + 1} of {len(names)}: {e}") from e
                    raise
            pipeline_progress = lambda stage, frac: progress(stage, min(0.9, 0.25 + 0.7 * float(frac)))  # noqa: E731
        else:
            clips = load_npz_clips(blobs.local_path(job.input_key))
        previous = store.get_profile(job.owner, job.profile_id)
        if previous is None:
            raise JobCancelled()
        staging = blobs.new_staging_dir(job_id)  # named after the job: the dispatcher removes it if we are killed
        pipeline(
            Path(run_dir),
            Path(model_dir),
            clips,
            staging,
            pipeline_progress,
            adapt_config=adapt_config_for(job.input_key.endswith("/input.video"), adapt_config),
        )
        progress("verifying", 0.92)
        smoke_test_profile(Path(model_dir), staging, clips[0].audio, runtime_animator)
        # the person's blinks, head motion and brows, in every version (docs/gestures.md, "The person's own style")
        nonverbal = save_profile_style(staging, clips)
        result = enrolment_result(staging)
        if job.input_key.endswith("/input.video") and result is not None:
            # where each video's neutral face came from (docs/video.md, the neutral level)
            result["neutral_face"] = (
                f"the first {neutral_seconds:g} s of each video (a neutral hold)"
                if neutral_seconds > 0
                else "estimated (the video shows no neutral hold)"
            )
        result = {**(result or {}), "nonverbal": nonverbal}
        (staging / "profile.json").exists() or (staging / "profile.json").write_text(
            json.dumps({"profile_id": job.profile_id, "job_id": job_id})
        )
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
        if stop.requested:  # whatever the stop broke on its way out is not the job's failure: the stopper records it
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
    from .jobs import describe_exception, scrub  # messages without paths or URL credentials

    if isinstance(e, (ValueError, RuntimeError)):
        fail(f"enrolment failed: {scrub(str(e), 500)}")
        return 0
    fail(f"enrolment failed with an internal error ({describe_exception(e)}); see the server log")
    return 1


def _prune_versions(blobs: BlobStore, profile_id: str, keep: set) -> None:
    for name in blobs.children(f"profiles/{profile_id}/versions"):
        if f"profiles/{profile_id}/versions/{name}" not in keep:
            blobs.delete(f"profiles/{profile_id}/versions/{name}")


def wait_for_job(pipeline: Callable) -> tuple[str, int | None] | None:
    """Standby: do the imports the job will need, then wait for the job, one line on stdin (service/standby.py):
    "JOB_ID" or, from a fleet worker, "JOB_ID ATTEMPT". None when stdin closes first (the dispatcher stopped)."""
    from imitator.runtime.animator import Animator  # noqa: F401  onnxruntime, for every job

    warm_up = getattr(pipeline, "warm_up", None)
    if warm_up is not None:
        warm_up()
    parts = sys.stdin.readline().split()
    if not parts:
        return None
    return parts[0], int(parts[1]) if len(parts) > 1 else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m imitator.service.worker")
    job = ap.add_mutually_exclusive_group(required=True)
    job.add_argument("--job")
    job.add_argument(
        "--standby",
        action="store_true",
        help="import what a job needs, then read its id from stdin (service.jobs.JobDispatcher)",
    )
    ap.add_argument("--data-dir", required=True, type=Path)
    ap.add_argument("--run-dir", required=True, type=Path)
    ap.add_argument("--model-dir", required=True, type=Path)
    ap.add_argument(
        "--test-pipeline",
        help="tests only: 'module:function' run instead of the real enrolment "
        "pipeline (Settings.test_enrolment_pipeline)",
    )
    ap.add_argument("--adapt-config", default="{}", help="AdaptConfig overrides (JSON)")
    ap.add_argument("--parent-pid", type=int, help="stop when this process (the API server) dies")
    ap.add_argument("--lease-owner", help="fleet mode: the `imitator worker` whose claim this is")
    ap.add_argument("--attempt", type=int, default=1, help="fleet mode: which claim of the job this is")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(levelname)s %(message)s")
    stop = StopSignal()
    if a.parent_pid is not None:
        stop_with_parent(a.parent_pid, stop)
    # the server's settings: these from its argv, its database and blob store from the environment it gave us
    settings = Settings(
        data_dir=a.data_dir,
        run_dir=a.run_dir,
        model_dir=a.model_dir,
        adapt_config=json.loads(a.adapt_config),
        test_enrolment_pipeline=a.test_pipeline,
    )
    pipeline = resolve_pipeline(settings.test_enrolment_pipeline)
    job_id, attempt = a.job, a.attempt
    if a.standby:
        try:
            handed = wait_for_job(pipeline)
        except Stopped:
            return 128 + signal.SIGTERM
        if handed is None:
            log.info("standby: no job came (stdin closed)")
            return 0
        job_id, attempt = handed[0], handed[1] or a.attempt
        log.info("standby: took job %s", job_id)
    return run_job(job_id, settings, pipeline, lease_owner=a.lease_owner, attempt=attempt, stop=stop)


if __name__ == "__main__":
    sys.exit(main())
