"""Enrolment job dispatch in the API process.

Jobs live in the metadata store, so they survive a restart: queued jobs are picked up again, jobs
that were *running* when the server stopped are marked failed with ``INTERRUPTED_ERROR`` (their
worker process died with the server; adaptation is not resumable, so the honest answer is to ask
for a resubmit, and the profile's previous version keeps serving).

Each job runs in its own ``python -m service.worker`` subprocess (the only place torch is
imported). The worker reports stage/progress straight into the store; the dispatcher only starts
processes, enforces the timeout, stops workers whose job was cancelled (profile deleted), and
marks a job failed if its worker exits without finishing it.
"""
from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .problems import ProblemError, not_found
from .settings import Settings
from .storage import INTERRUPTED_ERROR, MetadataStore

log = logging.getLogger("imitator.service")


def queue_enrolment(svc, owner: str, profile_id: str, job_id: str, input_key: str) -> None:
    """Queue an enrolment job whose input is already stored under jobs/<job_id>/, and wake the
    dispatcher. Nothing is left behind on refusal: the input is deleted, then 404 (the profile is
    gone) or 409 (it already has a queued or running enrolment)."""
    if svc.store.create_enrolment_job(owner, profile_id, job_id, input_key) is None:
        svc.blobs.delete(f"jobs/{job_id}")
        if svc.store.get_profile(owner, profile_id) is None:
            raise not_found("profile")
        raise ProblemError(409, "enrolment-in-progress", "this profile already has an enrolment queued or running")
    svc.metrics.jobs_submitted.inc()
    svc.dispatcher.wake()


@dataclass
class _Running:
    job_id: str
    proc: subprocess.Popen
    started: float
    log_path: Path


def _tail(path: Path, n: int = 800) -> str:
    try:
        return path.read_text(errors="replace")[-n:].strip()
    except OSError:
        return ""


class JobDispatcher:
    def __init__(self, settings: Settings, store: MetadataStore, metrics=None, blobs=None, poll_s: float = 0.25):
        self.settings = settings
        self.store = store
        self.metrics = metrics
        self.blobs = blobs
        self.poll_s = poll_s
        self._running: dict[str, _Running] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.log_dir = Path(settings.data_dir) / "logs"

    # lifecycle
    def recover(self) -> list[str]:
        ids = self.store.fail_running_jobs(INTERRUPTED_ERROR)
        for j in ids:
            log.warning("job %s was running when the server stopped; marked failed", j)
        return ids

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._loop, name="imitator-jobs", daemon=True)
        self._thread.start()

    def stop(self, grace_s: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread:
            self._thread.join(timeout=grace_s + 5)
        for r in list(self._running.values()):
            self._terminate(r, grace_s)
            self.store.fail_job(r.job_id, INTERRUPTED_ERROR)
        self._running.clear()

    def wake(self) -> None:
        self._wake.set()

    # loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:
                log.exception("job dispatcher tick failed")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _tick(self) -> None:
        now = time.monotonic()
        for job_id, r in list(self._running.items()):
            rc = r.proc.poll()
            if rc is not None:
                del self._running[job_id]
                job = self.store.get_job(job_id)
                if job and job.status in ("queued", "running"):
                    tail = _tail(r.log_path)
                    log.error("enrolment worker for job %s exited with %s without finishing:\n%s", job_id, rc, tail)
                    self.store.fail_job(job_id, f"enrolment worker exited unexpectedly (exit code {rc})")
                self._count_finished(job_id)
                if self.blobs is not None:
                    self.blobs.delete(f"jobs/{job_id}")  # inputs are not kept once a job has ended
                continue
            if now - r.started > self.settings.job_timeout_s:
                log.error("job %s exceeded %ss; stopping its worker", job_id, self.settings.job_timeout_s)
                self._terminate(r)
                self.store.fail_job(job_id, f"enrolment took longer than {self.settings.job_timeout_s:g} s")
                continue
            job = self.store.get_job(job_id)
            if job is None or job.status != "running":  # cancelled, e.g. profile deleted
                self._terminate(r)
        while len(self._running) < self.settings.workers and not self._stop.is_set():
            job = self.store.claim_next_job()
            if job is None:
                break
            self._spawn(job.id)

    def _count_finished(self, job_id: str) -> None:
        if self.metrics is None:
            return
        job = self.store.get_job(job_id)
        if job is not None:
            self.metrics.jobs_finished.labels(job.status).inc()

    def _spawn(self, job_id: str) -> None:
        s = self.settings
        log_path = self.log_dir / f"{job_id}.log"
        cmd = [sys.executable, "-m", "imitator.service.worker", "--job", job_id, "--data-dir", str(s.data_dir),
               "--run-dir", str(s.run_dir), "--model-dir", str(s.model_dir), "--pipeline", s.enrolment_pipeline,
               "--adapt-config", json.dumps(s.adapt_config)]
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=str(s.data_dir), start_new_session=True)
        self._running[job_id] = _Running(job_id, proc, time.monotonic(), log_path)
        log.info("job %s: started enrolment worker pid %d", job_id, proc.pid)

    @staticmethod
    def _terminate(r: _Running, grace_s: float = 5.0) -> None:
        if r.proc.poll() is not None:
            return
        r.proc.terminate()
        try:
            r.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            r.proc.kill()
            r.proc.wait(timeout=5)
