"""The metadata store on SQLAlchemy Core: one implementation for SQLite (the default, no server) and PostgreSQL.

``open_store(url, sqlite_path)`` picks the backend: a ``postgresql://`` URL (IMITATOR_DATABASE_URL) or, when there
is none, the SQLite file in the data directory. The schema is versioned with Alembic (service/migrations/); a store
brings its database to the newest revision when it opens it, databases from before the migrations included.

Transactions keep the semantics the SQLite-only store had: on SQLite every write transaction is ``BEGIN IMMEDIATE``
(writers take turns); on PostgreSQL the rows a transaction reads before writing are locked (``FOR UPDATE``; job
claiming skips rows another server holds, ``SKIP LOCKED``), always a profile before its jobs, so two transactions
never wait on each other in a circle.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import TypeVar

import sqlalchemy as sa
from sqlalchemy.exc import DBAPIError, IntegrityError

from .storage import (
    JOB_STATUSES,
    AnimationRecord,
    CharacterRecord,
    JobRecord,
    MetadataStore,
    OwnerQueueFull,
    ProfileRecord,
    new_id,
    now_iso,
)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
_MIGRATING = threading.Lock()
_R = TypeVar("_R")  # the record class a row is read into
ACTIVE = ("queued", "running")

# The schema as of the newest migration (the migrations keep their own frozen copies; tests compare the two).
# Times are ISO-8601 text, as the SQLite store always stored them. REAL on SQLite as before; double precision on
# PostgreSQL, whose REAL is single precision.
REAL: sa.types.TypeEngine[float] = sa.Double().with_variant(sa.REAL(), "sqlite")
metadata = sa.MetaData()
profiles = sa.Table(
    "profiles",
    metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("version", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("version_key", sa.Text),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("updated_at", sa.Text, nullable=False),
    sa.Column("gain", sa.Text),
    sa.Index("profiles_owner", "owner", "created_at"),
)
jobs = sa.Table(
    "jobs",
    metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("profile_id", sa.Text, nullable=False),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("progress", REAL, nullable=False, server_default=sa.text("0")),
    sa.Column("stage", sa.Text, nullable=False, server_default="queued"),
    sa.Column("error", sa.Text),
    sa.Column("input_key", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("updated_at", sa.Text, nullable=False),
    sa.Column("result", sa.Text),
    # fleet mode (revision 0002): the lease of the worker running the job, its attempts, the version it made
    sa.Column("attempts", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("lease_owner", sa.Text),
    sa.Column("lease_expires", REAL),
    sa.Column("started_at", REAL),
    sa.Column("enqueued_at", REAL),
    sa.Column("version", sa.Integer),
    sa.Index("jobs_status", "status", "created_at"),
)
# One queued or running enrolment per profile, enforced by the database (a second insert is an IntegrityError).
_active = jobs.c.status.in_(ACTIVE)
sa.Index("jobs_one_active_per_profile", jobs.c.profile_id, unique=True, sqlite_where=_active, postgresql_where=_active)
animations = sa.Table(
    "animations",
    metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("profile_id", sa.Text),
    sa.Column("profile_version", sa.Integer, nullable=False),
    sa.Column("format", sa.Text, nullable=False),
    sa.Column("frames", sa.Integer, nullable=False),
    sa.Column("fps", sa.Integer, nullable=False),
    sa.Column("duration_s", REAL, nullable=False),
    sa.Column("blob_key", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("info", sa.Text),
)

# the user's own characters (revision 0003; routes/characters.py)
characters = sa.Table(
    "characters",
    metadata,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("size_bytes", sa.Integer, nullable=False),
    sa.Column("blob_key", sa.Text, nullable=False),
    sa.Column("info", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Index("characters_owner", "owner", "created_at"),
)


def normalise_url(url: str | sa.URL) -> sa.URL:
    """``postgresql://`` means psycopg 3 here (SQLAlchemy's default driver for it, psycopg2, is not installed)."""
    u = sa.make_url(url)
    if u.drivername in ("postgresql", "postgres"):
        u = u.set(drivername="postgresql+psycopg")
    return u


def _sqlite_engine(url: sa.URL) -> sa.Engine:
    if url.database:
        Path(url.database).parent.mkdir(parents=True, exist_ok=True)
    # NullPool: one short connection per operation, as before, so the API threads and the worker processes share
    # the file and a remounted or replaced file is picked up at once.
    engine = sa.create_engine(url, poolclass=sa.NullPool, connect_args={"timeout": 30})

    @sa.event.listens_for(engine, "connect")
    def _connect(dbapi_conn, _record):
        dbapi_conn.isolation_level = None  # pysqlite must not begin transactions itself: _begin below does
        for pragma in ("journal_mode=WAL", "busy_timeout=30000", "synchronous=NORMAL"):
            dbapi_conn.execute(f"PRAGMA {pragma}")

    @sa.event.listens_for(engine, "begin")
    def _begin(conn):
        # writes: BEGIN IMMEDIATE takes the write lock up front, so two read-then-write transactions cannot both
        # read and then fail to upgrade their locks; reads: a plain (deferred) BEGIN, a snapshot that blocks no one
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("sqlite_immediate") else "BEGIN")

    return engine


@contextmanager
def _driver_errors(open_connection: Callable[[], AbstractContextManager[sa.Connection]]) -> Iterator[sa.Connection]:
    """The connection `open_connection()` gives, with SQLAlchemy's DBAPIError unwrapped to the driver's own
    exception (opening it included: connect() is eager, and a full disk can fail it)."""
    try:
        with open_connection() as c:
            yield c
    except DBAPIError as e:
        if e.orig is None:  # always set for an error the driver raised; nothing to unwrap otherwise
            raise
        raise e.orig from e


class SqlStore(MetadataStore):
    def __init__(self, url: str | sa.URL):
        u = normalise_url(url)
        # pre-ping: a pooled connection to a restarted or failed-over server is replaced, not handed out dead
        # connect_timeout: a database host that stopped answering fails a request (503) in seconds, not minutes
        self.engine = (
            _sqlite_engine(u)
            if u.get_backend_name() == "sqlite"
            else sa.create_engine(
                u, pool_pre_ping=True, connect_args={} if "connect_timeout" in u.query else {"connect_timeout": 10}
            )
        )
        self._writer = self.engine.execution_options(sqlite_immediate=True)
        self.migrate()

    def migrate(self) -> None:
        """Bring the database to the newest schema revision (see service/migrations/)."""
        from alembic import command
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
        # Alembic's `context` and `op` are module globals: one migration at a time in this process
        with _MIGRATING, self._tx() as c:
            if c.dialect.name == "postgresql":  # servers starting together migrate one after the other
                c.execute(sa.text("SELECT pg_advisory_xact_lock(7310624471)"))
            cfg.attributes["connection"] = c  # migrations/env.py runs on this connection, in this transaction
            command.upgrade(cfg, "head")

    def dispose(self) -> None:
        self.engine.dispose()

    def ping(self) -> None:
        """One round trip to the database (the readiness probe); raises the driver's error when it is unreachable."""
        with self._conn() as c:
            c.execute(sa.text("SELECT 1"))

    # A connection per operation (SQLite: a new one; PostgreSQL: from the pool). Driver errors reach the callers
    # unwrapped (sqlite3.OperationalError, psycopg's errors), as they did from the SQLite-only store:
    # problems.storage_failure turns the storage faults among them (a read-only or full disk) into 503s.
    def _conn(self) -> AbstractContextManager[sa.Connection]:
        return _driver_errors(self.engine.connect)

    def _tx(self) -> AbstractContextManager[sa.Connection]:
        return _driver_errors(self._writer.begin)

    @staticmethod
    def _first(c: sa.Connection, stmt: sa.Executable, record: Callable[..., _R]) -> _R | None:
        r = c.execute(stmt).mappings().first()
        return record(**r) if r else None

    def rename_owner(self, old: str, new: str) -> int:
        with self._tx() as c:
            return sum(
                c.execute(sa.update(t).where(t.c.owner == old).values(owner=new)).rowcount
                for t in (profiles, jobs, animations, characters)
            )

    # profiles
    def create_profile(self, owner: str, name: str) -> ProfileRecord:
        t = now_iso()
        rec = ProfileRecord(new_id(), owner, name, "generic", 0, None, t, t)
        with self._tx() as c:
            c.execute(
                sa.insert(profiles).values(
                    id=rec.id,
                    owner=owner,
                    name=name,
                    status=rec.status,
                    version=0,
                    version_key=None,
                    created_at=t,
                    updated_at=t,
                )
            )
        return rec

    def get_profile(self, owner: str, profile_id: str) -> ProfileRecord | None:
        with self._conn() as c:
            return self._first(
                c, sa.select(profiles).where(profiles.c.id == profile_id, profiles.c.owner == owner), ProfileRecord
            )

    def list_profiles(self, owner: str) -> list[ProfileRecord]:
        with self._conn() as c:
            rows = (
                c.execute(
                    sa.select(profiles).where(profiles.c.owner == owner).order_by(profiles.c.created_at, profiles.c.id)
                )
                .mappings()
                .all()
            )
        return [ProfileRecord(**r) for r in rows]

    def delete_profile(self, owner: str, profile_id: str) -> ProfileRecord | None:
        with self._tx() as c:
            rec = self._first(
                c,
                sa.select(profiles).where(profiles.c.id == profile_id, profiles.c.owner == owner).with_for_update(),
                ProfileRecord,
            )
            if rec is None:
                return None
            c.execute(sa.delete(profiles).where(profiles.c.id == profile_id))
            c.execute(
                sa.update(jobs)
                .where(jobs.c.profile_id == profile_id, jobs.c.status.in_(ACTIVE))
                .values(status="failed", error="profile deleted", stage="failed", updated_at=now_iso())
            )
        return rec

    # jobs
    def create_enrolment_job(
        self, owner: str, profile_id: str, job_id: str, input_key: str, max_active_per_owner: int | None = None
    ) -> JobRecord | None:
        t = now_iso()
        with self._tx() as c:
            if (
                c.execute(
                    sa.select(profiles.c.id)
                    .where(profiles.c.id == profile_id, profiles.c.owner == owner)
                    .with_for_update()
                ).first()
                is None
            ):
                return None
            # the count and the insert in one transaction (on PostgreSQL two of an owner's profiles enrolling at
            # the same moment can each see the other's job missing: the limit may be passed by one there)
            if max_active_per_owner is not None and self._active_count(c, owner) >= max_active_per_owner:
                raise OwnerQueueFull(owner)
            try:
                # a savepoint: on PostgreSQL a failed statement spoils its whole transaction, not only itself
                with c.begin_nested():
                    c.execute(
                        sa.insert(jobs).values(
                            id=job_id,
                            owner=owner,
                            profile_id=profile_id,
                            kind="enrolment",
                            status="queued",
                            progress=0.0,
                            stage="queued",
                            error=None,
                            input_key=input_key,
                            created_at=t,
                            updated_at=t,
                        )
                    )
            except IntegrityError:  # jobs_one_active_per_profile: one is already queued or running
                return None
            c.execute(sa.update(profiles).where(profiles.c.id == profile_id).values(status="enrolling", updated_at=t))
        return self.get_job(job_id)

    @staticmethod
    def _active_count(c: sa.Connection, owner: str) -> int:
        q = sa.select(sa.func.count()).select_from(jobs).where(jobs.c.owner == owner, jobs.c.status.in_(ACTIVE))
        return int(c.execute(q).scalar_one())

    def active_job_count(self, owner: str) -> int:
        with self._conn() as c:
            return self._active_count(c, owner)

    def active_job_for_profile(self, profile_id: str) -> JobRecord | None:
        with self._conn() as c:
            return self._first(
                c, sa.select(jobs).where(jobs.c.profile_id == profile_id, jobs.c.status.in_(ACTIVE)), JobRecord
            )

    def get_job(self, job_id: str, owner: str | None = None) -> JobRecord | None:
        q = sa.select(jobs).where(jobs.c.id == job_id)
        if owner is not None:
            q = q.where(jobs.c.owner == owner)
        with self._conn() as c:
            return self._first(c, q, JobRecord)

    def claim_next_job(self) -> JobRecord | None:
        with self._tx() as c:
            # SKIP LOCKED: another server claiming at the same moment takes the next job instead of waiting for
            # this one (SQLite ignores it: BEGIN IMMEDIATE already lets one claimer in at a time)
            job_id = c.execute(
                sa.select(jobs.c.id)
                .where(jobs.c.status == "queued")
                .order_by(jobs.c.created_at, jobs.c.id)
                .limit(1)
                .with_for_update(skip_locked=True)
            ).scalar()
            if job_id is None:
                return None
            c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id)
                .values(status="running", stage="starting", updated_at=now_iso())
            )
        return self.get_job(job_id)

    def update_job_progress(self, job_id: str, stage: str, progress: float) -> bool:
        progress = min(1.0, max(0.0, float(progress)))
        with self._tx() as c:
            never_back = sa.case((jobs.c.progress > progress, jobs.c.progress), else_=progress)  # MAX / GREATEST
            cur = c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id, jobs.c.status == "running")
                .values(stage=stage, progress=never_back, updated_at=now_iso())
            )
            return cur.rowcount == 1

    def _lock_job(self, c: sa.Connection, job_id: str, statuses: Sequence[str]) -> JobRecord | None:
        """Lock a job's profile, then the job (the order every transaction keeps); None unless it is in statuses."""
        profile_id = c.execute(sa.select(jobs.c.profile_id).where(jobs.c.id == job_id)).scalar()
        if profile_id is None:
            return None
        c.execute(sa.select(profiles.c.id).where(profiles.c.id == profile_id).with_for_update())
        return self._first(
            c, sa.select(jobs).where(jobs.c.id == job_id, jobs.c.status.in_(statuses)).with_for_update(), JobRecord
        )

    def complete_enrolment(
        self, job_id: str, version_key: str, result: dict | None = None, lease_owner: str | None = None
    ) -> int | None:
        """Idempotent: a job that has already completed (a second delivery, a worker that lost its lease) makes no
        second version; with lease_owner, only the worker holding the job's lease completes it."""
        t = now_iso()
        result_json = json.dumps(result) if result else None
        gain_json = json.dumps(result["gain"]) if result and "gain" in result else None
        with self._tx() as c:
            j = self._lock_job(c, job_id, ("running",))
            if j is None or (lease_owner is not None and j.lease_owner != lease_owner):
                return None
            version = c.execute(sa.select(profiles.c.version).where(profiles.c.id == j.profile_id)).scalar()
            if version is None:
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(status="failed", stage="failed", error="profile deleted", updated_at=t)
                )
                return None
            version = int(version) + 1
            c.execute(
                sa.update(profiles)
                .where(profiles.c.id == j.profile_id)
                .values(version=version, version_key=version_key, status="ready", gain=gain_json, updated_at=t)
            )
            c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    status="succeeded",
                    stage="done",
                    progress=1.0,
                    error=None,
                    result=result_json,
                    version=version,
                    lease_owner=None,
                    lease_expires=None,
                    updated_at=t,
                )
            )
        return version

    def fail_job(self, job_id: str, error: str, lease_owner: str | None = None) -> bool:
        """With lease_owner: only while that worker holds the job (not one that took it over since)."""
        t = now_iso()
        with self._tx() as c:
            j = self._lock_job(c, job_id, ACTIVE)
            if j is None or (lease_owner is not None and j.lease_owner != lease_owner):
                return False
            c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    status="failed", stage="failed", error=error, lease_owner=None, lease_expires=None, updated_at=t
                )
            )
            self._profile_after_failure(c, j.profile_id, t)
        return True

    @staticmethod
    def _profile_after_failure(c: sa.Connection, profile_id: str, t: str) -> None:
        # A profile that has a version stays 'ready' and keeps serving it (the failed attempt shows in its
        # last_enrolment); one that never had a version is 'failed' (it serves the generic style).
        c.execute(
            sa.update(profiles)
            .where(profiles.c.id == profile_id)
            .values(status=sa.case((profiles.c.version > 0, "ready"), else_="failed"), updated_at=t)
        )

    def latest_jobs(self, profile_ids: list[str]) -> dict[str, JobRecord]:
        """The most recent enrolment job of each profile (for its last_enrolment)."""
        if not profile_ids:
            return {}
        with self._conn() as c:
            rows = (
                c.execute(
                    sa.select(jobs)
                    .where(jobs.c.profile_id.in_(list(profile_ids)))
                    .order_by(jobs.c.created_at, jobs.c.id)
                )
                .mappings()
                .all()
            )
        return {r["profile_id"]: JobRecord(**r) for r in rows}

    def fail_running_jobs(self, error: str) -> list[str]:
        t = now_iso()
        with self._tx() as c:
            running = c.execute(sa.select(jobs.c.profile_id).where(jobs.c.status == "running")).scalars().all()
            # profiles first, in one order, then their jobs: the lock order of every other transaction
            c.execute(
                sa.select(profiles.c.id).where(profiles.c.id.in_(running)).order_by(profiles.c.id).with_for_update()
            )
            rows = c.execute(
                sa.select(jobs.c.id, jobs.c.profile_id).where(jobs.c.status == "running").with_for_update()
            ).all()
            for job_id, profile_id in rows:
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(status="failed", stage="failed", error=error, updated_at=t)
                )
                self._profile_after_failure(c, profile_id, t)
        return [r[0] for r in rows]

    def running_job_ids(self) -> list[str]:
        with self._conn() as c:
            return list(c.execute(sa.select(jobs.c.id).where(jobs.c.status == "running")).scalars())

    def job_counts(self) -> dict[str, int]:
        with self._conn() as c:
            rows = c.execute(sa.select(jobs.c.status, sa.func.count()).group_by(jobs.c.status)).all()
        counts = {s: 0 for s in JOB_STATUSES}
        counts.update({status: int(n) for status, n in rows})
        return counts

    # animations
    def create_animation(self, rec: AnimationRecord) -> AnimationRecord:
        with self._tx() as c:
            c.execute(
                sa.insert(animations).values(
                    id=rec.id,
                    owner=rec.owner,
                    profile_id=rec.profile_id,
                    profile_version=rec.profile_version,
                    format=rec.format,
                    frames=rec.frames,
                    fps=rec.fps,
                    duration_s=rec.duration_s,
                    blob_key=rec.blob_key,
                    created_at=rec.created_at,
                    info=rec.info,
                )
            )
        return rec

    def get_animation(self, owner: str, animation_id: str) -> AnimationRecord | None:
        with self._conn() as c:
            return self._first(
                c,
                sa.select(animations).where(animations.c.id == animation_id, animations.c.owner == owner),
                AnimationRecord,
            )

    def delete_animation(self, owner: str, animation_id: str) -> AnimationRecord | None:
        return self._delete_owned(animations, AnimationRecord, owner, animation_id)

    def _delete_owned(self, table: sa.Table, record: Callable[..., _R], owner: str, row_id: str) -> _R | None:
        """Delete one row of `owner`'s by id, locked first; returns it as it was (None: no such row of theirs)."""
        with self._tx() as c:
            rec = self._first(
                c, sa.select(table).where(table.c.id == row_id, table.c.owner == owner).with_for_update(), record
            )
            if rec is not None:
                c.execute(sa.delete(table).where(table.c.id == row_id))
        return rec

    # the orphan reaper's view (service/blob_reaper.py): one query each, the whole table's ids
    def profile_ids(self) -> set[str]:
        with self._conn() as c:
            return set(c.execute(sa.select(profiles.c.id)).scalars())

    def animation_blob_keys(self) -> set[str]:
        with self._conn() as c:
            return set(c.execute(sa.select(animations.c.blob_key)).scalars())

    def character_blob_keys(self) -> set[str]:
        with self._conn() as c:
            return set(c.execute(sa.select(characters.c.blob_key)).scalars())

    # characters (routes/characters.py)
    def create_character(self, rec: CharacterRecord) -> CharacterRecord:
        with self._tx() as c:
            c.execute(sa.insert(characters).values(**vars(rec)))
        return rec

    def get_character(self, owner: str, character_id: str) -> CharacterRecord | None:
        with self._conn() as c:
            return self._first(
                c,
                sa.select(characters).where(characters.c.id == character_id, characters.c.owner == owner),
                CharacterRecord,
            )

    def list_characters(self, owner: str) -> list[CharacterRecord]:
        with self._conn() as c:
            rows = (
                c.execute(
                    sa.select(characters)
                    .where(characters.c.owner == owner)
                    .order_by(characters.c.created_at, characters.c.id)
                )
                .mappings()
                .all()
            )
        return [CharacterRecord(**r) for r in rows]

    def delete_character(self, owner: str, character_id: str) -> CharacterRecord | None:
        return self._delete_owned(characters, CharacterRecord, owner, character_id)

    # fleet mode: leases (service/leases.py drives these)
    def claim_job(
        self, job_id: str, worker: str, lease_s: float, max_attempts: int, now: float | None = None
    ) -> tuple[str, JobRecord | None]:
        """Claim one delivered job for `worker`: ('claimed', job) for a queued job or one whose lease expired (its
        worker vanished), ('busy', job) while another worker's lease holds, ('failed', job) when a vanished worker's
        job has had its max_attempts, ('ended', job or None) when there is nothing to run."""
        now = time.time() if now is None else now
        t = now_iso()
        with self._tx() as c:
            j = self._lock_job(c, job_id, ACTIVE)
            if j is None:
                return "ended", None
            if j.status == "running" and j.lease_expires is not None and j.lease_expires > now:
                return "busy", j
            if j.status == "running" and j.attempts >= max_attempts:
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(
                        status="failed",
                        stage="failed",
                        error=lost_error(j.attempts),
                        lease_owner=None,
                        lease_expires=None,
                        updated_at=t,
                    )
                )
                self._profile_after_failure(c, j.profile_id, t)
                return "failed", None
            c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    status="running",
                    stage="starting",
                    attempts=j.attempts + 1,
                    lease_owner=worker,
                    lease_expires=now + lease_s,
                    started_at=now,
                    updated_at=t,
                )
            )
        return "claimed", self.get_job(job_id)

    def renew_lease(self, job_id: str, worker: str, lease_s: float) -> bool:
        """False when the job is no longer this worker's (ended, cancelled, taken over): it must stop."""
        with self._tx() as c:
            return (
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id, jobs.c.status == "running", jobs.c.lease_owner == worker)
                    .values(lease_expires=time.time() + lease_s)
                ).rowcount
                == 1
            )

    def release_job(self, job_id: str, worker: str) -> bool:
        """A worker that stops (SIGTERM) hands its job back: queued again, for another worker, at no attempt's cost."""
        with self._tx() as c:
            return (
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id, jobs.c.status == "running", jobs.c.lease_owner == worker)
                    .values(
                        status="queued",
                        stage="queued",
                        attempts=jobs.c.attempts - 1,
                        lease_owner=None,
                        lease_expires=None,
                        enqueued_at=None,
                        updated_at=now_iso(),
                    )
                ).rowcount
                == 1
            )

    def mark_enqueued(self, job_id: str, at: float | None = None) -> None:
        with self._tx() as c:
            c.execute(sa.update(jobs).where(jobs.c.id == job_id).values(enqueued_at=time.time() if at is None else at))

    def expired_leases(self, now: float | None = None) -> list[str]:
        """Running jobs whose worker stopped renewing its lease."""
        now = time.time() if now is None else now
        with self._conn() as c:
            return list(
                c.execute(sa.select(jobs.c.id).where(jobs.c.status == "running", jobs.c.lease_expires < now)).scalars()
            )

    def overdue_jobs(self, timeout_s: float, now: float | None = None) -> list[str]:
        """Running jobs whose current attempt started more than timeout_s ago."""
        now = time.time() if now is None else now
        with self._conn() as c:
            return list(
                c.execute(
                    sa.select(jobs.c.id).where(jobs.c.status == "running", jobs.c.started_at < now - timeout_s)
                ).scalars()
            )

    def requeue_expired(self, job_id: str, max_attempts: int, now: float | None = None) -> str:
        """A job whose lease expired: back to 'queued' for another worker ('requeued'), or failed once it has had
        max_attempts ('failed'); 'skipped' when it no longer is expired (renewed, ended, taken over)."""
        now = time.time() if now is None else now
        t = now_iso()
        with self._tx() as c:
            j = self._lock_job(c, job_id, ("running",))
            if j is None or j.lease_expires is None or j.lease_expires >= now:
                return "skipped"
            if j.attempts >= max_attempts:
                c.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(
                        status="failed",
                        stage="failed",
                        error=lost_error(j.attempts),
                        lease_owner=None,
                        lease_expires=None,
                        updated_at=t,
                    )
                )
                self._profile_after_failure(c, j.profile_id, t)
                return "failed"
            c.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    status="queued",
                    stage="queued",
                    lease_owner=None,
                    lease_expires=None,
                    enqueued_at=None,
                    updated_at=t,
                )
            )
        return "requeued"

    def unsent_jobs(self, older_than_s: float, now: float | None = None) -> list[str]:
        """Queued jobs whose message never reached the broker, or did so more than older_than_s ago (lost there)."""
        now = time.time() if now is None else now
        with self._conn() as c:
            return list(
                c.execute(
                    sa.select(jobs.c.id)
                    .where(
                        jobs.c.status == "queued",
                        sa.or_(jobs.c.enqueued_at.is_(None), jobs.c.enqueued_at < now - older_than_s),
                    )
                    .order_by(jobs.c.created_at)
                ).scalars()
            )


def lost_error(attempts: int) -> str:
    return (
        f"the enrolment worker was lost {attempts} time{'s' if attempts != 1 else ''} "
        "(its process or host stopped mid-job); please resubmit"
    )


class SQLiteStore(SqlStore):
    """The store on a SQLite file: the default, no database server."""

    def __init__(self, path: Path):
        self.path = Path(path)
        super().__init__(sa.URL.create("sqlite", database=str(self.path)))


def open_store(url: str | None, sqlite_path: Path) -> SqlStore:
    """The store for IMITATOR_DATABASE_URL when it is set, else the SQLite file at sqlite_path."""
    return SqlStore(url) if url else SQLiteStore(sqlite_path)
