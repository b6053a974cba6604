"""The orphan reaper: blobs no row names any more are deleted, so rows and blobs cannot drift apart for long.

Writes put the blob first and the row second, deletions remove the blob first (service/blobs.py
stored_before_row, routes), so a failure leaves a blob without a row at worst, never a row without its blob. Such
orphans (a crash between the two steps, a store that refused a delete) are what this removes:

* ``animations/<id>.<ext>`` with no animation row naming it;
* ``characters/<id>.glb`` with no character row naming it;
* ``profiles/<id>/`` with no profile row of that id;
* ``jobs/<id>/`` whose job is missing or has ended (the dispatcher normally deletes those at once).

A blob is deleted once two sweeps at least ``min_age_s`` apart both found it orphaned, so a blob written a moment
before its row (a request in flight, here or on another replica) is never taken. ``sweep(now=True)`` deletes at
once: the embedded server's start, when no request is in flight and it holds the data directory's lock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from .blobs import BlobStore, StorageUnavailable
from .storage import MetadataStore

log = logging.getLogger("imitator.service")
ENDED = ("succeeded", "failed")


class BlobReaper:
    def __init__(
        self, store: MetadataStore, blobs: BlobStore, min_age_s: float, clock: Callable[[], float] = time.monotonic
    ):
        self.store, self.blobs, self.min_age_s, self.clock = store, blobs, float(min_age_s), clock
        self._seen: dict[str, float] = {}  # orphan key -> when a sweep first found it orphaned

    def orphans(self) -> list[str]:
        """The keys no row names now."""
        found = []
        named = self.store.animation_blob_keys()
        found += [k for k in self.blobs.list("animations") if k not in named]
        characters = self.store.character_blob_keys()
        found += [k for k in self.blobs.list("characters") if k not in characters]
        profiles = self.store.profile_ids()
        found += [f"profiles/{p}" for p in self.blobs.children("profiles") if p not in profiles]
        for job_id in self.blobs.children("jobs"):
            job = self.store.get_job(job_id)
            if job is None or job.status in ENDED:
                found.append(f"jobs/{job_id}")
        return found

    def sweep(self, now: bool = False) -> list[str]:
        """Delete the orphans old enough (all of them with `now`); returns the keys deleted."""
        t = self.clock()
        orphans = set(self.orphans())
        self._seen = {k: self._seen.get(k, t) for k in orphans}  # keys with a row again are forgotten
        deleted = []
        for key, first in sorted(self._seen.items()):
            if now or t - first >= self.min_age_s:
                try:
                    self.blobs.delete(key)
                except OSError as e:  # an unwritable store: the next sweep tries again
                    log.warning("blob reaper: could not delete orphan %s: %s", key, e)
                    continue
                deleted.append(key)
                del self._seen[key]
        if deleted:
            log.info("blob reaper: deleted %d orphaned blob(s): %s", len(deleted), ", ".join(deleted[:10]))
        return deleted


class ReaperThread:
    """Runs a sweep every `interval_s` in a daemon thread until stop()."""

    def __init__(self, reaper: BlobReaper, interval_s: float):
        self.reaper, self.interval_s = reaper, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="imitator-blob-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.reaper.sweep()
            except (StorageUnavailable, OSError) as e:
                log.warning("blob reaper: sweep skipped: %s", e)
            except Exception:  # a database outage: the next sweep tries again
                log.exception("blob reaper: sweep failed")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
