"""The metadata store's contract, on SQLite and on a real PostgreSQL (127.0.0.1:5432, trust auth, database `test`;
`bash .ci/services` starts it): every case runs on both. Plus the schema migrations (a fresh database, a database
the releases before migrations made, servers starting together) and one enrolment through the real server with its
metadata in PostgreSQL.

The PostgreSQL cases fail, never skip, when the server cannot be reached. They run in a database made for this
test run (dropped after it), each test in a schema of its own."""

from __future__ import annotations

import sqlite3
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import psycopg
import pytest
import sqlalchemy as sa

from imitator.service.sql_store import SQLiteStore, SqlStore, metadata
from imitator.service.storage import AnimationRecord, now_iso
from support.service import auth, clip_npz, running_server, settings_for, speech_like, wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
PG = "postgresql://postgres@127.0.0.1:5432"
HEAD = "0003"


# ---------------------------------------------------------------- the two backends
@pytest.fixture(scope="module")
def pg_database():
    """A database of this test run's own; yields its URL, drops it afterwards."""
    try:
        admin = psycopg.connect(f"{PG}/test", autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as e:
        pytest.fail(
            f"PostgreSQL is not reachable on 127.0.0.1:5432 (trust auth, database 'test'): {e}\n"
            "The store tests need it and never skip: start it (bash .ci/services) and rerun.",
            pytrace=False,
        )
    name = f"imitator_test_{uuid.uuid4().hex[:12]}"
    admin.execute(f"CREATE DATABASE {name}")
    try:
        yield f"{PG}/{name}"
    finally:
        admin.execute(f"DROP DATABASE {name} WITH (FORCE)")  # FORCE: pooled connections of the stores under test
        admin.close()


def new_pg_schema(database_url: str) -> str:
    """A fresh schema in the test database; the URL that makes it the connections' search_path."""
    schema = f"s_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(database_url, autocommit=True) as c:
        c.execute(f"CREATE SCHEMA {schema}")
    return f"{database_url}?options=-csearch_path%3D{schema}"


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'meta.sqlite3'}"
    return new_pg_schema(request.getfixturevalue("pg_database"))


def open_url(url: str) -> SqlStore:
    # SQLite through SQLiteStore, the class the server opens its file with
    return SQLiteStore(Path(sa.make_url(url).database)) if url.startswith("sqlite") else SqlStore(url)


@pytest.fixture
def stores(url):
    """Opens stores on the test's database (each its own engine, as separate servers have); disposes them."""
    opened = []

    def open_store() -> SqlStore:
        opened.append(open_url(url))
        return opened[-1]

    yield open_store
    for s in opened:
        s.dispose()


@pytest.fixture
def store(stores):
    return stores()


def queue(store, owner="alice", name="p"):
    p = store.create_profile(owner, name)
    job = store.create_enrolment_job(owner, p.id, uuid.uuid4().hex, "jobs/x/input.npz")
    assert job is not None
    return p, job


# ---------------------------------------------------------------- the contract
def test_profiles_crud_and_owner_isolation(store):
    a = store.create_profile("alice", "Ada")
    b = store.create_profile("alice", "Bea")
    store.create_profile("bob", "Cy")
    assert store.get_profile("alice", a.id) == a
    assert (a.status, a.version, a.version_key, a.gain) == ("generic", 0, None, None)
    assert store.get_profile("bob", a.id) is None  # another owner's profile: not there
    assert [p.id for p in store.list_profiles("alice")] == [a.id, b.id]  # in creation order
    assert [p.name for p in store.list_profiles("bob")] == ["Cy"]
    assert store.delete_profile("bob", a.id) is None
    assert store.delete_profile("alice", a.id) == a
    assert store.get_profile("alice", a.id) is None and store.delete_profile("alice", a.id) is None
    assert [p.id for p in store.list_profiles("alice")] == [b.id]


def test_one_active_job_per_profile(store):
    p, job = queue(store)
    assert (job.status, job.stage, job.progress, job.kind, job.owner) == ("queued", "queued", 0.0, "enrolment", "alice")
    assert store.get_profile("alice", p.id).status == "enrolling"
    assert store.active_job_for_profile(p.id) == job
    # a second one while it is queued, then running: refused (the API answers 409), nothing stored
    assert store.create_enrolment_job("alice", p.id, "second", "k") is None
    assert store.claim_next_job().id == job.id
    assert store.create_enrolment_job("alice", p.id, "second", "k") is None
    assert store.get_job("second") is None and store.job_counts()["running"] == 1
    # another owner's profile, or none: refused too
    assert store.create_enrolment_job("bob", p.id, "third", "k") is None
    assert store.create_enrolment_job("alice", "no-such-profile", "third", "k") is None
    # once it has ended, the profile can be enrolled again
    assert store.fail_job(job.id, "enrolment failed: test")
    assert store.active_job_for_profile(p.id) is None
    again = store.create_enrolment_job("alice", p.id, "again", "k")
    assert again is not None and again.status == "queued"


def test_job_claim_progress_and_completion(store):
    p1, j1 = queue(store, name="one")
    p2, j2 = queue(store, name="two")
    assert store.get_job(j1.id, owner="bob") is None and store.get_job(j1.id, owner="alice") == j1
    claimed = store.claim_next_job()
    assert claimed.id == j1.id and (claimed.status, claimed.stage) == ("running", "starting")  # the oldest first
    assert store.running_job_ids() == [j1.id]
    assert store.update_job_progress(j1.id, "adapting", 0.5)
    assert store.update_job_progress(j1.id, "adapting", 0.2)  # progress never goes back
    assert store.get_job(j1.id).progress == 0.5 and store.get_job(j1.id).stage == "adapting"
    assert store.update_job_progress(j1.id, "exporting", 7)  # clamped to 1
    assert store.get_job(j1.id).progress == 1.0
    assert not store.update_job_progress(j2.id, "adapting", 0.1)  # not running: the worker must stop
    gain = {"held_out_l2": 0.25}
    assert store.complete_enrolment(j1.id, "profiles/p1/versions/j1", result={"gain": gain, "n_clips": 1}) == 1
    assert store.complete_enrolment(j1.id, "profiles/p1/versions/again") is None  # not running any more
    p = store.get_profile("alice", p1.id)
    assert (p.status, p.version, p.version_key) == ("ready", 1, "profiles/p1/versions/j1")
    assert p.gain == '{"held_out_l2": 0.25}'
    done = store.get_job(j1.id)
    assert (done.status, done.stage, done.progress, done.error) == ("succeeded", "done", 1.0, None)
    assert done.result == '{"gain": {"held_out_l2": 0.25}, "n_clips": 1}'
    assert store.latest_jobs([p1.id, p2.id, "none"]) == {p1.id: done, p2.id: store.get_job(j2.id)}
    assert store.latest_jobs([]) == {}
    assert store.job_counts() == {"queued": 1, "running": 0, "succeeded": 1, "failed": 0}
    # a second version: the number goes up
    j3 = store.create_enrolment_job("alice", p1.id, "j3", "k")
    assert store.claim_next_job().id == j2.id and store.claim_next_job().id == j3.id
    assert store.claim_next_job() is None
    assert store.complete_enrolment(j3.id, "profiles/p1/versions/j3") == 2


def test_failures_keep_a_ready_profile_serving(store):
    fresh, j1 = queue(store, name="fresh")
    served, j2 = queue(store, name="served")
    store.claim_next_job()
    store.claim_next_job()
    store.complete_enrolment(j2.id, "profiles/served/v1")
    j3 = store.create_enrolment_job("alice", served.id, "j3", "k")
    store.claim_next_job()
    _, queued_job = queue(store, name="queued")
    # a restart fails the running jobs (not the queued one); a profile with a version stays ready
    assert sorted(store.fail_running_jobs("interrupted")) == sorted([j1.id, j3.id])
    assert store.get_job(j1.id).error == "interrupted" and store.get_job(j1.id).stage == "failed"
    assert store.get_profile("alice", fresh.id).status == "failed"
    assert (store.get_profile("alice", served.id).status, store.get_profile("alice", served.id).version) == ("ready", 1)
    assert store.get_job(queued_job.id).status == "queued"
    assert store.fail_running_jobs("interrupted") == []
    assert not store.fail_job(j1.id, "again")  # already ended
    assert store.fail_job(queued_job.id, "could not start")  # a queued job can fail too


def test_deleting_a_profile_fails_its_active_job(store):
    p, job = queue(store)
    store.claim_next_job()
    assert store.delete_profile("alice", p.id).id == p.id
    j = store.get_job(job.id)
    assert (j.status, j.error) == ("failed", "profile deleted")
    assert not store.update_job_progress(job.id, "adapting", 0.5)
    assert store.complete_enrolment(job.id, "profiles/p/v1") is None


def test_rename_owner(store):
    p, _ = queue(store, owner="old")
    store.create_animation(AnimationRecord("a1", "old", p.id, 0, "npz", 3, 30, 0.1, "k", now_iso()))
    store.create_profile("other", "x")
    assert store.rename_owner("old", "new") == 3  # a profile, a job, an animation
    assert store.get_profile("old", p.id) is None and store.get_profile("new", p.id).owner == "new"
    assert store.get_animation("new", "a1") is not None
    assert store.rename_owner("old", "new") == 0
    assert [x.name for x in store.list_profiles("other")] == ["x"]


def test_animations(store):
    rec = AnimationRecord(
        "a1",
        "alice",
        None,
        0,
        "glb",
        31,
        30,
        1.0333333333333334,
        "animations/a1",
        now_iso(),
        info='{"transcript": "hi"}',
    )
    assert store.create_animation(rec) == rec
    assert store.get_animation("alice", "a1") == rec  # floats keep double precision (not PG's REAL)
    assert store.get_animation("bob", "a1") is None and store.delete_animation("bob", "a1") is None
    with pytest.raises((sqlite3.IntegrityError, psycopg.IntegrityError)):  # the same id twice: the driver's error
        store.create_animation(rec)
    assert store.delete_animation("alice", "a1") == rec
    assert store.get_animation("alice", "a1") is None


def test_driver_errors_reach_callers_unwrapped(url, store):
    """problems.storage_failure recognises sqlite3's errors (a read-only or full disk -> 503): the store must not
    hand out SQLAlchemy's wrappers instead."""
    store.create_animation(AnimationRecord("a1", "alice", None, 0, "glb", 1, 30, 0.1, "k", now_iso()))
    with pytest.raises(Exception) as e:
        store.create_animation(AnimationRecord("a1", "alice", None, 0, "glb", 1, 30, 0.1, "k", now_iso()))
    assert isinstance(e.value, sqlite3.IntegrityError if url.startswith("sqlite") else psycopg.IntegrityError)


# ---------------------------------------------------------------- concurrency
def test_concurrent_claims_never_hand_out_a_job_twice(stores):
    """Four claimers, each with its own connections (as four servers sharing the database), race for 40 jobs."""
    first = stores()
    jobs = {queue(first, name=f"p{i}")[1].id for i in range(40)}
    claimers = [stores() for _ in range(4)]
    start = threading.Barrier(len(claimers))

    def claim_all(s: SqlStore) -> list[str]:
        start.wait()
        got = []
        while (j := s.claim_next_job()) is not None:
            got.append(j.id)
        return got

    with ThreadPoolExecutor(len(claimers)) as pool:
        results = list(pool.map(claim_all, claimers))
    claimed = [j for r in results for j in r]
    assert sorted(claimed) == sorted(jobs)  # every job once, none twice
    assert first.job_counts()["running"] == 40


def test_a_claim_skips_a_job_another_server_is_claiming(pg_database):
    """FOR UPDATE SKIP LOCKED: a claimer takes the next job instead of waiting for a row another one holds."""
    url = new_pg_schema(pg_database)
    store = SqlStore(url)
    try:
        _, oldest = queue(store, name="a")
        _, second = queue(store, name="b")
        with store.engine.connect() as other, other.begin(), ThreadPoolExecutor(1) as pool:
            other.exec_driver_sql("SELECT id FROM jobs WHERE id = %(id)s FOR UPDATE", {"id": oldest.id})
            claim = pool.submit(store.claim_next_job)
            try:
                assert claim.result(timeout=5).id == second.id  # a claim that waited would time out here
            finally:
                other.rollback()  # let a waiting claim finish either way
        assert store.claim_next_job().id == oldest.id  # free again once the other one let go
    finally:
        store.dispose()


# ---------------------------------------------------------------- migrations
def alembic_versions(store: SqlStore) -> list[str]:
    with store.engine.connect() as c:
        return [r[0] for r in c.exec_driver_sql("SELECT version_num FROM alembic_version")]


def schema_differences(store: SqlStore) -> list:
    """What Alembic's autogenerate finds between the database and the store's tables (nothing, when migrated)."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with store.engine.connect() as c:
        return compare_metadata(MigrationContext.configure(c, opts={"compare_type": True}), metadata)


def test_a_fresh_database_is_migrated_to_head(url, stores):
    s = stores()
    assert alembic_versions(s) == [HEAD]
    assert schema_differences(s) == []
    with s.engine.connect() as c:
        indexes = {i["name"]: i for i in sa.inspect(c).get_indexes("jobs")}
    assert indexes["jobs_one_active_per_profile"]["unique"]
    stores()  # opening it again changes nothing
    assert alembic_versions(s) == [HEAD]


def test_servers_starting_together_migrate_once(url):
    with ThreadPoolExecutor(4) as pool:
        opened = list(pool.map(lambda _: SqlStore(url), range(4)))
    try:
        assert alembic_versions(opened[0]) == [HEAD] and schema_differences(opened[0]) == []
    finally:
        for s in opened:
            s.dispose()


# The tables as the releases before migrations made them: service/storage.py's _SCHEMA at commit 3301f0f (the last
# release without Alembic), and the oldest shape, before _ADDED_COLUMNS (animations.info, jobs.result, profiles.gain).
OLD_SCHEMA_3301F0F = """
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
OLD_ADDED_COLUMNS = [("animations", "info", "TEXT"), ("jobs", "result", "TEXT"), ("profiles", "gain", "TEXT")]
OLDEST_SCHEMA = OLD_SCHEMA_3301F0F.replace(", info TEXT)", ")")


def old_database(path: Path, schema: str, added_columns: bool) -> None:
    """A database as the old SQLiteStore left it (WAL, its tables), with a profile, an active job, an animation."""
    with sqlite3.connect(path) as c:
        c.execute("PRAGMA journal_mode=WAL")
        c.executescript(schema)
        for table, column, decl in OLD_ADDED_COLUMNS if added_columns else []:
            if column not in {r[1] for r in c.execute(f"PRAGMA table_info({table})")}:
                c.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")
        c.execute(
            "INSERT INTO profiles (id, owner, name, status, version, version_key, created_at, updated_at) "
            "VALUES ('p1', 'alice', 'Ada', 'enrolling', 1, 'profiles/p1/versions/j0', 't0', 't0')"
        )
        c.execute(
            "INSERT INTO jobs (id, owner, profile_id, kind, status, progress, stage, error, input_key, "
            "created_at, updated_at) VALUES ('j1', 'alice', 'p1', 'enrolment', 'queued', 0, 'queued', NULL, "
            "'jobs/j1/input.npz', 't1', 't1')"
        )
        c.execute(
            "INSERT INTO animations (id, owner, profile_id, profile_version, format, frames, fps, duration_s, "
            "blob_key, created_at) VALUES ('a1', 'alice', 'p1', 1, 'glb', 30, 30, 1.0, 'animations/a1', 't2')"
        )


@pytest.mark.parametrize(
    "schema, added_columns",
    [(OLD_SCHEMA_3301F0F, True), (OLDEST_SCHEMA, False)],
    ids=["release-3301f0f", "before-added-columns"],
)
def test_an_old_sqlite_database_upgrades_in_place(tmp_path, schema, added_columns):
    db = tmp_path / "imitator.sqlite3"
    old_database(db, schema, added_columns)
    store = SQLiteStore(db)
    assert alembic_versions(store) == [HEAD]
    with sqlite3.connect(db) as c:
        for table, column, _ in OLD_ADDED_COLUMNS:
            assert column in {r[1] for r in c.execute(f"PRAGMA table_info({table})")}, (table, column)
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    # the rows are all there, and work on as before
    p = store.get_profile("alice", "p1")
    assert (p.name, p.status, p.version, p.gain) == ("Ada", "enrolling", 1, None)
    assert store.get_animation("alice", "a1").info is None
    assert store.create_enrolment_job("alice", "p1", "j2", "k") is None  # j1 is still the active one
    assert store.claim_next_job().id == "j1"
    assert store.complete_enrolment("j1", "profiles/p1/versions/j1", result={"gain": {"g": 1}}) == 2
    assert store.get_profile("alice", "p1").gain == '{"g": 1}'
    # only the declarations the old DDL wrote differently remain (a TEXT PRIMARY KEY SQLite lets be NULL)
    assert all(d[0][0] == "modify_nullable" and d[0][3] == "id" for d in schema_differences(store)), schema_differences(
        store
    )
    store.dispose()
    assert alembic_versions(SQLiteStore(db)) == [HEAD]  # and opening it again is a no-op


def test_a_database_with_only_some_of_the_tables_gets_the_rest(tmp_path):
    """Only some of the tables (an old database made by hand or by a test): the missing ones are created."""
    db = tmp_path / "partial.sqlite3"
    with sqlite3.connect(db) as c:
        c.execute(
            "CREATE TABLE profiles (id TEXT PRIMARY KEY, owner TEXT NOT NULL, name TEXT NOT NULL, status TEXT "
            "NOT NULL, version INTEGER NOT NULL DEFAULT 0, version_key TEXT, created_at TEXT NOT NULL, "
            "updated_at TEXT NOT NULL)"
        )
    store = SQLiteStore(db)
    p, job = queue(store)
    assert store.claim_next_job().id == job.id and store.get_profile("alice", p.id).gain is None


# ---------------------------------------------------------------- the server on PostgreSQL
@pytest.mark.slow
def test_an_enrolment_through_the_server_with_postgresql(tmp_path, pg_database):
    """The API server and its enrolment worker process both on the PostgreSQL database; nothing in SQLite."""
    url = new_pg_schema(pg_database)
    s = settings_for(
        tmp_path, EXPORT, workers=1, database_url=url, test_enrolment_pipeline="support.service:copy_generic_pipeline"
    )
    files = {
        "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),  # the shipped model's topology
        "audio": ("a.wav", wav_bytes(speech_like(4.0))),
    }
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:
        pid = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth()).json()["id"]
        r = c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth())
        assert r.status_code == 202, r.text
        job_id = r.json()["job_id"]
        assert c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth()).status_code == 409
        deadline = time.time() + 120
        while (j := c.get(f"/v1/jobs/{job_id}", headers=auth()).json())["status"] not in ("succeeded", "failed"):
            assert time.time() < deadline, j
            time.sleep(0.2)
        assert j["status"] == "succeeded", (j, [p.read_text()[-3000:] for p in (Path(s.data_dir) / "logs").glob("*")])
    with running_server(s) as base, httpx.Client(base_url=base, timeout=60) as c:  # a restart reads it back
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert (p["status"], p["version"]) == ("ready", 1), p
    store = SqlStore(url)
    try:
        assert store.get_job(job_id).status == "succeeded"
    finally:
        store.dispose()
    assert not s.db_path.exists()  # the server never fell back to SQLite
