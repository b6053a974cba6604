"""Fleet mode (IMITATOR_QUEUE_URL, docs/fleet.md) on the real parts: PostgreSQL (127.0.0.1:5432, trust auth), RabbitMQ
(127.0.0.1:5672, guest/guest), the real HTTP server, and `python -m imitator worker` processes killed with real
signals. Nothing is mocked. Each test has a PostgreSQL schema and a RabbitMQ queue of its own (deleted after), in a
database made for this module; the tests fail, never skip, when a server cannot be reached.

The embedded mode (no IMITATOR_QUEUE_URL) is what test_job_failures.py, test_service_api.py and test_sql_store.py
cover; they run unchanged."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pika
import pytest
from test_sql_store import new_pg_schema, pg_database  # noqa: F401  (the module's PostgreSQL database)

from imitator.service.broker import ACTOR, JobBroker
from imitator.service.leases import Reaper
from imitator.service.settings import Settings
from imitator.service.sql_store import SqlStore
from support.service import auth, clip_npz, running_server, settings_for, speech_like, standby_pids, wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
AMQP = "amqp://guest:guest@127.0.0.1:5672/%2F"


# ---------------------------------------------------------------- test pipelines (run in the worker's child)
def slow_first_attempt_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Attempt 1 leaves its pid and works for a minute (to be killed); a later attempt 'adapts' at once."""
    marker = Path(run_dir) / "first_attempt.pid"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        for _ in range(600):
            progress("adapting: stage1", 0.2)
            time.sleep(0.1)
    from support.service import copy_generic_pipeline

    copy_generic_pipeline(run_dir, model_dir, clips, out_dir, progress)


def broken_by_the_stop_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Attempt 1 turns the stop into an unrelated error on its way out, as a library cut off half-way may: that
    error is not the job's failure (the job is another worker's to finish)."""
    marker = Path(run_dir) / "first_attempt.pid"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        try:
            for _ in range(600):
                progress("adapting: stage1", 0.2)
                time.sleep(0.1)
        except BaseException as e:
            raise RuntimeError("connection left in a bad state") from e
    from support.service import copy_generic_pipeline

    copy_generic_pipeline(run_dir, model_dir, clips, out_dir, progress)


def three_second_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    for _ in range(30):
        progress("adapting: stage1", 0.3)
        time.sleep(0.1)
    from support.service import copy_generic_pipeline

    copy_generic_pipeline(run_dir, model_dir, clips, out_dir, progress)


def forever_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    while True:
        progress("adapting: stage1", 0.2)
        time.sleep(0.1)


# ---------------------------------------------------------------- fixtures
@pytest.fixture
def queue_name():
    """A RabbitMQ queue of this test's own; its queues are deleted afterwards."""
    try:
        conn = pika.BlockingConnection(pika.URLParameters(AMQP + "?connection_attempts=1&socket_timeout=5"))
    except Exception as e:
        pytest.fail(
            f"RabbitMQ is not reachable on 127.0.0.1:5672 (guest/guest): {e}\n"
            "The fleet tests need it and never skip: start it (bash .ci/services) and rerun.",
            pytrace=False,
        )
    name = f"imitator-test-{uuid.uuid4().hex[:10]}"
    try:
        yield name
    finally:
        ch = conn.channel()
        for q in (name, f"{name}.DQ", f"{name}.XQ"):
            ch.queue_delete(q)
        conn.close()


@pytest.fixture
def pg_url(pg_database):  # noqa: F811
    return new_pg_schema(pg_database)


@pytest.fixture
def store(pg_url):
    s = SqlStore(pg_url)
    yield s
    s.dispose()


def fleet_settings(tmp_path: Path, pg_url: str, queue_name: str, **kw) -> Settings:
    base = dict(
        database_url=pg_url,
        queue_url=AMQP,
        queue_name=queue_name,
        lease_s=2.0,
        owner_secret="fleet-test-owner-secret",
        test_enrolment_pipeline="support.service:copy_generic_pipeline",
    )
    base.update(kw)
    return settings_for(tmp_path, EXPORT, **base)


def messages(queue_name: str) -> list[bytes]:
    """Take every message now on the queue (they are acknowledged, so gone afterwards)."""
    conn = pika.BlockingConnection(pika.URLParameters(AMQP))
    try:
        ch, got = conn.channel(), []
        while True:
            method, _, body = ch.basic_get(queue_name, auto_ack=True)
            if method is None:
                return got
            got.append(body)
    finally:
        conn.close()


class Workers:
    """`python -m imitator worker` processes with the server's settings (as env), each with its log."""

    def __init__(self, settings: Settings, tmp: Path):
        self.s, self.tmp, self.procs = settings, tmp, []

    def start(self) -> subprocess.Popen:
        s = self.s
        env = dict(
            os.environ,
            IMITATOR_DATA_DIR=str(s.data_dir),
            IMITATOR_DATABASE_URL=s.database_url,
            IMITATOR_QUEUE_URL=s.queue_url,
            IMITATOR_QUEUE_NAME=s.queue_name,
            IMITATOR_LEASE_S=str(s.lease_s),
            IMITATOR_JOB_TIMEOUT_S=str(s.job_timeout_s),
            IMITATOR_MODEL_DIR=str(s.model_dir),
            IMITATOR_RUN_DIR=str(s.run_dir),
            IMITATOR_TEST_ENROLMENT_PIPELINE=s.test_enrolment_pipeline,
            IMITATOR_LOG_LEVEL="info",
        )
        log = self.tmp / f"worker{len(self.procs)}.log"
        with open(log, "wb") as f:
            p = subprocess.Popen(
                [sys.executable, "-m", "imitator", "worker"],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=str(self.tmp),
            )
        p.log = log
        self.procs.append(p)
        deadline = time.time() + 60
        while b"consuming" not in log.read_bytes():
            assert p.poll() is None, log.read_text()
            assert time.time() < deadline, log.read_text()
            time.sleep(0.1)
        return p

    def logs(self) -> str:
        return "\n".join(f"--- {p.log.name}\n{p.log.read_text()[-3000:]}" for p in self.procs)

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def workers(tmp_path):
    made = []

    def make(settings: Settings) -> Workers:
        made.append(Workers(settings, tmp_path))
        return made[-1]

    yield make
    for w in made:
        w.stop()


def enrol(c: httpx.Client) -> tuple[str, str]:
    r = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth())
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    files = {
        "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),  # the shipped model's topology
        "audio": ("a.wav", wav_bytes(speech_like(4.0))),
    }
    r = c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth())
    assert r.status_code == 202, r.text
    return pid, r.json()["job_id"]


def wait_job(c, job_id, until=("succeeded", "failed"), stage=None, timeout_s=90.0, logs=lambda: "") -> dict:
    deadline = time.time() + timeout_s
    while True:
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        if (stage is None and j["status"] in until) or (stage is not None and j["stage"].startswith(stage)):
            return j
        assert time.time() < deadline, f"job {j} after {timeout_s} s\n{logs()}"
        time.sleep(0.1)


def versions_on_disk(s: Settings, pid: str) -> list[str]:
    d = Path(s.data_dir) / "blobs" / "profiles" / pid / "versions"
    return sorted(p.name for p in d.iterdir()) if d.is_dir() else []


def leftovers(s: Settings) -> list[str]:
    blobs = Path(s.data_dir) / "blobs"
    return sorted(
        str(p.relative_to(blobs)) for d in ("jobs", ".staging") if (blobs / d).exists() for p in (blobs / d).iterdir()
    )


def no_leftovers(s: Settings, timeout_s: float = 10.0) -> list[str]:
    """Job inputs and staging left, once the worker has settled (it deletes them just after the job ends)."""
    deadline = time.time() + timeout_s
    while leftovers(s) and time.time() < deadline:
        time.sleep(0.1)
    return leftovers(s)


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


# ---------------------------------------------------------------- settings and the command
def test_fleet_mode_needs_postgresql_and_a_rabbitmq_url():
    with pytest.raises(ValueError, match="needs IMITATOR_DATABASE_URL=postgresql"):
        Settings(queue_url=AMQP)
    with pytest.raises(ValueError, match="needs IMITATOR_DATABASE_URL=postgresql"):
        Settings(queue_url=AMQP, database_url="sqlite:///x.db")
    with pytest.raises(ValueError, match="must be a RabbitMQ URL"):
        Settings(queue_url="redis://127.0.0.1:6379", database_url="postgresql://x/y")
    with pytest.raises(ValueError):
        Settings(queue_url=AMQP, database_url="postgresql://x/y", queue_name="no spaces please")
    assert Settings().queue_url is None  # embedded by default


def test_api_replicas_must_share_an_owner_secret(tmp_path):
    from imitator.service.app import create_app
    from imitator.service.settings import ConfigurationError

    s = settings_for(tmp_path, EXPORT, database_url="postgresql://postgres@127.0.0.1:5432/test", queue_url=AMQP)
    with pytest.raises(ConfigurationError, match="IMITATOR_OWNER_SECRET"):
        create_app(s)


def test_worker_command_without_a_queue_says_why(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
    r = subprocess.run(
        [sys.executable, "-m", "imitator", "worker"],
        capture_output=True,
        text=True,
        env=env,
        cwd=str(tmp_path),
        timeout=60,
    )
    assert r.returncode == 2 and "IMITATOR_QUEUE_URL is not set" in r.stderr, r


# ---------------------------------------------------------------- the store's claims and leases (PostgreSQL)
def queued_job(store: SqlStore) -> tuple[str, str]:
    p = store.create_profile("alice", "p")
    job_id = uuid.uuid4().hex
    assert store.create_enrolment_job("alice", p.id, job_id, f"jobs/{job_id}/input.npz") is not None
    return p.id, job_id


def test_a_job_is_claimed_by_one_worker_at_a_time_and_again_when_its_lease_lapses(store):
    pid, job_id = queued_job(store)
    state, job = store.claim_job(job_id, "w1", lease_s=30, max_attempts=2)
    assert state == "claimed" and (job.status, job.attempts, job.lease_owner) == ("running", 1, "w1")
    assert store.claim_job(job_id, "w2", 30, 2)[0] == "busy"  # w1's lease holds: a duplicate delivery
    assert store.renew_lease(job_id, "w1", 30) and not store.renew_lease(job_id, "w2", 30)
    # w1 vanished: once its lease has lapsed, w2 takes the job over (attempt 2), and w1 can no longer touch it
    later = time.time() + 31
    state, job = store.claim_job(job_id, "w2", 30, 2, now=later)
    assert state == "claimed" and (job.attempts, job.lease_owner) == (2, "w2")
    assert not store.renew_lease(job_id, "w1", 30)
    assert store.complete_enrolment(job_id, f"profiles/{pid}/versions/{job_id}", lease_owner="w1") is None
    assert not store.fail_job(job_id, "w1 says so", lease_owner="w1")
    # w2 finishes: one version; the job records it; any later completion or delivery is a no-op
    assert store.complete_enrolment(job_id, f"profiles/{pid}/versions/{job_id}.2", lease_owner="w2") == 1
    assert store.complete_enrolment(job_id, f"profiles/{pid}/versions/{job_id}.2", lease_owner="w2") is None
    assert store.complete_enrolment(job_id, f"profiles/{pid}/versions/{job_id}") is None
    assert store.claim_job(job_id, "w3", 30, 2) == ("ended", None)
    done = store.get_job(job_id)
    assert (done.status, done.version, done.attempts, done.lease_owner) == ("succeeded", 1, 2, None)
    p = store.get_profile("alice", pid)
    assert (p.version, p.version_key, p.status) == (1, f"profiles/{pid}/versions/{job_id}.2", "ready")


def test_a_job_whose_workers_keep_vanishing_fails_with_the_reason(store):
    pid, job_id = queued_job(store)
    assert store.claim_job(job_id, "w1", 1, max_attempts=1)[0] == "claimed"
    assert store.claim_job(job_id, "w2", 1, 1, now=time.time() + 5) == ("failed", None)
    j = store.get_job(job_id)
    assert j.status == "failed" and "worker was lost 1 time" in j.error and "resubmit" in j.error
    assert store.get_profile("alice", pid).status == "failed"
    assert store.create_enrolment_job("alice", pid, "again", "k") is not None  # the profile is not blocked


def test_a_sigterm_never_lands_inside_a_store_call(store):
    """The enrolment child reports progress to the store many times a second, so its worker's death (SIGTERM, by
    PR_SET_PDEATHSIG) often arrives mid-query. Raised there, the stop left psycopg's connection half-way and surfaced
    as "ProgrammingError: can't change 'autocommit' now", which failed a job another worker was about to take over
    (seen in CI). With StopSignal's guard every one of these stops arrives as Stopped, after the call, and the store
    keeps working. Real signals at random moments against the real PostgreSQL store."""
    import random
    import threading

    from imitator.service.worker import Stopped, StopSignal

    _, job_id = queued_job(store)
    store.claim_job(job_id, "w1", 600, 2)
    previous = signal.getsignal(signal.SIGTERM)
    rng, outcomes = random.Random(0), []
    try:
        for _ in range(120):
            stop = StopSignal()
            stop.install()
            guarded = stop.guard(store)
            timer = threading.Timer(rng.uniform(0.001, 0.02), os.kill, (os.getpid(), signal.SIGTERM))
            try:
                timer.start()  # a loaded machine can deliver the signal before start() returns: a Stopped too
                while True:
                    guarded.update_job_progress(job_id, "adapting: stage1", 0.2)
            except Stopped:
                outcomes.append("Stopped")
            except BaseException as e:
                outcomes.append(f"{type(e).__name__}: {e}")
            finally:
                timer.join()
            assert store.update_job_progress(job_id, "adapting: stage1", 0.2)  # the connection pool is sound
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert set(outcomes) == {"Stopped"}, sorted(set(outcomes))
    assert store.get_job(job_id).status == "running"


def test_a_stopping_worker_hands_its_job_back(store):
    _, job_id = queued_job(store)
    store.claim_job(job_id, "w1", 30, 3)
    assert not store.release_job(job_id, "w2")  # only the holder can
    assert store.release_job(job_id, "w1")
    j = store.get_job(job_id)
    assert (j.status, j.attempts, j.lease_owner, j.enqueued_at) == ("queued", 0, None, None)
    assert store.claim_job(job_id, "w2", 30, 3)[1].attempts == 1  # the hand-back cost no attempt


def test_the_reaper_requeues_lost_jobs_fails_overdue_ones_and_sends_unsent_ones(store, queue_name, tmp_path):
    """The reaper against the real broker: what it sends is read back from RabbitMQ."""
    s = fleet_settings(tmp_path, "postgresql://unused", queue_name, job_max_attempts=2, job_timeout_s=60)
    broker = JobBroker(AMQP, queue_name)
    broker.broker.declare_queue(queue_name)
    reaper = Reaper(s, store, broker)
    try:
        _, lost = queued_job(store)  # its worker died: lease lapsed, attempts left
        _, overdue = queued_job(store)  # running past the timeout, lease still renewed
        _, unsent = queued_job(store)  # the broker was down when it was submitted
        _, sent = queued_job(store)  # on the broker a moment ago: left alone
        store.claim_job(lost, "w1", lease_s=0.01, max_attempts=2)
        store.claim_job(overdue, "w1", lease_s=600, max_attempts=2, now=time.time() - 61)
        store.renew_lease(overdue, "w1", 600)
        store.mark_enqueued(sent)
        time.sleep(0.05)
        done = reaper.tick()
        assert done["requeued"] == [lost] and done["timed_out"] == [overdue] and done["failed"] == []
        assert sorted(done["sent"]) == sorted([lost, unsent])
        j = store.get_job(overdue)
        assert (j.status, j.error) == ("failed", "enrolment took longer than 60 s")
        assert store.get_job(lost).status == "queued" and store.get_job(lost).enqueued_at is not None
        import json

        bodies = [json.loads(b) for b in messages(queue_name)]
        assert sorted(b["args"][0] for b in bodies) == sorted([lost, unsent])
        assert {b["actor_name"] for b in bodies} == {ACTOR}
        assert reaper.tick() == {"timed_out": [], "requeued": [], "failed": [], "sent": []}  # nothing twice
    finally:
        broker.close()


# ---------------------------------------------------------------- real servers, real workers
@pytest.mark.slow
def test_an_enrolment_through_the_server_runs_on_an_imitator_worker(tmp_path, pg_url, queue_name, workers):
    s = fleet_settings(tmp_path, pg_url, queue_name)
    w = workers(s)
    w.start()
    deadline = time.time() + 30
    while not standby_pids(s.data_dir):  # the worker keeps a child started ahead while idle ...
        assert time.time() < deadline, w.logs()
        time.sleep(0.1)
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        pid, job_id = enrol(c)
        j = wait_job(c, job_id, logs=w.logs)
        assert j["status"] == "succeeded", (j, w.logs())
        child_log = (Path(s.data_dir) / "logs" / f"{job_id}.1.log").read_text()
        assert f"standby: took job {job_id}" in child_log, child_log  # ... which ran the job, as attempt 1
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert (p["status"], p["version"]) == ("ready", 1), p
        r = c.post(
            "/v1/animations",
            files={"audio": ("a.wav", wav_bytes(speech_like(1.0)))},
            data={"profile_id": pid, "format": "npz"},
            headers=auth(),
        )
        assert r.status_code == 201 and r.json()["profile_version"] == 1, r.text  # the API serves what it made
    assert f"job {job_id}: claimed (attempt 1)" in w.logs()  # the worker ran it ...
    assert not (Path(s.data_dir) / "logs" / f"{job_id}.log").exists()  # ... not an embedded dispatcher
    assert versions_on_disk(s, pid) == [job_id] and no_leftovers(s) == []
    w.stop()
    assert standby_pids(s.data_dir) == []  # a stopped worker leaves no idle child


@pytest.mark.slow
@pytest.mark.parametrize("pipeline", ["slow_first_attempt_pipeline", "broken_by_the_stop_pipeline"])
def test_a_worker_killed_mid_job_is_replaced_and_the_job_makes_one_version(
    tmp_path, pg_url, queue_name, workers, pipeline
):
    s = fleet_settings(tmp_path, pg_url, queue_name, test_enrolment_pipeline=f"test_queue:{pipeline}")
    w = workers(s)
    first = w.start()
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        pid, job_id = enrol(c)
        wait_job(c, job_id, stage="adapting", logs=w.logs)
        child = int((Path(s.run_dir) / "first_attempt.pid").read_text())
        second = w.start()
        t_kill = time.time()
        first.kill()  # SIGKILL: no clean-up, no hand-back
        first.wait(timeout=10)
        j = wait_job(c, job_id, timeout_s=60, logs=w.logs)
        recovered_s = time.time() - t_kill
        print(f"killed worker's job succeeded {recovered_s:.1f} s after the kill (lease {s.lease_s:g} s)")
        assert j["status"] == "succeeded", (j, w.logs())
        assert recovered_s < 30, recovered_s  # lease 2 s, then the adaptation
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert (p["status"], p["version"]) == ("ready", 1), p  # exactly one new version
    store = SqlStore(pg_url)
    try:
        job = store.get_job(job_id)
        assert (job.attempts, job.version) == (2, 1)
        assert store.get_profile(job.owner, pid).version_key == f"profiles/{pid}/versions/{job_id}.2"
    finally:
        store.dispose()
    assert not alive(child)  # the killed worker's child stopped with it
    assert f"job {job_id}: claimed (attempt 2)" in second.log.read_text()
    assert versions_on_disk(s, pid) == [f"{job_id}.2"] and no_leftovers(s) == []


@pytest.mark.slow
def test_the_same_job_delivered_twice_makes_one_version(tmp_path, pg_url, queue_name, workers):
    """Duplicates while the job runs (to an idle second worker) and after it ended: still one run, one version."""
    s = fleet_settings(tmp_path, pg_url, queue_name, test_enrolment_pipeline="test_queue:three_second_pipeline")
    w = workers(s)
    w.start()
    w.start()
    broker = JobBroker(AMQP, queue_name)
    try:
        with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
            pid, job_id = enrol(c)
            wait_job(c, job_id, stage="adapting", logs=w.logs)
            broker.send(job_id)  # the idle worker gets it while the job runs
            j = wait_job(c, job_id, logs=w.logs)
            assert j["status"] == "succeeded", (j, w.logs())
            broker.send(job_id)  # and once more after it succeeded
            time.sleep(s.lease_s * 2 + 1)  # long enough for a wrongful second run
            p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
            assert (p["status"], p["version"]) == ("ready", 1), p
    finally:
        broker.close()
    store = SqlStore(pg_url)
    try:
        job = store.get_job(job_id)
        assert (job.status, job.attempts, job.version) == ("succeeded", 1, 1)
    finally:
        store.dispose()
    assert w.logs().count(f"job {job_id}: claimed") == 1, w.logs()
    assert "duplicate delivery dropped" in w.logs()
    assert versions_on_disk(s, pid) == [job_id] and no_leftovers(s) == []


@pytest.mark.slow
def test_the_job_timeout_fires_in_fleet_mode(tmp_path, pg_url, queue_name, workers):
    s = fleet_settings(
        tmp_path, pg_url, queue_name, job_timeout_s=3, test_enrolment_pipeline="test_queue:forever_pipeline"
    )
    w = workers(s)
    w.start()
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        pid, job_id = enrol(c)
        t0 = time.time()
        j = wait_job(c, job_id, timeout_s=30, logs=w.logs)
        assert (j["status"], j["error"]) == ("failed", "enrolment took longer than 3 s"), j
        assert time.time() - t0 < 20
        assert no_leftovers(s) == []
        assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "failed"
        enrol_again = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={
                "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),
                "audio": ("a.wav", wav_bytes(speech_like(4.0))),
            },
        )
        assert enrol_again.status_code == 202  # not stuck


def test_an_enrolment_submitted_while_the_broker_is_unreachable_stays_queued(tmp_path, pg_url):
    """The job is stored (202) and the reaper sends it when the broker is back; nothing is a 500."""
    s = fleet_settings(tmp_path, pg_url, "unreachable", queue_url="amqp://guest:guest@127.0.0.1:1/%2F", lease_s=600)
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        _, job_id = enrol(c)
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        assert j["status"] == "queued", j
    store = SqlStore(pg_url)
    try:
        assert store.unsent_jobs(900) == [job_id]  # the reaper's next tick sends it
    finally:
        store.dispose()
    shutil.rmtree(Path(s.data_dir) / "blobs" / "jobs", ignore_errors=True)


@pytest.mark.slow
def test_a_worker_stopped_by_sigterm_hands_its_job_back(tmp_path, pg_url, queue_name, workers):
    """Scale-down: SIGTERM stops the child, the job is queued again at no attempt's cost, another worker runs it."""
    s = fleet_settings(tmp_path, pg_url, queue_name, test_enrolment_pipeline="test_queue:slow_first_attempt_pipeline")
    w = workers(s)
    first = w.start()
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        pid, job_id = enrol(c)
        wait_job(c, job_id, stage="adapting", logs=w.logs)
        child = int((Path(s.run_dir) / "first_attempt.pid").read_text())
        first.terminate()
        assert first.wait(timeout=40) == 0, w.logs()
        assert not alive(child)
        assert c.get(f"/v1/jobs/{job_id}", headers=auth()).json()["status"] == "queued"
        w.start()
        j = wait_job(c, job_id, timeout_s=60, logs=w.logs)
        assert j["status"] == "succeeded", (j, w.logs())
        assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["version"] == 1
    assert f"job {job_id}: handed back" in first.log.read_text()
    store = SqlStore(pg_url)
    try:
        job = store.get_job(job_id)
        assert (job.attempts, job.version) == (1, 1)
    finally:
        store.dispose()
    assert versions_on_disk(s, pid) == [job_id] and no_leftovers(s) == []
