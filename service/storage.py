"""Metadata and file storage behind small interfaces, so object storage can come later.

* ``MetadataStore``: profiles, jobs, animations. Implemented on SQLAlchemy for SQLite (the default) and PostgreSQL
  in ``service/sql_store.py`` (``SqlStore``, ``SQLiteStore``, ``open_store``), with the schema migrations.
* ``BlobStore``: named files and published directories, on a (shared) directory or an S3-compatible store:
  ``service/blobs.py`` (re-exported here: ``BlobStore``, ``LocalBlobStore``, ``atomic_write_bytes``).

A profile version is a *directory* the runtime loads by path (``motion_decoder.onnx``, ``basis.npz``,
``profile.json``); ``BlobStore.local_path`` gives that path (the S3 backend keeps a local copy there).
"""

from __future__ import annotations

import abc
import hashlib
import hmac
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime

from .blobs import BlobStore, LocalBlobStore, atomic_write_bytes  # noqa: F401  (their old home)

PROFILE_STATUSES = ("generic", "enrolling", "ready", "failed")
JOB_STATUSES = ("queued", "running", "succeeded", "failed")
INTERRUPTED_ERROR = "interrupted by a server restart; please resubmit"


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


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
    version: int  # 0 = generic style (no enrolment has succeeded yet)
    version_key: str | None  # blob prefix of the serving version directory
    created_at: str
    updated_at: str
    gain: str | None = None  # JSON: the serving version's enrolment gain (held-out losses), from its job


@dataclass
class JobRecord:
    id: str
    owner: str
    profile_id: str
    kind: str
    status: str
    progress: float
    stage: str
    error: str | None
    input_key: str
    created_at: str
    updated_at: str
    result: str | None = None  # JSON: what a finished enrolment reports (gain on the held-out references)
    # fleet mode (service/leases.py): claims by `imitator worker` processes
    attempts: int = 0
    lease_owner: str | None = None
    lease_expires: float | None = None  # epoch seconds
    started_at: float | None = None  # the current attempt's start, epoch seconds
    enqueued_at: float | None = None  # when its message last reached the broker
    version: int | None = None  # the profile version this job made (at most one)


@dataclass
class AnimationRecord:
    id: str
    owner: str
    profile_id: str | None
    profile_version: int
    format: str
    frames: int
    fps: int
    duration_s: float
    blob_key: str
    created_at: str
    info: str | None = None  # JSON: what the request did beyond the audio (e.g. the transcript alignment)


@dataclass
class CharacterRecord:
    id: str
    owner: str
    name: str
    size_bytes: int
    blob_key: str
    info: str  # JSON: runtime.character.CharacterInfo.summary()
    created_at: str


class OwnerQueueFull(Exception):
    """create_enrolment_job: the owner already has its limit of queued or running jobs."""


class MetadataStore(abc.ABC):
    @abc.abstractmethod
    def ping(self) -> None:
        """One round trip to the database (the readiness probe); raises the driver's error when it is unreachable."""

    @abc.abstractmethod
    def rename_owner(self, old: str, new: str) -> int:
        """Give everything `old` owns to `new` (the owner-id upgrade); returns the rows changed."""

    # profiles
    @abc.abstractmethod
    def create_profile(self, owner: str, name: str) -> ProfileRecord: ...
    @abc.abstractmethod
    def get_profile(self, owner: str, profile_id: str) -> ProfileRecord | None: ...
    @abc.abstractmethod
    def list_profiles(self, owner: str) -> list[ProfileRecord]: ...
    @abc.abstractmethod
    def delete_profile(self, owner: str, profile_id: str) -> ProfileRecord | None: ...

    # jobs
    @abc.abstractmethod
    def create_enrolment_job(
        self, owner: str, profile_id: str, job_id: str, input_key: str, max_active_per_owner: int | None = None
    ) -> JobRecord | None:
        """Queue a job and mark the profile enrolling in one transaction; None if one is already active, or the
        profile is gone. OwnerQueueFull when the owner has max_active_per_owner jobs queued or running."""

    @abc.abstractmethod
    def active_job_count(self, owner: str) -> int:
        """The owner's queued and running jobs."""

    @abc.abstractmethod
    def active_job_for_profile(self, profile_id: str) -> JobRecord | None:
        """The profile's queued or running job, if any."""

    @abc.abstractmethod
    def latest_jobs(self, profile_ids: list[str]) -> dict[str, JobRecord]: ...
    @abc.abstractmethod
    def get_job(self, job_id: str, owner: str | None = None) -> JobRecord | None: ...
    @abc.abstractmethod
    def claim_next_job(self) -> JobRecord | None:
        """Atomically move the oldest queued job to running and return it."""

    @abc.abstractmethod
    def update_job_progress(self, job_id: str, stage: str, progress: float) -> bool:
        """False when the job is no longer running (deleted profile, failed): the worker should stop."""

    @abc.abstractmethod
    def complete_enrolment(
        self, job_id: str, version_key: str, result: dict | None = None, lease_owner: str | None = None
    ) -> int | None:
        """Swap in the new version and mark the job succeeded, in one transaction. Returns the new
        version number, or None if the job is no longer running (so a second completion makes no second
        version), the profile is gone, or (with lease_owner) another worker holds the job now."""

    @abc.abstractmethod
    def fail_job(self, job_id: str, error: str, lease_owner: str | None = None) -> bool: ...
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
    def get_animation(self, owner: str, animation_id: str) -> AnimationRecord | None: ...
    @abc.abstractmethod
    def delete_animation(self, owner: str, animation_id: str) -> AnimationRecord | None: ...

    # characters (routes/characters.py)
    @abc.abstractmethod
    def create_character(self, rec: CharacterRecord) -> CharacterRecord: ...
    @abc.abstractmethod
    def get_character(self, owner: str, character_id: str) -> CharacterRecord | None: ...
    @abc.abstractmethod
    def list_characters(self, owner: str) -> list[CharacterRecord]: ...
    @abc.abstractmethod
    def delete_character(self, owner: str, character_id: str) -> CharacterRecord | None: ...

    # what the orphan reaper (service/blob_reaper.py) compares the blobs with
    @abc.abstractmethod
    def profile_ids(self) -> set[str]:
        """Every profile's id, of every owner."""

    @abc.abstractmethod
    def animation_blob_keys(self) -> set[str]:
        """Every animation row's blob key."""

    @abc.abstractmethod
    def character_blob_keys(self) -> set[str]:
        """Every character row's blob key."""


def __getattr__(name: str) -> object:
    # The SQL stores moved to sql_store, which imports this module; `from .storage import SQLiteStore` still works.
    if name in ("SqlStore", "SQLiteStore", "open_store"):
        from . import sql_store

        return getattr(sql_store, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
