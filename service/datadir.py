"""One server per data directory (the embedded mode): an exclusive lock on DATA_DIR/server.lock, taken
before start-up recovery. Without it a second server on the same directory took the first one's running
enrolment for an interrupted one and failed it."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from .settings import ConfigurationError

LOCK_NAME = "server.lock"


class DataDirLock:
    def __init__(self, data_dir: Path):
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        # held read-only (flock does not need write access): an open writable file would keep the data
        # directory's file system from being remounted read-only; not inherited by worker processes
        fd = os.open(self.path, os.O_RDONLY | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise ConfigurationError(
                f"the data directory {self.data_dir} is in use by another Imitator server (pid {holder}); "
                "stop that server, or give this one another IMITATOR_DATA_DIR"
            ) from None
        self._fd = fd
        with open(self.path, "w") as f:  # the holder's pid, for the message above
            f.write(f"{os.getpid()}\n")

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None
