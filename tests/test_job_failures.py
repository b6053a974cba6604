"""Enrolment jobs end, and leave nothing behind, whatever goes wrong: a store that fails once while a job is
reaped or claimed, a worker that cannot start, a timeout, a server stopped by SIGTERM or killed by SIGKILL.

The faults are real where they can be: workers that crash or hang (pipelines below and in support.service),
a log directory replaced by a file, real signals to a real `python -m imitator serve`. Only a short storage
outage is injected, by making one SQLiteStore method raise once in the dispatcher's thread."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from support.service import (
    KEY_A,
    auth,
    clip_npz,
    make_fake_model_dir,
    running_server,
    settings_for,
    speech_like,
    standby_pids,
    wav_bytes,
)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------- test pipelines (run in the worker)
def slow_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Leaves half an export in its staging directory and its pid in the run dir, then works for a minute."""
    (Path(out_dir) / "motion_decoder.onnx").write_bytes(b"half an export")
    (Path(run_dir) / "worker.pid").write_text(str(os.getpid()))
    for _ in range(600):
        progress("adapting: stage1", 0.2)
        time.sleep(0.1)


def stubborn_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Like slow_pipeline, but ignores SIGTERM: only SIGKILL stops it, so it cannot clean up after itself."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    slow_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw)


# ---------------------------------------------------------------- helpers
def new_profile(c) -> str:
    r = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth())
    assert r.status_code == 201, r.text
    return r.json()["id"]


def enrol(c, pid) -> httpx.Response:
    files = {"clip": ("clip.npz", clip_npz()), "audio": ("a.wav", wav_bytes(speech_like(4)))}
    return c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth())


def wait_job(c, job_id, stage: str | None = None, timeout_s: float = 30.0) -> dict:
    """Poll the job until it has ended, or (with stage) until it is running that stage."""
    deadline = time.time() + timeout_s
    while True:
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        if stage is None and j["status"] in ("succeeded", "failed"):
            return j
        if stage is not None:
            assert j["status"] in ("queued", "running"), j
            if j["stage"].startswith(stage):
                return j
        assert time.time() < deadline, f"job still {j['status']} ({j['stage']}) after {timeout_s} s: {j}"
        time.sleep(0.1)


def leftovers(data_dir: Path) -> list[str]:
    """Job inputs and staging directories still on disk."""
    blobs = Path(data_dir) / "blobs"
    return sorted(
        str(p.relative_to(blobs)) for d in ("jobs", ".staging") if (blobs / d).exists() for p in (blobs / d).iterdir()
    )


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited; only its parent (maybe a non-reaping PID 1) has not waited


def wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.time() + timeout_s
    while alive(pid) and time.time() < deadline:
        time.sleep(0.05)
    return not alive(pid)


def fail_once_in_dispatcher(monkeypatch, method: str, after: bool = False) -> list:
    """A short storage outage: SQLiteStore.<method> raises 'disk I/O error' the first time the dispatcher thread
    calls it (with `after`: the first time it returns something, after doing its work). Returns a list that
    records the injected failure."""
    from imitator.service.storage import SQLiteStore

    original = getattr(SQLiteStore, method)
    raised = []

    def flaky(self, *a, **kw):
        if threading.current_thread().name != "imitator-jobs" or raised:
            return original(self, *a, **kw)
        if after and (result := original(self, *a, **kw)) is None:
            return result
        raised.append(method)
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(SQLiteStore, method, flaky)
    return raised


# ---------------------------------------------------------------- a short storage failure
def test_store_failure_while_reaping_a_dead_worker_still_fails_the_job(tmp_path, monkeypatch):
    """The reported bug: the worker died, the store failed once while the dispatcher recorded it, and the job
    stayed 'running' (409 on every new enrolment) until a restart."""
    raised = fail_once_in_dispatcher(monkeypatch, "fail_job")
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), test_enrolment_pipeline="support.service:crash_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)
        job = wait_job(c, enrol(c, pid).json()["job_id"])
        assert raised == ["fail_job"]
        assert job["status"] == "failed" and "exit code 3" in job["error"], job
        assert leftovers(s.data_dir) == []
        assert enrol(c, pid).status_code == 202  # the profile is not blocked


def test_store_failure_right_after_a_claim_fails_the_orphaned_job(tmp_path, monkeypatch):
    """The claim committed (the job is 'running') but the store failed before a worker was started for it."""
    raised = fail_once_in_dispatcher(monkeypatch, "claim_next_job", after=True)
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), test_enrolment_pipeline="support.service:crash_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)
        job = wait_job(c, enrol(c, pid).json()["job_id"])
        assert raised == ["claim_next_job"]
        assert job["status"] == "failed" and "worker was lost" in job["error"], job
        assert leftovers(s.data_dir) == []
        assert enrol(c, pid).status_code == 202


class _SignalsItself:
    """Stands in for a store whose call is under way when SIGTERM arrives."""

    def __init__(self):
        self.calls_finished = 0

    def update(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs in here
        self.calls_finished += 1
        return True


def test_a_stop_waits_for_the_store_call_it_lands_in_and_is_raised_after():
    from imitator.service.worker import Stopped, StopSignal

    previous = signal.getsignal(signal.SIGTERM)
    try:
        stop = StopSignal()
        stop.install()
        target = _SignalsItself()
        with pytest.raises(Stopped):
            stop.guard(target).update()
        assert target.calls_finished == 1 and stop.requested  # the call ran to its end, then the stop came
        # outside a store call the stop is immediate, and a second SIGTERM does not cut the clean-up short
        stop = StopSignal()
        stop.install()
        with pytest.raises(Stopped):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_worker_that_cannot_start_fails_its_job(tmp_path):
    # a worker started for the job (a standby, started before the log directory broke, would take it instead)
    s = settings_for(
        tmp_path,
        make_fake_model_dir(tmp_path),
        test_enrolment_pipeline="support.service:crash_pipeline",
        standby_worker=False,
    )
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        logs = Path(s.data_dir) / "logs"
        logs.rmdir()
        logs.write_text("")  # a file where the workers' log directory should be: the worker's log cannot open
        pid = new_profile(c)
        job = wait_job(c, enrol(c, pid).json()["job_id"])
        assert job["status"] == "failed" and "could not start the enrolment worker" in job["error"], job
        assert leftovers(s.data_dir) == []
        assert enrol(c, pid).status_code == 202


@pytest.mark.slow
def test_timeout_kills_a_stubborn_worker_even_when_the_store_fails_once(tmp_path, monkeypatch):
    raised = fail_once_in_dispatcher(monkeypatch, "fail_job")
    s = settings_for(
        tmp_path,
        make_fake_model_dir(tmp_path),
        job_timeout_s=3,
        test_enrolment_pipeline="test_job_failures:stubborn_pipeline",
    )
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)
        t0 = time.time()
        job = wait_job(c, enrol(c, pid).json()["job_id"])  # 3 s, then SIGTERM (ignored), 5 s, SIGKILL
        assert raised == ["fail_job"]
        assert job["status"] == "failed" and job["error"] == "enrolment took longer than 3 s", job
        assert time.time() - t0 < 15
        worker = int((Path(s.run_dir) / "worker.pid").read_text())  # it ran: half an export was staged
        assert not alive(worker)
        assert leftovers(s.data_dir) == []  # the killed worker's staging directory too
        assert enrol(c, pid).status_code == 202


# ---------------------------------------------------------------- the standby worker
def wait_for(fn, timeout_s: float = 30.0):
    deadline = time.time() + timeout_s
    while not (got := fn()):
        assert time.time() < deadline, f"not within {timeout_s} s"
        time.sleep(0.1)
    return got


# support.service:fail_pipeline: the job reaches the pipeline, which fails it with its own message
PIPELINE_ERROR = "reference clip too static to adapt (test pipeline)"


def test_a_standby_worker_takes_the_next_job_and_another_starts_after_it(tmp_path):
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), test_enrolment_pipeline="support.service:fail_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        first = wait_for(lambda: standby_pids(s.data_dir))  # started while nothing runs
        assert len(first) == 1
        job_id = enrol(c, new_profile(c)).json()["job_id"]
        job = wait_job(c, job_id)
        assert job["status"] == "failed" and PIPELINE_ERROR in job["error"], job
        log = (Path(s.data_dir) / "logs" / f"{job_id}.log").read_text()
        assert f"standby: took job {job_id}" in log  # it ran in the process started ahead ...
        assert wait_gone(first[0], 10)  # ... which ended with it, one process per job
        second = wait_for(lambda: standby_pids(s.data_dir))
        assert second != first and len(second) == 1  # the next one waits already
    assert wait_gone(second[0], 10)  # a stopped server leaves no idle worker behind
    assert not list((Path(s.data_dir) / "logs").glob("standby-*.log"))


def test_a_standby_worker_that_died_does_not_cost_the_job(tmp_path):
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), test_enrolment_pipeline="support.service:fail_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        (standby,) = wait_for(lambda: standby_pids(s.data_dir))
        os.kill(standby, signal.SIGKILL)
        assert wait_gone(standby, 5)
        job_id = enrol(c, new_profile(c)).json()["job_id"]
        job = wait_job(c, job_id)
        assert PIPELINE_ERROR in job["error"], job  # it ran, in a worker started for it instead
        assert "standby: took job" not in (Path(s.data_dir) / "logs" / f"{job_id}.log").read_text()


@pytest.mark.slow
def test_sigkill_of_the_server_takes_its_idle_standby_worker_with_it(tmp_path):
    s, proc, base = start_server(tmp_path, "support.service:fail_pipeline")
    try:
        (standby,) = wait_for(lambda: standby_pids(s.data_dir))
        proc.kill()
        proc.wait(timeout=10)
        assert wait_gone(standby, 5), "the standby enrolment worker outlived its killed server"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in standby_pids(s.data_dir):
            os.kill(p, signal.SIGKILL)


# ---------------------------------------------------------------- restart: inputs of ended jobs go
def test_start_up_deletes_inputs_of_jobs_that_will_not_run(tmp_path):
    from imitator.service.storage import SQLiteStore

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        running, failed, queued = (enrol(c, new_profile(c)).json()["job_id"] for _ in range(3))
    store = SQLiteStore(s.db_path)
    assert store.claim_next_job().id == running  # as if the server died while it ran
    store.fail_job(failed, "enrolment failed")  # as if it ended but its inputs could not be deleted
    blobs = Path(s.data_dir) / "blobs"
    (blobs / "jobs" / "upload-cut-short").mkdir()  # an upload the server died in, never queued
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        assert c.get(f"/v1/jobs/{running}", headers=auth()).json()["status"] == "failed"
        assert c.get(f"/v1/jobs/{queued}", headers=auth()).json()["status"] == "queued"
        assert leftovers(s.data_dir) == [f"jobs/{queued}"]  # a queued job keeps its input: it will still run


# ---------------------------------------------------------------- the real server, stopped and killed
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(tmp_path: Path, pipeline: str):
    """`python -m imitator serve` (as benchmarks/service.py starts it) with a fake model and a test pipeline."""
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path))
    port = free_port()
    env = dict(
        os.environ,
        IMITATOR_DATA_DIR=str(s.data_dir),
        IMITATOR_API_KEYS=KEY_A,
        IMITATOR_HOST="127.0.0.1",
        IMITATOR_PORT=str(port),
        IMITATOR_MODEL_DIR=str(s.model_dir),
        IMITATOR_RUN_DIR=str(s.run_dir),
        IMITATOR_TEST_ENROLMENT_PIPELINE=pipeline,
        IMITATOR_WORKERS="1",
        IMITATOR_LOG_LEVEL="warning",
    )
    log = open(tmp_path / "server.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "imitator", "serve"],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        cwd=str(tmp_path),
    )
    log.close()
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 60
    while True:
        assert proc.poll() is None, (tmp_path / "server.log").read_text()
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return s, proc, base
        except httpx.HTTPError:
            pass
        assert time.time() < deadline, "server did not start"
        time.sleep(0.1)


@pytest.fixture
def server_and_worker(tmp_path):
    """A real server running a slow enrolment: (settings, server process, job id, worker pid)."""
    s, proc, base = start_server(tmp_path, "test_job_failures:slow_pipeline")
    worker = None
    try:
        with httpx.Client(base_url=base, timeout=30) as c:
            job_id = enrol(c, new_profile(c)).json()["job_id"]
            wait_job(c, job_id, stage="adapting")
        worker = int((Path(s.run_dir) / "worker.pid").read_text())
        assert alive(worker)
        yield s, proc, job_id, worker
    finally:
        for p in ([proc.pid] if proc.poll() is None else []) + ([worker] if worker and alive(worker) else []):
            os.kill(p, signal.SIGKILL)  # whatever the test left running
        proc.wait(timeout=10)


def stored_job(s, job_id) -> tuple:
    with sqlite3.connect(s.db_path) as con:
        return con.execute("SELECT status, error FROM jobs WHERE id=?", (job_id,)).fetchone()


@pytest.mark.slow
def test_sigterm_stops_the_worker_fails_the_job_and_deletes_its_inputs(server_and_worker, tmp_path):
    s, proc, job_id, worker = server_and_worker
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) in (0, -signal.SIGTERM), (tmp_path / "server.log").read_text()  # uvicorn re-raises it
    assert not alive(worker)
    assert stored_job(s, job_id) == ("failed", "interrupted by a server restart; please resubmit")
    assert leftovers(s.data_dir) == []


@pytest.mark.slow
def test_sigkill_of_the_server_takes_its_worker_with_it(server_and_worker, tmp_path):
    s, proc, job_id, worker = server_and_worker
    proc.kill()
    proc.wait(timeout=10)
    assert wait_gone(worker, 5), "the enrolment worker outlived its killed server"
    assert leftovers(s.data_dir) == []  # the worker cleaned up as it stopped
    assert stored_job(s, job_id)[0] == "running"  # nobody left to say otherwise ...
    s = settings_for(tmp_path, s.model_dir, workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:  # ... until the next start
        job = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        assert job["status"] == "failed" and job["error"] == "interrupted by a server restart; please resubmit"
        assert enrol(c, job["profile_id"]).status_code == 202


# ---------------------------------------------------------------- issue 35 (6): a failure's reason names its cause
def test_a_worker_that_dies_on_an_exception_names_it_without_paths(tmp_path, monkeypatch):
    """A worker that exits on an exception before it could record the failure itself (here: its pipeline's module
    raises when imported) used to fail the job with "exit code 1" only. The reason names the exception's class and
    message, with paths left out."""
    mods = tmp_path / "mods"
    mods.mkdir()
    secret = tmp_path / "secret-dir" / "weights.onnx"
    (mods / "leaky_pipeline_mod.py").write_text(
        f"raise FileNotFoundError(2, 'No such file or directory', {str(secret)!r})\n"
    )
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(mods), os.environ.get("PYTHONPATH", "")]))
    s = settings_for(
        tmp_path,
        make_fake_model_dir(tmp_path),
        test_enrolment_pipeline="leaky_pipeline_mod:pipeline",
        standby_worker=False,
    )
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        job = wait_job(c, enrol(c, new_profile(c)).json()["job_id"])
    assert job["status"] == "failed", job
    assert "exit code 1: FileNotFoundError: [Errno 2] No such file or directory" in job["error"], job
    assert str(tmp_path) not in job["error"] and "secret-dir" not in job["error"], job
    assert leftovers(s.data_dir) == []


def path_leaking_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Fails as a bug would, with the job's own paths in the message."""
    raise IndexError(f"index 900 is out of bounds for {out_dir}/features.npy")


def test_an_unforeseen_pipeline_error_is_named_without_paths(tmp_path):
    s = settings_for(
        tmp_path, make_fake_model_dir(tmp_path), test_enrolment_pipeline="test_job_failures:path_leaking_pipeline"
    )
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        job = wait_job(c, enrol(c, new_profile(c)).json()["job_id"])
    assert job["status"] == "failed", job
    assert "internal error (IndexError: index 900 is out of bounds for <path>" in job["error"], job
    assert str(tmp_path) not in job["error"], job
