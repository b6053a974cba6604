"""Enrolment job dispatch in the API process.

Jobs live in the metadata store, so they survive a restart: queued jobs are picked up again, jobs
that were *running* when the server stopped are marked failed with ``INTERRUPTED_ERROR`` (their
worker process died with the server; adaptation is not resumable, so the honest answer is to ask
for a resubmit, and the profile's previous version keeps serving).

Each job runs in its own ``python -m imitator.service.worker`` subprocess (the only place torch is
imported). The worker reports stage/progress straight into the store; the dispatcher only starts
processes, enforces the timeout, stops workers whose job was cancelled (profile deleted), and
marks a job failed if its worker exits without finishing it.

With ``standby_worker`` (the default) one worker is started ahead while no job runs and takes the next
job (service/standby.py).

A job the dispatcher claimed stays in ``_running`` until the store says it has ended: a failure
while reaping one (a short storage outage) is retried on the next tick instead of forgetting the
job, which would leave it ``running`` (and its profile refusing enrolments) until a restart. The
user's inputs and the job's staging directory are deleted whenever a job ends, however it ends.
"""

from __future__ import annotations

import logging
import re
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from .blobs import leftover_job_ids
from .problems import ProblemError, not_found
from .processes import log_tail, start_worker, terminate
from .settings import Settings
from .standby import Standby
from .storage import INTERRUPTED_ERROR, BlobStore, MetadataStore, OwnerQueueFull

if TYPE_CHECKING:
    from .deps import Services
    from .metrics import Metrics

log = logging.getLogger("imitator.service")


QUEUE_FULL_RETRY_S = 60  # an enrolment takes minutes: a minute is the soonest a slot is likely to free


def queue_full(limit: int) -> ProblemError:
    return ProblemError(
        429,
        "too-many-jobs",
        f"this API key already has {limit} enrolments queued or running (the limit, "
        "IMITATOR_MAX_QUEUED_JOBS_PER_KEY); retry when one has finished",
        "Too many jobs",
        headers={"Retry-After": str(QUEUE_FULL_RETRY_S)},
    )


def check_owner_queue(svc: Services, owner: str) -> None:
    """429 before an enrolment's uploads are decoded when the key's queue is already full (queue_enrolment
    checks again, in the transaction that queues the job)."""
    limit = svc.settings.max_queued_jobs_per_key
    if svc.store.active_job_count(owner) >= limit:
        raise queue_full(limit)


def discard_job_input(blobs: BlobStore, job_id: str) -> None:
    """Delete a job's inputs; a storage failure is logged, not raised (the orphan reaper removes them later), so
    it never hides the error that made the job fail."""
    try:
        blobs.delete(f"jobs/{job_id}")
    except OSError as e:
        log.warning("job %s: could not delete its inputs (%s); the blob reaper will", job_id, e)


def queue_enrolment(svc: Services, owner: str, profile_id: str, job_id: str, input_key: str) -> None:
    """Queue an enrolment job whose input is already stored under jobs/<job_id>/, and wake the
    dispatcher. Nothing is left behind on refusal: the input is deleted, then 404 (the profile is
    gone), 409 (it already has a queued or running enrolment) or 429 (the key has its limit of them)."""
    limit = svc.settings.max_queued_jobs_per_key
    try:
        created = svc.store.create_enrolment_job(owner, profile_id, job_id, input_key, max_active_per_owner=limit)
    except OwnerQueueFull:
        discard_job_input(svc.blobs, job_id)
        raise queue_full(limit) from None
    except BaseException:  # the database failed: the input must not outlive the job that never was
        discard_job_input(svc.blobs, job_id)
        raise
    if created is None:
        discard_job_input(svc.blobs, job_id)
        if svc.store.get_profile(owner, profile_id) is None:
            raise not_found("profile")
        raise ProblemError(409, "enrolment-in-progress", "this profile already has an enrolment queued or running")
    svc.metrics.jobs_submitted.inc()
    svc.dispatcher.submit(job_id)  # embedded: wakes the dispatcher; fleet mode: sends it to the queue


_PATH = re.compile(r"(?<![\w:/.])(?:/[^\s'\":,)/]+)+/?")  # absolute paths in a message (not URLs): not for users
_CREDENTIALS = re.compile(r"(\w+://)[^/@\s]+@")  # user:password@ in a URL


def exit_reason(returncode: int | None, log_path: Path) -> str:
    """Why a worker exited without ending its job: the exit code, and the exception its log ends with (class and a
    short message, paths and URL credentials removed), e.g. "exit code 1: ModuleNotFoundError: No module ..."."""
    cause = last_exception(log_tail(log_path, 8000))
    return f"enrolment worker exited unexpectedly (exit code {returncode}{': ' + cause if cause else ''})"


def last_exception(log_text: str) -> str | None:
    """The "Class: message" line that ends the log's last Python traceback; None without one."""
    lines = log_text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("Traceback (most recent call last):")]
    if not starts:
        return None
    for line in lines[starts[-1] + 1 :]:
        if line and not line[0].isspace() and not line.startswith("^"):
            cls, sep, msg = line.partition(": ")
            cls = cls.rsplit(".", 1)[-1]  # psycopg.errors.OperationalError -> OperationalError
            if not cls.isidentifier():
                return None
            msg = scrub(msg)
            return f"{cls}: {msg}" if sep and msg else cls
    return None


def scrub(message: str, limit: int = 200) -> str:
    """An error message fit for a job's reason: its first line, no absolute paths or URL credentials, at most `limit`
    characters."""
    first = message.strip().split("\n", 1)[0].strip()  # psycopg adds hints on further lines
    return _PATH.sub("<path>", _CREDENTIALS.sub(r"\1", first))[:limit]


def describe_exception(e: BaseException) -> str:
    """ "Class: short message" of an exception, scrubbed (the worker's reason for a failure it did not foresee)."""
    msg = scrub(str(e))
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


@dataclass
class _Running:
    job_id: str
    proc: subprocess.Popen | None  # None: no worker process (it could not be started, or was lost)
    started: float
    log_path: Path
    reason: str | None = None  # why the dispatcher ended the job; None: the worker exited by itself


class Dispatcher(Protocol):
    """What the API drives: JobDispatcher (embedded) or service.leases.FleetDispatcher (fleet mode)."""

    def recover(self) -> list[str]: ...
    def start(self) -> None: ...
    def stop(self, grace_s: float = 5.0) -> None: ...
    def wake(self) -> None: ...
    def submit(self, job_id: str) -> None: ...


class JobDispatcher:
    def __init__(
        self,
        settings: Settings,
        store: MetadataStore,
        metrics: Metrics | None = None,
        blobs: BlobStore | None = None,
        poll_s: float = 0.25,
    ):
        self.settings = settings
        self.store = store
        self.metrics = metrics
        self.blobs = blobs
        self.poll_s = poll_s
        self._running: dict[str, _Running] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._draining = threading.Event()  # the server is stopping: claim no new job (running ones go on)
        self._thread: threading.Thread | None = None
        self.log_dir = Path(settings.data_dir) / "logs"
        self._standby = Standby(self.log_dir, self._start_worker)

    # lifecycle
    def recover(self) -> list[str]:
        ids = self.store.fail_running_jobs(INTERRUPTED_ERROR)
        for j in ids:
            log.warning("job %s was running when the server stopped; marked failed", j)
        # Inputs of every job that will not run again (interrupted now, or ended while its cleanup failed or
        # the server was killed) go; queued jobs keep theirs. Nothing is uploading yet at start-up.
        for job_id in leftover_job_ids(self.blobs):
            job = self.store.get_job(job_id)
            if job is None or job.status != "queued":
                self._discard_inputs(job_id)
        self._standby.remove_stale_logs()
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
            try:
                if self._alive(r):
                    r.reason = r.reason or INTERRUPTED_ERROR
                    self._terminate(r, grace_s)
                self._finish(r)
            except Exception:  # the next start's recover() fails the job and deletes its inputs
                log.exception("job %s: could not end it at shutdown", r.job_id)
        self._running.clear()
        self._standby.drop()

    def wake(self) -> None:
        self._wake.set()

    def drain(self) -> None:
        """From SIGTERM on, no queued job is started (it stays queued for the next start); stop() ends the rest."""
        self._draining.set()

    def submit(self, job_id: str) -> None:
        self._wake.set()  # the job is in the store: the loop claims it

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
        for r in list(self._running.values()):
            try:
                self._check(r)
            except Exception:  # the job stays in _running: the next tick tries again
                log.exception("job %s: dispatcher check failed; retrying", r.job_id)
        self._adopt_orphans()
        while len(self._running) < self.settings.workers and not (self._stop.is_set() or self._draining.is_set()):
            job = self.store.claim_next_job()
            if job is None:
                break
            self._spawn(job.id)
        if (
            self.settings.standby_worker
            and self.settings.workers >= 1
            and not (self._stop.is_set() or self._draining.is_set())
        ):
            self._standby.keep(idle=not self._running)  # from this long-lived thread (Standby.keep says why)

    def _check(self, r: _Running) -> None:
        if self._alive(r):
            if time.monotonic() - r.started > self.settings.job_timeout_s:  # before any store access: always fires
                r.reason = f"enrolment took longer than {self.settings.job_timeout_s:g} s"
                log.error("job %s exceeded %ss; stopping its worker", r.job_id, self.settings.job_timeout_s)
                self._terminate(r)
            else:
                job = self.store.get_job(r.job_id)
                if job is not None and job.status == "running":
                    return
                self._terminate(r)  # cancelled, e.g. profile deleted
        self._finish(r)

    def _finish(self, r: _Running) -> None:
        """The worker is gone: delete the job's inputs (first, so a job seen ended has none left), fail the job
        unless it ended itself, forget it. Each step can be repeated, so when the store raises half-way the
        next tick simply runs this again."""
        self._discard_inputs(r.job_id)
        # (no process: r.reason is always set; see _adopt_orphans and _spawn)
        reason = r.reason or exit_reason(r.proc.returncode if r.proc is not None else None, r.log_path)
        if self.store.fail_job(r.job_id, reason):
            log.error("job %s failed: %s\n%s", r.job_id, reason, log_tail(r.log_path))
        self._count_finished(r.job_id)
        self._running.pop(r.job_id, None)

    def _adopt_orphans(self) -> None:
        """A job the store has running that no worker of ours is running (claimed, then the store failed before
        the worker started) is failed through _finish like any other."""
        for job_id in self.store.running_job_ids():
            if job_id not in self._running:
                self._running[job_id] = _Running(
                    job_id,
                    None,
                    time.monotonic(),
                    self.log_dir / f"{job_id}.log",
                    reason="the enrolment worker was lost; please resubmit",
                )

    def _discard_inputs(self, job_id: str) -> None:
        if self.blobs is not None:
            self.blobs.delete(f"jobs/{job_id}")  # the user's clip and speech are not kept once a job has ended
            self.blobs.clean_staging(job_id)  # what a killed worker was exporting

    def _count_finished(self, job_id: str) -> None:
        if self.metrics is None:
            return
        job = self.store.get_job(job_id)
        if job is not None:
            self.metrics.jobs_finished.labels(job.status).inc()

    def _start_worker(self, which: list[str], log_path: Path, stdin: int) -> subprocess.Popen:
        return start_worker(self.settings, which, log_path, stdin)

    def _spawn(self, job_id: str) -> None:
        log_path = self.log_dir / f"{job_id}.log"
        handed = self._standby.take(job_id, log_path)
        if handed is not None:
            self._running[job_id] = _Running(job_id, handed[0], time.monotonic(), handed[1])
            log.info("job %s: handed to the standby enrolment worker pid %d", job_id, handed[0].pid)
            return
        try:
            proc = self._start_worker(["--job", job_id], log_path, subprocess.DEVNULL)
        except Exception as e:  # the job is already claimed: record it without a worker, so _finish fails it
            log.exception("job %s: could not start its enrolment worker", job_id)
            self._running[job_id] = _Running(
                job_id, None, time.monotonic(), log_path, reason=f"could not start the enrolment worker: {e}"[:500]
            )
            return
        self._running[job_id] = _Running(job_id, proc, time.monotonic(), log_path)
        log.info("job %s: started enrolment worker pid %d", job_id, proc.pid)

    @staticmethod
    def _alive(r: _Running) -> bool:
        return r.proc is not None and r.proc.poll() is None

    @staticmethod
    def _terminate(r: _Running, grace_s: float = 5.0) -> None:
        if r.proc is not None:
            terminate(r.proc, grace_s)
