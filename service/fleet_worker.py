"""`imitator worker`: fleet mode's enrolment worker (docs/fleet.md). Consumes the job queue (service/broker.py) and
runs each job it claims in a ``python -m imitator.service.worker`` child, as the embedded dispatcher does, so the
adaptation (torch) and its crashes stay out of this process.

Delivery is at least once and the store makes it safe:

* a delivered job is *claimed* in the database with a lease (``SqlStore.claim_job``) that this process renews every
  lease_s / 3 while the child runs; a second delivery of a job whose lease still holds waits for the lease to
  lapse, and is dropped if it is renewed meanwhile (its worker is alive): no job runs twice at once;
* this process killed (SIGKILL, host lost): RabbitMQ requeues the unacknowledged message at once, the child stops
  with us (PR_SET_PDEATHSIG), and once the lease lapses another worker claims the job again (attempt 2, up to
  IMITATOR_JOB_MAX_ATTEMPTS); the reaper (service/leases.py) does the same if the message is gone;
* each attempt publishes its own version directory and completes only while it holds the lease, and a job completes
  once (``complete_enrolment`` needs it running): exactly one new version, however often it was delivered;
* the job timeout is enforced here (the child is stopped) and by every reaper (the lease is then refused);
* the child exiting by itself without ending the job (a crash in the adaptation) fails it with its exit code: a
  job that kills its worker is not handed to the next one;
* SIGTERM (scale-down, deploy): the running job is handed back (queued again, the attempt not counted) and re-sent.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from .jobs import exit_reason
from .leases import Reaper, ReaperThread, discard_inputs, fleet_queue_url, reap_every, timeout_error
from .processes import start_worker, terminate
from .settings import Settings
from .standby import Standby

if TYPE_CHECKING:
    from .blobs import BlobStore
    from .broker import JobBroker
    from .sql_store import SqlStore
    from .storage import JobRecord

log = logging.getLogger("imitator.fleet")
ALIVE_FILE = Path("/tmp/imitator-worker.alive")  # touched on every reaper tick: the container's health check


class FleetWorker:
    def __init__(
        self,
        settings: Settings,
        store: SqlStore | None = None,
        blobs: BlobStore | None = None,
        broker: JobBroker | None = None,
    ):
        from .blobs import open_blob_store
        from .broker import JobBroker
        from .sql_store import open_store

        self.settings = settings
        self.store = store or open_store(settings.database_url, settings.db_path)
        # job inputs and profile versions: the shared data directory (an NFS / ReadWriteMany volume) or, with
        # IMITATOR_BLOB_URL=s3://..., an object store (service/blobs.py)
        self.blobs = blobs or open_blob_store(Path(settings.data_dir), settings.blob_config)
        self.sender = broker or JobBroker(fleet_queue_url(settings), settings.queue_name)
        self.reaper = Reaper(settings, self.store, self.sender, self.blobs)
        self.worker_id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.stopping = threading.Event()
        self.log_dir = Path(settings.data_dir) / "logs"
        # one child started ahead while no job runs here (service/standby.py); the attempt comes with the job
        self._standby = Standby(self.log_dir, self._start_child, ["--lease-owner", self.worker_id])
        self._active, self._active_lock = 0, threading.Lock()

    # ---------------------------------------------------------------- one delivery
    def handle(self, job_id: str) -> None:
        """The actor: run one delivered job to its end (or hand it back), then return, which acknowledges it."""
        job = self._claim(job_id)
        if job is None:
            return
        log.info("job %s: claimed (attempt %d)", job_id, job.attempts)
        reason, released = self._run(job)
        self._settle(job, reason, released)

    def _claim(self, job_id: str) -> JobRecord | None:
        s = self.settings
        seen_expiry: float | None = None
        while not self.stopping.is_set():
            state, job = self.store.claim_job(job_id, self.worker_id, s.lease_s, s.job_max_attempts)
            if state == "claimed":
                return job
            if state == "failed":
                log.error("job %s: its worker was lost %d times; failed", job_id, s.job_max_attempts)
                discard_inputs(self.blobs, job_id)
                return None
            if state == "ended":
                return None  # done, failed, cancelled, or not ours (another database): nothing to run
            # busy: another worker's lease holds. Renewed since we last looked: it is alive, this is a duplicate.
            assert job is not None and job.lease_expires is not None  # claim_job's "busy": a running job's lease
            if seen_expiry is not None and job.lease_expires > seen_expiry:
                log.info("job %s: running on %s; duplicate delivery dropped", job_id, job.lease_owner)
                return None
            seen_expiry = job.lease_expires
            self.stopping.wait(max(0.05, job.lease_expires - time.time() + 0.05))
        return None

    def _start_child(self, which: list[str], log_path: Path, stdin: int) -> subprocess.Popen:
        return start_worker(self.settings, which, log_path, stdin)

    def _spawn(self, job: JobRecord) -> tuple[subprocess.Popen, Path]:
        log_path = self.log_dir / f"{job.id}.{job.attempts}.log"
        handed = self._standby.take(f"{job.id} {job.attempts}", log_path)
        if handed is not None:
            log.info("job %s: handed to the standby enrolment worker pid %d", job.id, handed[0].pid)
            return handed
        child = self._start_child(
            ["--job", job.id, "--lease-owner", self.worker_id, "--attempt", str(job.attempts)],
            log_path,
            subprocess.DEVNULL,
        )
        return child, log_path

    def _run(self, job: JobRecord) -> tuple[str | None, bool]:
        """Run the child, renewing the lease; returns (why we stopped it, or None; whether the job was handed back)."""
        with self._active_lock:
            self._active += 1
        try:
            return self._run_child(job)
        finally:
            with self._active_lock:
                self._active -= 1

    def _run_child(self, job: JobRecord) -> tuple[str | None, bool]:
        s = self.settings
        try:
            proc, log_path = self._spawn(job)
        except Exception as e:
            log.exception("job %s: could not start its enrolment worker", job.id)
            return f"could not start the enrolment worker: {e}"[:500], False
        started = renewed = time.monotonic()
        reason, released = None, False
        while proc.poll() is None:
            now = time.monotonic()
            if now - started > s.job_timeout_s:  # before any store access: it always fires
                reason = timeout_error(s)
                log.error("job %s exceeded %ss; stopping its worker", job.id, s.job_timeout_s)
                terminate(proc)
                break
            if self.stopping.is_set():
                released = True
                terminate(proc)
                break
            if now - renewed >= s.lease_s / 3:
                try:
                    if not self.store.renew_lease(job.id, self.worker_id, s.lease_s):
                        log.warning("job %s: no longer ours (ended, cancelled or taken over); stopping it", job.id)
                        terminate(proc)
                        break
                    renewed = now
                except Exception:  # a database outage: keep the child going and try again
                    log.exception("job %s: could not renew its lease", job.id)
            self.stopping.wait(0.1)
        proc.wait()
        if reason is None and not released and proc.returncode != 0:
            reason = exit_reason(proc.returncode, log_path)
        return reason, released

    def _settle(self, job: JobRecord, reason: str | None, released: bool, tries: int = 60) -> None:
        """Record how the attempt ended, retrying through a short storage outage; if it never gets through, the
        lease lapses and the reaper queues the job again."""
        for i in range(tries):
            try:
                if released:
                    if self.store.release_job(job.id, self.worker_id):
                        log.info("job %s: handed back (worker stopping)", job.id)
                        self.reaper.send(job.id)
                    return
                if reason is not None and self.store.fail_job(job.id, reason, lease_owner=self.worker_id):
                    log.error("job %s failed: %s", job.id, reason)
                elif reason is None:
                    # the child ended it (succeeded, or failed with its reason); a child that exited 0 without
                    # ending it (it was cancelled) leaves nothing to do
                    self.store.fail_job(
                        job.id, "enrolment worker exited without finishing the job", lease_owner=self.worker_id
                    )
                current = self.store.get_job(job.id)
                if current is None or current.status not in ("queued", "running"):
                    discard_inputs(self.blobs, job.id)
                return
            except Exception:
                log.exception("job %s: could not record its end; retrying", job.id)
                time.sleep(min(5.0, 0.2 * (i + 1)))

    # ---------------------------------------------------------------- the process
    def run_forever(self, threads: int = 1) -> int:
        import dramatiq

        from .broker import ACTOR, rabbitmq

        broker = rabbitmq(fleet_queue_url(self.settings))
        dramatiq.Actor(
            self.handle, broker=broker, actor_name=ACTOR, queue_name=self.settings.queue_name, priority=0, options={}
        )
        worker = dramatiq.Worker(broker, worker_threads=threads)
        worker.queue_prefetch = threads  # no job waits prefetched behind a running one while another worker idles
        reaper = ReaperThread(self.reaper, reap_every(self.settings), on_tick=lambda: ALIVE_FILE.touch())

        def on_signal(signum: int, frame: FrameType | None) -> None:
            self.stopping.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        worker.start()
        reaper.start()
        print(f"imitator worker {self.worker_id}: consuming {self.settings.queue_name!r}", file=sys.stderr, flush=True)
        while not self.stopping.wait(0.5):
            if self.settings.standby_worker:
                with self._active_lock:
                    idle = self._active == 0
                self._standby.keep(idle)  # from the main thread: it lives as long as this process
        log.info("stopping: handing back running jobs")
        worker.stop(timeout=30_000)
        self._standby.drop()  # idle: it exits at once (after the running jobs' hand-back, not before it)
        reaper.stop()
        broker.close()
        return 0


def main(threads: int | None = None) -> int:
    try:
        settings = Settings()
    except Exception as e:
        print(f"imitator worker: error: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    if not settings.queue_url:
        print(
            "imitator worker: error: IMITATOR_QUEUE_URL is not set; without it the API runs enrolments itself "
            "(embedded mode) and needs no worker",
            file=sys.stderr,
        )
        return 2
    from .broker import missing_vhost

    refusal = missing_vhost(settings.queue_url)  # dramatiq would retry a missing vhost forever, silently
    if refusal:
        print(f"imitator worker: error: {refusal}", file=sys.stderr)
        return 2
    try:
        worker = FleetWorker(settings)  # opens (and migrates) the database, the blob store, the broker's sender
    except Exception as e:  # an unreachable database or store: one line and exit, as `imitator serve` does
        print(f"imitator worker: error: cannot start: {_startup_error(e)}", file=sys.stderr)
        return 2
    return worker.run_forever(threads or max(1, settings.workers))


def _startup_error(e: BaseException) -> str:
    from .jobs import describe_exception

    what = "the database (IMITATOR_DATABASE_URL)" if _is_database_error(e) else "its stores"
    return f"could not open {what}: {describe_exception(e)}"


def _is_database_error(e: BaseException) -> bool:
    import sqlalchemy.exc

    chain = [e, e.__cause__, e.__context__]
    return any(
        isinstance(x, sqlalchemy.exc.DBAPIError) or type(x).__module__.startswith(("psycopg", "sqlite3"))
        for x in chain
        if x is not None
    )
