"""Helpers for the enrolment worker processes the dispatchers start (service/jobs.py, fleet_worker.py, standby.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from .blobs import blob_env

if TYPE_CHECKING:
    from .settings import Settings


def terminate(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM (the worker cleans up: service.worker.StopSignal), then SIGKILL after ``grace_s``."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def log_tail(path: Path, n: int = 800) -> str:
    """The end of a worker's log, for the server's own log when the worker failed ('' when unreadable)."""
    try:
        return Path(path).read_text(errors="replace")[-n:].strip()
    except OSError:
        return ""


def start_worker(settings: Settings, which: list[str], log_path: Path, stdin: int) -> subprocess.Popen:
    """``python -m imitator.service.worker`` with ``which`` (``--job ID ...`` or ``--standby ...``) for this
    dispatcher's settings, its output appended to log_path, in a session of its own."""
    s = settings
    # --parent-pid: the worker stops itself when this process dies, even by SIGKILL (worker.stop_with_parent)
    cmd = [
        sys.executable,
        "-m",
        "imitator.service.worker",
        *which,
        "--data-dir",
        str(s.data_dir),
        "--run-dir",
        str(s.run_dir),
        "--model-dir",
        str(s.model_dir),
        "--adapt-config",
        json.dumps(s.adapt_config),
        "--parent-pid",
        str(os.getpid()),
    ]
    if s.test_enrolment_pipeline:  # the tests' stand-in for the real pipeline (Settings.test_enrolment_pipeline)
        cmd += ["--test-pipeline", s.test_enrolment_pipeline]
    # the worker opens this dispatcher's database: its URL in the environment (not argv: it may hold a password)
    env = {k: v for k, v in os.environ.items() if k != "IMITATOR_DATABASE_URL"}
    if s.database_url:
        env["IMITATOR_DATABASE_URL"] = s.database_url
    env = blob_env(env, s)  # and its blob store (settings may come from a .env the child never reads)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "ab") as logf:
        return subprocess.Popen(
            cmd,
            stdout=logf,
            stderr=subprocess.STDOUT,
            stdin=stdin,
            cwd=str(s.data_dir),
            start_new_session=True,
            env=env,
        )
