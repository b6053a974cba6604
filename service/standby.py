"""One enrolment worker started ahead: ``python -m imitator.service.worker --standby``.

Starting a worker (Python, onnxruntime, torch, mediapipe) takes seconds on 2 cores, more than the adaptation
itself now. So while no job runs, the embedded dispatcher (service/jobs.py) and the fleet worker
(service/fleet_worker.py) keep one worker that has done its imports and waits for a line on its stdin: the
next job. Each job still gets a process of its own (``take`` hands the standby over; a new one is started by
the next ``keep`` that finds nothing running), so stopping, timing out or killing a job ends that job only.

A standby is only started while idle: its imports take both cores, and a job running beside them paid for it
(measured: a video enrolment 11 s -> 14-18 s). One that exits by itself (a broken install?) is logged and
replaced at most every ``RETRY_S``; a job that finds none gets a worker started for it, as before.
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

from .processes import log_tail, terminate

log = logging.getLogger("imitator.service")

RETRY_S = 30.0
LOG_GLOB = "standby-*.log"

# (worker argv after the module, log file, stdin) -> the started worker
StartWorker = Callable[[list[str], Path, int], subprocess.Popen]


class Standby:
    """The standby worker of one dispatcher. ``keep`` must be called from a thread that lives as long as the
    dispatcher (the worker's parent-death signal is tied to the thread that started it); ``take`` from any."""

    def __init__(self, log_dir: Path, start: StartWorker, args: list[str] | None = None):
        self.log_dir = Path(log_dir)
        self._start = start
        self._args = ["--standby"] + list(args or [])
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._log: Path | None = None
        self._not_before = 0.0

    def keep(self, idle: bool) -> None:
        """Start a standby when there is none alive and nothing runs (``idle``)."""
        with self._lock:
            if self._proc is not None and self._proc.poll() is None:
                return
            if self._proc is not None:
                assert self._log is not None  # set together with _proc
                log.error(
                    "the standby enrolment worker exited by itself (code %s); next try in %g s\n%s",
                    self._proc.returncode,
                    RETRY_S,
                    log_tail(self._log),
                )
                self._forget_log()
                self._proc, self._not_before = None, time.monotonic() + RETRY_S
            if not idle or time.monotonic() < self._not_before:
                return
            path = self.log_dir / f"standby-{os.getpid()}-{time.monotonic_ns()}.log"
            try:
                self._proc, self._log = self._start(self._args, path, subprocess.PIPE), path
            except Exception:
                log.exception("could not start a standby enrolment worker; next try in %g s", RETRY_S)
                self._not_before = time.monotonic() + RETRY_S

    def take(self, line: str, log_path: Path) -> tuple[subprocess.Popen, Path] | None:
        """Hand the job (``line`` on the standby's stdin) over: (its process, its log, renamed to ``log_path``),
        or None when there is no standby alive (the job then needs a worker of its own)."""
        with self._lock:
            proc, path, self._proc = self._proc, self._log, None
            if proc is None:
                return None
            assert path is not None and proc.stdin is not None  # set with _proc; started with stdin=PIPE
            try:
                if proc.poll() is not None:
                    raise BrokenPipeError(f"exited with code {proc.returncode}")
                proc.stdin.write(f"{line}\n".encode())
                proc.stdin.close()
            except (OSError, ValueError) as e:  # it died while idle
                log.warning("the standby enrolment worker was gone (%s)\n%s", e, log_tail(path))
                _end(proc)
                self._forget_log(path)
                return None
            try:
                os.replace(path, log_path)
            except OSError:
                log.warning("the worker's log stays at %s", path)
                return proc, path
            return proc, log_path

    def drop(self) -> None:
        """Stop an idle standby (at shutdown)."""
        with self._lock:
            proc, self._proc = self._proc, None
            if proc is not None:
                _end(proc)
                self._forget_log()

    def remove_stale_logs(self) -> None:
        """Logs of standbys a killed dispatcher left behind (they died with it)."""
        for stale in self.log_dir.glob(LOG_GLOB):
            stale.unlink(missing_ok=True)

    def _forget_log(self, path: Path | None = None) -> None:
        path = path or self._log
        self._log = None
        if path is not None:
            path.unlink(missing_ok=True)


def _end(proc: subprocess.Popen) -> None:
    try:
        if proc.stdin is not None:  # always (stdin=PIPE)
            proc.stdin.close()  # EOF: an idle standby exits by itself
    except OSError:
        pass
    terminate(proc)
