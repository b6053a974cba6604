"""Real fleet processes on one machine, for tests/test_fleet.py and benchmarks/fleet.py: API replicas
(`python -m imitator serve`, the project's server entry point) on free loopback ports and `python -m imitator worker`
processes, all sharing one PostgreSQL database, one RabbitMQ queue, one data directory, one owner secret and one
API key. Processes are killed with real signals; the broker is restarted with `rabbitmqctl`. Nothing is mocked.

The load (animations and enrolments alternating across replicas) is in benchmarks/fleet_load.py."""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

from .audio import wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/test"
AMQP = "amqp://guest:guest@127.0.0.1:5672/%2F"
KEY = "fleet-bench-key"
OWNER_SECRET = "fleet-bench-owner-secret"
VERTICES = 468  # the shipped model's topology: enrolment clips must match it


# ---------------------------------------------------------------- inputs
def wav(samples: np.ndarray) -> bytes:
    return wav_bytes(samples)


def clip(seconds: float = 4.0, seed: int = 0) -> bytes:
    """A small valid enrolment clip (NPZ vertices on the shipped topology), as tests/support/service.clip_npz."""
    rng = np.random.default_rng(seed)
    T = int(round(seconds * 30))
    tpl = (rng.standard_normal((VERTICES, 3)) * 0.03).astype(np.float32)
    verts = (tpl[None] + 0.002 * rng.standard_normal((T, VERTICES, 3))).astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=verts, fps=np.float32(30), template=tpl)
    return buf.getvalue()


# ---------------------------------------------------------------- the enrolment pipeline the workers run
def cpu_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """A stand-in for the adaptation (about 5-20 s of torch per job here, benchmarks/results/enrol.md):
    IMITATOR_FLEET_WORK_S seconds of this process's CPU time (matrix products, so two workers really compete for the
    cores), then the generic decoder and basis are published as the profile's version. Runs in the worker's child,
    like the real pipeline."""
    work_s = float(os.environ.get("IMITATOR_FLEET_WORK_S", "1.0"))
    a = np.random.default_rng(0).random((160, 160))
    t0 = time.process_time()
    while time.process_time() - t0 < work_s:
        a = a @ a
        a /= np.abs(a).max()
        progress("adapting: stage1", 0.5)
    for name in ("motion_decoder.onnx", "basis.npz"):
        shutil.copy(Path(model_dir) / name, Path(out_dir) / name)
    progress("exporting", 0.9)


# ---------------------------------------------------------------- servers the fleet shares
@contextmanager
def pg_database(admin_url: str = PG_ADMIN) -> Iterator[str]:
    """A database of this run's own (dropped afterwards); yields its URL."""
    import psycopg

    admin = psycopg.connect(admin_url, autocommit=True, connect_timeout=5)
    name = f"imitator_fleet_{uuid.uuid4().hex[:10]}"
    admin.execute(f"CREATE DATABASE {name}")
    try:
        yield admin_url.rsplit("/", 1)[0] + "/" + name
    finally:
        admin.execute(f"DROP DATABASE {name} WITH (FORCE)")
        admin.close()


@contextmanager
def amqp_queue(url: str = AMQP) -> Iterator[str]:
    """A queue name of this run's own; the queue (and Dramatiq's delay / dead-letter queues) deleted afterwards."""
    import pika

    name = f"imitator-fleet-{uuid.uuid4().hex[:10]}"
    try:
        yield name
    finally:
        try:
            conn = pika.BlockingConnection(pika.URLParameters(url))
            ch = conn.channel()
            for q in (name, f"{name}.DQ", f"{name}.XQ"):
                ch.queue_delete(q)
            conn.close()
        except Exception as e:  # the broker down at the very end: report, do not mask the run's own error
            print(f"could not delete queue {name}: {e}", file=sys.stderr)


def rabbitmq_stop_app() -> None:
    subprocess.run(["rabbitmqctl", "-q", "stop_app"], check=True, capture_output=True, timeout=120)


def rabbitmq_start_app() -> None:
    subprocess.run(["rabbitmqctl", "-q", "start_app"], check=True, capture_output=True, timeout=120)


def wait_broker(url: str = AMQP, timeout_s: float = 60.0) -> float:
    """Seconds until the broker accepts a connection again."""
    import pika

    t0 = time.monotonic()
    while True:
        try:
            p = pika.URLParameters(url)
            p.connection_attempts, p.socket_timeout = 1, 2
            pika.BlockingConnection(p).close()
            return time.monotonic() - t0
        except Exception:
            if time.monotonic() - t0 > timeout_s:
                raise
            time.sleep(0.1)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- the fleet's processes
class Proc:
    def __init__(self, name: str, popen: subprocess.Popen, log: Path, port: int | None = None):
        self.name, self.popen, self.log, self.port = name, popen, log, port

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 3000) -> str:
        return f"--- {self.name} ({self.log})\n" + (
            self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""
        )


class Fleet:
    """API replicas and workers on one shared database, queue and data directory."""

    def __init__(
        self,
        root: Path,
        database_url: str,
        queue_name: str,
        queue_url: str = AMQP,
        lease_s: float = 2.0,
        pipeline: str = "harness.fleet:cpu_pipeline",
        work_s: float = 1.0,
        threads: int = 1,
        extra_env: dict | None = None,
    ):
        self.root = Path(root)
        self.data_dir = self.root / "shared-data"
        run_dir = self.root / "run"  # enrolment needs a training run dir; the stand-in pipeline never reads it
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text("{}")
        self.database_url, self.queue_url, self.queue_name = database_url, queue_url, queue_name
        pythonpath = [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
        self.env.update(
            PYTHONPATH=os.pathsep.join(pythonpath),
            IMITATOR_DATA_DIR=str(self.data_dir),
            IMITATOR_DATABASE_URL=database_url,
            IMITATOR_QUEUE_URL=queue_url,
            IMITATOR_QUEUE_NAME=queue_name,
            IMITATOR_LEASE_S=str(lease_s),
            IMITATOR_OWNER_SECRET=OWNER_SECRET,
            IMITATOR_API_KEYS=KEY,
            IMITATOR_MODEL_DIR=str(EXPORT),
            IMITATOR_RUN_DIR=str(run_dir),
            IMITATOR_TEST_ENROLMENT_PIPELINE=pipeline,
            IMITATOR_FLEET_WORK_S=str(work_s),
            IMITATOR_THREADS=str(threads),
            IMITATOR_LOG_LEVEL="warning",
            IMITATOR_JOB_TIMEOUT_S="300",
        )
        self.env.update(extra_env or {})
        self.apis: list[Proc] = []
        self.workers: list[Proc] = []
        self._n = 0

    def _spawn(self, name: str, args: list[str], env: dict) -> tuple[subprocess.Popen, Path]:
        self._n += 1
        log = self.root / f"{name}.{self._n}.log"
        with open(log, "wb") as f:
            p = subprocess.Popen(
                [sys.executable, "-m", "imitator", *args],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=str(self.root),
            )
        return p, log

    # API replicas ---------------------------------------------------------------------------
    def start_api(self, index: int | None = None, port: int | None = None, timeout_s: float = 120) -> Proc:
        """Start replica `index` (a new one when None; the same port again when restarting it) and wait for /readyz."""
        if index is not None and index < len(self.apis):
            port = port or self.apis[index].port
        port = port or free_port()
        env = dict(self.env, IMITATOR_PORT=str(port), IMITATOR_HOST="127.0.0.1")
        popen, log = self._spawn(f"api{index if index is not None else len(self.apis)}", ["serve"], env)
        proc = Proc(f"api:{port}", popen, log, port)
        if index is not None and index < len(self.apis):
            self.apis[index] = proc
        else:
            self.apis.append(proc)
        self.wait_ready(proc, timeout_s)
        return proc

    def wait_ready(self, proc: Proc, timeout_s: float = 120) -> float:
        t0 = time.monotonic()
        while True:
            assert proc.alive(), f"{proc.name} exited ({proc.popen.returncode})\n{proc.tail()}"
            try:
                if httpx.get(f"{proc.url}/readyz", timeout=5).status_code == 200:
                    return time.monotonic() - t0
            except httpx.HTTPError:
                pass
            assert time.monotonic() - t0 < timeout_s, f"{proc.name} not ready after {timeout_s} s\n{proc.tail()}"
            time.sleep(0.1)

    # workers --------------------------------------------------------------------------------
    def start_worker(self, timeout_s: float = 60) -> Proc:
        env = dict(self.env, IMITATOR_LOG_LEVEL="info")  # its "consuming" line says it is attached to the queue
        popen, log = self._spawn(f"worker{len(self.workers)}", ["worker"], env)
        proc = Proc(f"worker:{popen.pid}", popen, log)
        self.workers.append(proc)
        t0 = time.monotonic()
        while b"consuming" not in log.read_bytes():
            assert proc.alive(), proc.tail()
            assert time.monotonic() - t0 < timeout_s, proc.tail()
            time.sleep(0.05)
        return proc

    # faults and shutdown --------------------------------------------------------------------
    @staticmethod
    def kill9(proc: Proc) -> None:
        proc.popen.send_signal(signal.SIGKILL)
        proc.popen.wait(timeout=30)

    def logs(self) -> str:
        return "\n".join(p.tail() for p in self.apis + self.workers)

    def stop(self) -> None:
        procs = [p for p in self.apis + self.workers if p.alive()]
        for p in procs:
            p.popen.terminate()
        for p in procs:
            try:
                p.popen.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()
