"""Metadata and file storage behind small interfaces, so PostgreSQL / object storage can come later.

* ``MetadataStore``: profiles, jobs, animations (SQLite implementation: ``SQLiteStore``, WAL mode,
  one short connection per operation, so the API threads and the worker process can share it).
* ``BlobStore``: named files (local implementation: ``LocalBlobStore``; every write is a temp file
  in the same directory + ``os.replace``, so readers never see a half-written file).

A profile version is a *directory* the runtime loads by path (``motion_decoder.onnx``, ``basis.npz``,
``profile.json``); ``BlobStore.local_path`` gives that path (an object-store backend would keep a
local cache there).
"""
from __future__ import annotations

import abc
import hashlib
import hmac
import os
import shutil
import sqlite3
import tempfile
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator, Optional

PROFILE_STATUSES = ("generic", "enrolling", "ready", "failed")
JOB_STATUSES = ("queued", "running", "succeeded", "failed")
INTERRUPTED_ERROR = "interrupted by a server restart; please resubmit"


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def new_id() -> str:
    return uuid.uuid4().hex


def hash_key(api_key: str, secret: bytes) -> str:
    """Owner id stored in the database: never the key itself, and keyed with the server's secret, so a
    leaked database cannot be matched against guessed keys offline."""
    return hmac.new(secret, api_key.encode("utf-8"), hashlib.sha256).hexdigest()


def legacy_hash_key(api_key: str) -> str:
    """The owner id databases before the keyed one stored (unsalted SHA-256); only to upgrade them."""
    return hashlib.sha256(api_key.encode("utf-8")).hexdigest()


@dataclass
class ProfileRecord:
    id: str
    owner: str
    name: str
    status: str
    version: int              # 0 = generic style (no enrolment has succeeded yet)
    version_key: Optional[str]  # blob prefix of the serving version directory
    created_at: str
    updated_at: str
    gain: Optional[str] = None  # JSON: the serving version's enrolment gain (held-out losses), from its job


@dataclass
class JobRecord:
    id: str
    owner: str
    profile_id: str
    kind: str
    status: str
    progress: float
    stage: str
    error: Optional[str]
    input_key: str
    created_at: str
    updated_at: str
    result: Optional[str] = None    # JSON: what a finished enrolment reports (gain on the held-out references)


@dataclass
class AnimationRecord:
    id: str
    owner: str
    profile_id: Optional[str]
    profile_version: int
    format: str
    frames: int
    fps: int
    duration_s: float
    blob_key: str
    created_at: str
    info: Optional[str] = None      # JSON: what the request did beyond the audio (e.g. the transcript alignment)


class MetadataStore(abc.ABC):
    @abc.abstractmethod
    def rename_owner(self, old: str, new: str) -> int:
        """Give everything `old` owns to `new` (the owner-id upgrade); returns the rows changed."""

    # profiles
    @abc.abstractmethod
    def create_profile(self, owner: str, name: str) -> ProfileRecord: ...
    @abc.abstractmethod
    def get_profile(self, owner: str, profile_id: str) -> Optional[ProfileRecord]: ...
    @abc.abstractmethod
    def list_profiles(self, owner: str) -> list[ProfileRecord]: ...
    @abc.abstractmethod
    def delete_profile(self, owner: str, profile_id: str) -> Optional[ProfileRecord]: ...

    # jobs
    @abc.abstractmethod
    def create_enrolment_job(self, owner: str, profile_id: str, job_id: str, input_key: str) -> Optional[JobRecord]:
        """Queue a job and mark the profile enrolling in one transaction; None if one is already active."""
    @abc.abstractmethod
    def latest_jobs(self, profile_ids: list[str]) -> dict[str, "JobRecord"]: ...
    @abc.abstractmethod
    def get_job(self, job_id: str, owner: Optional[str] = None) -> Optional[JobRecord]: ...
    @abc.abstractmethod
    def claim_next_job(self) -> Optional[JobRecord]:
        """Atomically move the oldest queued job to running and return it."""
    @abc.abstractmethod
    def update_job_progress(self, job_id: str, stage: str, progress: float) -> bool:
        """False when the job is no longer running (deleted profile, failed): the worker should stop."""
    @abc.abstractmethod
    def complete_enrolment(self, job_id: str, version_key: str, result: Optional[dict] = None) -> Optional[int]:
        """Swap in the new version and mark the job succeeded, in one transaction. Returns the new
        version number, or None if the job is no longer running or the profile is gone."""
    @abc.abstractmethod
    def fail_job(self, job_id: str, error: str) -> bool: ...
    @abc.abstractmethod
    def fail_running_jobs(self, error: str) -> list[str]: ...
    @abc.abstractmethod
    def running_job_ids(self) -> list[str]: ...
    @abc.abstractmethod
    def job_counts(self) -> dict[str, int]: ...

    # animations
    @abc.abstractmethod
    def create_animation(self, rec: AnimationRecord) -> AnimationRecord: ...
    @abc.abstractmethod
    def get_animation(self, owner: str, animation_id: str) -> Optional[AnimationRecord]: ...
    @abc.abstractmethod
    def delete_animation(self, owner: str, animation_id: str) -> Optional[AnimationRecord]: ...


class BlobStore(abc.ABC):
    @abc.abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None: ...
    @abc.abstractmethod
    def get_bytes(self, key: str) -> Optional[bytes]: ...
    @abc.abstractmethod
    def exists(self, key: str) -> bool: ...
    @abc.abstractmethod
    def local_path(self, key: str) -> Path:
        """A local filesystem path for key (file or directory)."""
    @abc.abstractmethod
    def new_staging_dir(self, prefix: str) -> Path:
        """An empty directory on the same filesystem, to be published with ``publish_dir``."""
    @abc.abstractmethod
    def publish_dir(self, staging: Path, key: str) -> None:
        """Atomically make a finished staging directory visible under key."""
    @abc.abstractmethod
    def delete(self, key: str) -> None:
        """Delete a file or a whole directory prefix; missing keys are fine."""


_SCHEMA = """
CREATE TABLE IF NOT EXISTS profiles (
    id TEXT PRIMARY KEY, owner TEXT NOT NULL, name TEXT NOT NULL, status TEXT NOT NULL,
    version INTEGER NOT NULL DEFAULT 0, version_key TEXT, created_at TEXT NOT NULL, updated_at TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS profiles_owner ON profiles(owner, created_at);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, owner TEXT NOT NULL, profile_id TEXT NOT NULL, kind TEXT NOT NULL,
    status TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0, stage TEXT NOT NULL DEFAULT 'queued', error TEXT,
    input_key TEXT NOT NULL, created_at TEXT NOT NULL, updated_at TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status, created_at);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_one_active_per_profile ON jobs(profile_id)
    WHERE status IN ('queued', 'running');
CREATE TABLE IF NOT EXISTS animations (
    id TEXT PRIMARY KEY, owner TEXT NOT NULL, profile_id TEXT, profile_version INTEGER NOT NULL,
    format TEXT NOT NULL, frames INTEGER NOT NULL, fps INTEGER NOT NULL, duration_s REAL NOT NULL,
    blob_key TEXT NOT NULL, created_at TEXT NOT NULL, info TEXT);
"""
# Columns added after a table first shipped: (table, column, declaration). Databases made before them are
# upgraded in place when a store opens them.
_ADDED_COLUMNS = [("animations", "info", "TEXT"), ("jobs", "result", "TEXT"), ("profiles", "gain", "TEXT")]


class SQLiteStore(MetadataStore):
    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._conn() as c:
            c.execute("PRAGMA journal_mode=WAL")
            c.executescript(_SCHEMA)
            for table, column, decl in _ADDED_COLUMNS:
                if column not in {r[1] for r in c.execute(f"PRAGMA table_info({table})")}:
                    c.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")

    @contextmanager
    def _conn(self) -> Iterator[sqlite3.Connection]:
        conn = sqlite3.connect(self.path, timeout=30, isolation_level=None)
        conn.row_factory = sqlite3.Row
        try:
            conn.execute("PRAGMA busy_timeout=30000")
            conn.execute("PRAGMA synchronous=NORMAL")
            yield conn
        finally:
            conn.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._conn() as c:
            c.execute("BEGIN IMMEDIATE")
            try:
                yield c
            except BaseException:
                c.execute("ROLLBACK")
                raise
            c.execute("COMMIT")

    def rename_owner(self, old: str, new: str) -> int:
        with self._tx() as c:
            return sum(c.execute(f"UPDATE {t} SET owner=? WHERE owner=?", (new, old)).rowcount
                       for t in ("profiles", "jobs", "animations"))

    # profiles
    def create_profile(self, owner: str, name: str) -> ProfileRecord:
        t = now_iso()
        rec = ProfileRecord(new_id(), owner, name, "generic", 0, None, t, t)
        with self._tx() as c:
            c.execute("INSERT INTO profiles (id, owner, name, status, version, version_key, created_at, updated_at)"
                      " VALUES (?,?,?,?,?,?,?,?)",
                      (rec.id, rec.owner, rec.name, rec.status, rec.version, rec.version_key, t, t))
        return rec

    def get_profile(self, owner: str, profile_id: str) -> Optional[ProfileRecord]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM profiles WHERE id=? AND owner=?", (profile_id, owner)).fetchone()
        return ProfileRecord(**dict(r)) if r else None

    def list_profiles(self, owner: str) -> list[ProfileRecord]:
        with self._conn() as c:
            rows = c.execute("SELECT * FROM profiles WHERE owner=? ORDER BY created_at, id", (owner,)).fetchall()
        return [ProfileRecord(**dict(r)) for r in rows]

    def delete_profile(self, owner: str, profile_id: str) -> Optional[ProfileRecord]:
        with self._tx() as c:
            r = c.execute("SELECT * FROM profiles WHERE id=? AND owner=?", (profile_id, owner)).fetchone()
            if not r:
                return None
            c.execute("DELETE FROM profiles WHERE id=?", (profile_id,))
            c.execute("UPDATE jobs SET status='failed', error='profile deleted', stage='failed', updated_at=? "
                      "WHERE profile_id=? AND status IN ('queued','running')", (now_iso(), profile_id))
        return ProfileRecord(**dict(r))

    # jobs
    def create_enrolment_job(self, owner: str, profile_id: str, job_id: str, input_key: str) -> Optional[JobRecord]:
        t = now_iso()
        with self._tx() as c:
            p = c.execute("SELECT id FROM profiles WHERE id=? AND owner=?", (profile_id, owner)).fetchone()
            if not p:
                return None
            try:
                c.execute("INSERT INTO jobs (id, owner, profile_id, kind, status, progress, stage, error, input_key,"
                          " created_at, updated_at) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                          (job_id, owner, profile_id, "enrolment", "queued", 0.0, "queued", None, input_key, t, t))
            except sqlite3.IntegrityError:
                return None
            c.execute("UPDATE profiles SET status='enrolling', updated_at=? WHERE id=?", (t, profile_id))
        return self.get_job(job_id)

    def active_job_for_profile(self, profile_id: str) -> Optional[JobRecord]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM jobs WHERE profile_id=? AND status IN ('queued','running')",
                          (profile_id,)).fetchone()
        return JobRecord(**dict(r)) if r else None

    def get_job(self, job_id: str, owner: Optional[str] = None) -> Optional[JobRecord]:
        with self._conn() as c:
            if owner is None:
                r = c.execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
            else:
                r = c.execute("SELECT * FROM jobs WHERE id=? AND owner=?", (job_id, owner)).fetchone()
        return JobRecord(**dict(r)) if r else None

    def claim_next_job(self) -> Optional[JobRecord]:
        with self._tx() as c:
            r = c.execute("SELECT * FROM jobs WHERE status='queued' ORDER BY created_at, id LIMIT 1").fetchone()
            if not r:
                return None
            c.execute("UPDATE jobs SET status='running', stage='starting', updated_at=? WHERE id=?",
                      (now_iso(), r["id"]))
        return self.get_job(r["id"])

    def update_job_progress(self, job_id: str, stage: str, progress: float) -> bool:
        progress = min(1.0, max(0.0, float(progress)))
        with self._tx() as c:
            cur = c.execute("UPDATE jobs SET stage=?, progress=MAX(progress, ?), updated_at=? "
                            "WHERE id=? AND status='running'", (stage, progress, now_iso(), job_id))
            return cur.rowcount == 1

    def complete_enrolment(self, job_id: str, version_key: str, result: Optional[dict] = None) -> Optional[int]:
        import json
        t = now_iso()
        result_json = json.dumps(result) if result else None
        gain_json = json.dumps(result["gain"]) if result and "gain" in result else None
        with self._tx() as c:
            j = c.execute("SELECT * FROM jobs WHERE id=? AND status='running'", (job_id,)).fetchone()
            if not j:
                return None
            p = c.execute("SELECT * FROM profiles WHERE id=?", (j["profile_id"],)).fetchone()
            if not p:
                c.execute("UPDATE jobs SET status='failed', stage='failed', error='profile deleted', updated_at=? "
                          "WHERE id=?", (t, job_id))
                return None
            version = int(p["version"]) + 1
            c.execute("UPDATE profiles SET version=?, version_key=?, status='ready', gain=?, updated_at=? WHERE id=?",
                      (version, version_key, gain_json, t, p["id"]))
            c.execute("UPDATE jobs SET status='succeeded', stage='done', progress=1.0, error=NULL, result=?, "
                      "updated_at=? WHERE id=?", (result_json, t, job_id))
        return version

    def fail_job(self, job_id: str, error: str) -> bool:
        t = now_iso()
        with self._tx() as c:
            j = c.execute("SELECT * FROM jobs WHERE id=? AND status IN ('queued','running')", (job_id,)).fetchone()
            if not j:
                return False
            c.execute("UPDATE jobs SET status='failed', stage='failed', error=?, updated_at=? WHERE id=?",
                      (error, t, job_id))
            self._profile_after_failure(c, j["profile_id"], t)
        return True

    @staticmethod
    def _profile_after_failure(c: sqlite3.Connection, profile_id: str, t: str) -> None:
        # A profile that has a version stays 'ready' and keeps serving it (the failed attempt shows in its
        # last_enrolment); one that never had a version is 'failed' (it serves the generic style).
        c.execute("UPDATE profiles SET status=CASE WHEN version > 0 THEN 'ready' ELSE 'failed' END, updated_at=? "
                  "WHERE id=?", (t, profile_id))

    def latest_jobs(self, profile_ids: list[str]) -> dict[str, JobRecord]:
        """The most recent enrolment job of each profile (for its last_enrolment)."""
        if not profile_ids:
            return {}
        marks = ",".join("?" * len(profile_ids))
        with self._conn() as c:
            rows = c.execute(f"SELECT * FROM jobs WHERE profile_id IN ({marks}) ORDER BY created_at, id",
                             list(profile_ids)).fetchall()
        return {r["profile_id"]: JobRecord(**dict(r)) for r in rows}

    def fail_running_jobs(self, error: str) -> list[str]:
        t = now_iso()
        with self._tx() as c:
            rows = c.execute("SELECT id, profile_id FROM jobs WHERE status='running'").fetchall()
            for r in rows:
                c.execute("UPDATE jobs SET status='failed', stage='failed', error=?, updated_at=? WHERE id=?",
                          (error, t, r["id"]))
                self._profile_after_failure(c, r["profile_id"], t)
        return [r["id"] for r in rows]

    def running_job_ids(self) -> list[str]:
        with self._conn() as c:
            return [r["id"] for r in c.execute("SELECT id FROM jobs WHERE status='running'")]

    def job_counts(self) -> dict[str, int]:
        with self._conn() as c:
            rows = c.execute("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status").fetchall()
        counts = {s: 0 for s in JOB_STATUSES}
        counts.update({r["status"]: int(r["n"]) for r in rows})
        return counts

    # animations
    def create_animation(self, rec: AnimationRecord) -> AnimationRecord:
        with self._tx() as c:
            c.execute("INSERT INTO animations (id, owner, profile_id, profile_version, format, frames, fps, duration_s,"
                      " blob_key, created_at, info) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                      (rec.id, rec.owner, rec.profile_id, rec.profile_version, rec.format, rec.frames, rec.fps,
                       rec.duration_s, rec.blob_key, rec.created_at, rec.info))
        return rec

    def get_animation(self, owner: str, animation_id: str) -> Optional[AnimationRecord]:
        with self._conn() as c:
            r = c.execute("SELECT * FROM animations WHERE id=? AND owner=?", (animation_id, owner)).fetchone()
        return AnimationRecord(**dict(r)) if r else None

    def delete_animation(self, owner: str, animation_id: str) -> Optional[AnimationRecord]:
        with self._tx() as c:
            r = c.execute("SELECT * FROM animations WHERE id=? AND owner=?", (animation_id, owner)).fetchone()
            if r:
                c.execute("DELETE FROM animations WHERE id=?", (animation_id,))
        return AnimationRecord(**dict(r)) if r else None


def atomic_write_bytes(path: Path, data: bytes, mode: int = 0o644) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class LocalBlobStore(BlobStore):
    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / ".staging").mkdir(exist_ok=True)

    def _path(self, key: str) -> Path:
        p = (self.root / key).resolve()
        if self.root.resolve() not in p.parents:
            raise ValueError(f"bad blob key {key!r}")
        return p

    def put_bytes(self, key: str, data: bytes) -> None:
        atomic_write_bytes(self._path(key), data)

    def get_bytes(self, key: str) -> Optional[bytes]:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            return None

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def new_staging_dir(self, prefix: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=prefix + ".", dir=self.root / ".staging"))

    def publish_dir(self, staging: Path, key: str) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, dest)  # same filesystem: atomic; fails if dest exists and is non-empty

    def delete(self, key: str) -> None:
        p = self._path(key)
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            try:
                p.unlink()
            except FileNotFoundError:
                pass

    def clean_staging(self, prefix: str = "") -> None:
        """Remove the staging directories made with ``new_staging_dir(prefix)``; all of them without a prefix."""
        if prefix:
            for d in (self.root / ".staging").glob(f"{prefix}.*"):
                shutil.rmtree(d, ignore_errors=True)
            return
        shutil.rmtree(self.root / ".staging", ignore_errors=True)
        (self.root / ".staging").mkdir(exist_ok=True)
