"""Fleet mode's guarantees, kept in the metadata store rather than trusted to the broker: a job whose worker stops
renewing its lease (killed, host lost) is queued again and re-sent, up to IMITATOR_JOB_MAX_ATTEMPTS claims, then
failed with the reason; a job running past IMITATOR_JOB_TIMEOUT_S is failed (its worker sees its lease refused and
stops); a queued job whose message never reached the broker (it was down) or was lost there is sent again.

``Reaper.tick`` runs in every API replica (``FleetDispatcher``) and every ``imitator worker``: any one of them is
enough, and they never fight, because every change is a locked transaction that rechecks the row."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from .blobs import leftover_job_ids
from .settings import Settings
from .storage import BlobStore

if TYPE_CHECKING:  # annotations only: the broker module (dramatiq) is loaded in fleet mode alone
    from .broker import JobBroker
    from .metrics import Metrics
    from .sql_store import SqlStore

log = logging.getLogger("imitator.leases")


def timeout_error(settings: Settings) -> str:
    return f"enrolment took longer than {settings.job_timeout_s:g} s"


def fleet_queue_url(settings: Settings) -> str:
    """IMITATOR_QUEUE_URL, which fleet mode's classes are only built with (app.py and fleet_worker.main check)."""
    assert settings.queue_url, "fleet mode without IMITATOR_QUEUE_URL"
    return settings.queue_url


def discard_inputs(blobs: BlobStore | None, job_id: str) -> None:
    """An ended job's clip and speech, and any staging directory a killed worker left (shared data dir)."""
    if blobs is not None:
        blobs.delete(f"jobs/{job_id}")
        clean = getattr(blobs, "clean_staging", None)
        if clean is not None:
            clean(job_id)


class Reaper:
    def __init__(self, settings: Settings, store: SqlStore, broker: JobBroker, blobs: BlobStore | None = None):
        self.settings, self.store, self.broker, self.blobs = settings, store, broker, blobs

    def send(self, job_id: str) -> bool:
        """Put the job's message on the broker; False (logged) when it is unreachable: the next tick tries again."""
        try:
            self.broker.send(job_id)
        except Exception as e:
            log.warning("job %s: could not send it to the queue (%s); retrying", job_id, e)
            return False
        self.store.mark_enqueued(job_id)
        return True

    def tick(self) -> dict[str, list[str]]:
        s = self.settings
        done: dict[str, list[str]] = {"timed_out": [], "requeued": [], "failed": [], "sent": []}
        for job_id in self.store.overdue_jobs(s.job_timeout_s):
            if self.store.fail_job(job_id, timeout_error(s)):
                done["timed_out"].append(job_id)
                discard_inputs(self.blobs, job_id)
        for job_id in self.store.expired_leases():
            outcome = self.store.requeue_expired(job_id, s.job_max_attempts)
            if outcome == "requeued":
                log.warning("job %s: its worker stopped renewing its lease; queued again", job_id)
                done["requeued"].append(job_id)
            elif outcome == "failed":
                done["failed"].append(job_id)
                discard_inputs(self.blobs, job_id)
        for job_id in self.store.unsent_jobs(s.queue_resend_s):
            if self.send(job_id):
                done["sent"].append(job_id)
        return done


class ReaperThread:
    def __init__(
        self, reaper: Reaper, every_s: float, name: str = "imitator-reaper", on_tick: Callable[[], object] | None = None
    ):
        self.reaper, self.every_s, self.on_tick = reaper, every_s, on_tick
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                self.reaper.tick()
                if self.on_tick:
                    self.on_tick()
            except Exception:  # a database outage: the next tick tries again
                log.exception("reaper tick failed")


def reap_every(settings: Settings) -> float:
    return max(0.2, min(5.0, settings.lease_s / 3))


class FleetDispatcher:
    """What the API runs instead of service.jobs.JobDispatcher in fleet mode: it sends jobs and reaps, never runs one
    (the `imitator worker` processes do). Same interface: recover / start / stop / wake / submit."""

    def __init__(
        self,
        settings: Settings,
        store: SqlStore,
        metrics: Metrics | None = None,
        blobs: BlobStore | None = None,
        broker: JobBroker | None = None,
    ):
        from .broker import JobBroker

        self.settings, self.store, self.metrics, self.blobs = settings, store, metrics, blobs
        self.broker = broker or JobBroker(fleet_queue_url(settings), settings.queue_name)
        self.reaper = Reaper(settings, store, self.broker, blobs)
        self._thread = ReaperThread(self.reaper, reap_every(settings))

    def recover(self) -> list[str]:
        """Nothing is failed at start-up: other replicas' workers may be running jobs. Only the inputs of jobs that
        have ended and were left behind (a replica or worker killed while cleaning up) go."""
        for job_id in leftover_job_ids(self.blobs):
            job = self.store.get_job(job_id)
            if job is not None and job.status in ("succeeded", "failed"):
                discard_inputs(self.blobs, job_id)
        return []

    def start(self) -> None:
        self._thread.start()

    def stop(self, grace_s: float = 5.0) -> None:
        self._thread.stop()
        try:
            self.broker.close()
        except Exception:
            log.exception("closing the broker connection")

    def wake(self) -> None:
        pass

    def submit(self, job_id: str) -> None:
        # at once, so the job starts in milliseconds; if the broker is down the job stays queued and the reaper
        # sends it when it is back (the store, not the broker, is the record)
        self.reaper.send(job_id)
