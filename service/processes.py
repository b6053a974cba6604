"""Helpers for the enrolment worker processes the dispatchers start (service/jobs.py, fleet_worker.py, standby.py)."""
from __future__ import annotations

import subprocess
from pathlib import Path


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
