"""Transcript alignment (pocketsphinx) in worker processes, so that it cannot stall the API.

pocketsphinx holds the GIL while it decodes: run in a request's thread, one 299 s animation with a long transcript
stalled /healthz for 9.3 s and a live stream's frames for 8.7 s, and each thread kept its own decoders (32 text
animations at once: 0.8 -> 2.55 GB, kept). Here the alignments run in a ProcessPoolExecutor of `workers`
processes (spawned: no copy of the server's threads or sockets), started on the first transcript, each with one
aligner; the request's thread only waits for the answer, without the GIL. At most `workers + queue` alignments
are in or waiting for the pool; the next is refused with 503 `busy`, so memory and waiting are bounded.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from imitator.runtime.text_alignment import TextAlignment

log = logging.getLogger("imitator.service")
ALIGN_TIMEOUT_S = 300.0  # a 300 s clip aligns in about 5 s on one core; beyond this the worker is stuck

_worker_aligner: Any = None  # in a pool process only: its one aligner, made by _init_worker


def _init_worker() -> None:
    global _worker_aligner  # per worker process, never in the server process
    from imitator.runtime.text_alignment import TranscriptAligner

    _worker_aligner = TranscriptAligner()


def _align(audio: np.ndarray, text: str) -> TextAlignment:
    return _worker_aligner.align(audio, text)


class ProcessAligner:
    """The TranscriptAligner interface (`align(audio, text) -> TextAlignment`), run in a bounded process pool."""

    def __init__(self, workers: int = 1, queue: int = 4):
        self.workers = max(1, int(workers))
        self._slots = threading.BoundedSemaphore(self.workers + max(0, int(queue)))
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers, mp_context=get_context("spawn"), initializer=_init_worker
                )
            return self._pool

    def align(self, audio: np.ndarray, text: str) -> TextAlignment:
        from .engine import Busy

        if not self._slots.acquire(blocking=False):
            raise Busy("every transcript aligner is busy and its queue is full; retry shortly")
        try:
            try:
                future = self._executor().submit(_align, np.asarray(audio, np.float32), text)
            except (OSError, RuntimeError) as e:  # no process could be started (exec refused, no pipes left)
                log.error("transcript aligner process could not start: %s", e)
                self._reset()
                raise Busy("the transcript aligner could not start; retry later") from None
            try:
                return future.result(timeout=ALIGN_TIMEOUT_S)
            except (BrokenProcessPool, TimeoutError):  # a worker died or hangs: a new pool for the next request
                log.error("transcript aligner process failed; restarting the pool")
                self._reset()
                raise Busy("the transcript aligner failed; retry") from None
        finally:
            self._slots.release()

    def _reset(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            for proc in list(getattr(pool, "_processes", {}).values()):  # a hung decoder does not exit by itself
                proc.kill()
            pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self._reset()
