"""Stateless API replicas and the fleet test of issue 17, on the real parts: PostgreSQL (127.0.0.1:5432), RabbitMQ
(127.0.0.1:5672; restarted once with rabbitmqctl, and started again in a finally), real uvicorn servers and
`imitator worker` processes killed with SIGKILL. Nothing is mocked; the tests fail, never skip, when a server is
down.

* a replica's motion-decoder cache keys on the profile version the shared database serves: a version published
  through another replica is used by this one's next animation;
* an animation made on one replica downloads from the other (shared data directory and database);
* /readyz reports the database and the broker; a database outage during requests is a 503 problem, not a 500;
* the fleet run: 2 replicas, 2 workers, animations and enrolments alternating across the replicas, a worker and a
  replica killed and the broker restarted (benchmarks/fleet_load.py; benchmarks/fleet.py runs the issue's full
  200 animations and 16 enrolments, this test fewer to fit the CI budget, with every fault)."""

from __future__ import annotations

import io
import json
import shutil
import uuid
from pathlib import Path

import httpx
import numpy as np
import psycopg
import pytest
from test_queue import EXPORT, Workers, fleet_settings, pg_url, queue_name, wait_job  # noqa: F401  (fixtures)
from test_sql_store import pg_database  # noqa: F401  (the module's PostgreSQL database)

from benchmarks.fleet_load import FaultRun, verify
from harness.fleet import PG_ADMIN, Fleet, amqp_queue, rabbitmq_start_app, wait_broker
from harness.fleet import pg_database as fresh_database
from support.service import auth, clip_npz, running_server, speech_like, wav_bytes


# ---------------------------------------------------------------- test pipelines (run in the worker's child)
def offset_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Publishes the generic decoder with its bias moved by the offset in RUN_DIR/offset.txt (written by the test
    before each enrolment): each version animates measurably differently."""
    offset = float((Path(run_dir) / "offset.txt").read_text())
    shutil.copy(Path(model_dir) / "motion_decoder.onnx", Path(out_dir) / "motion_decoder.onnx")
    with np.load(Path(model_dir) / "basis.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["bias"] = (arrays["bias"] + np.float32(offset)).astype(np.float32)
    np.savez(Path(out_dir) / "basis.npz", **arrays)
    progress("exporting", 0.9)


# ---------------------------------------------------------------- the decoder cache (runtime)
def test_the_decoder_cache_keys_on_the_served_version(tmp_path):
    """Same directory and same file stats, another version number from the database: reloaded. A new version of a
    profile replaces the old one's slot instead of filling the cache beside it."""
    from imitator.runtime.animator import Animator, VersionedProfile

    a = Animator(EXPORT, threads=1, profile_cache_size=4)
    d = tmp_path / "v"
    d.mkdir()
    for f in ("motion_decoder.onnx", "basis.npz"):
        shutil.copy2(EXPORT / f, d / f)
    v1 = a.motion_for(VersionedProfile(d, "P", 1))
    assert a.motion_for(VersionedProfile(d, "P", 1)) is v1  # cached
    v2 = a.motion_for(VersionedProfile(d, "P", 2))  # another host swapped the version
    assert v2 is not v1
    assert a.cached_profiles() == {"profile:P": (str(d.resolve()), 2)}  # one slot per profile
    d3 = tmp_path / "v3"
    shutil.copytree(d, d3)
    assert a.motion_for(VersionedProfile(d3, "P", 3)) is not v2
    assert a.cached_profiles() == {"profile:P": (str(d3.resolve()), 3)}
    a.evict_profile(d3)
    assert a.cached_profiles() == {}
    plain = a.motion_for(d)  # a plain directory still works
    assert a.motion_for(d) is plain


# ---------------------------------------------------------------- two replicas, one database (in-process servers)
def _npz_base(c: httpx.Client, aid: str) -> np.ndarray:
    """The animation's base mesh (template + the decoder's bias, from the basis.npz of the version that ran it)."""
    r = c.get(f"/v1/animations/{aid}.npz", headers=auth())
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as z:
        return z["base"]


@pytest.mark.slow
def test_replicas_see_each_others_versions_and_animations(tmp_path, pg_url, queue_name):  # noqa: F811
    s = fleet_settings(tmp_path, pg_url, queue_name, test_enrolment_pipeline="test_fleet:offset_pipeline")
    run_dir = Path(s.run_dir)
    workers = Workers(s, tmp_path)
    audio = wav_bytes(speech_like(1.0, seed=3))
    try:
        workers.start()
        with (
            running_server(s) as url_a,
            running_server(s) as url_b,
            httpx.Client(base_url=url_a, timeout=60) as a,
            httpx.Client(base_url=url_b, timeout=60) as b,
        ):
            pid = a.post("/v1/profiles", json={"name": "Ada"}, headers=auth()).json()["id"]

            def enrol_through(c: httpx.Client, offset: float) -> dict:
                (run_dir / "offset.txt").write_text(str(offset))
                files = {
                    "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),
                    "audio": ("a.wav", wav_bytes(speech_like(4.0))),
                }
                r = c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth())
                assert r.status_code == 202, r.text
                return wait_job(c, r.json()["job_id"], logs=workers.logs)

            def animate_on(c: httpx.Client) -> dict:
                r = c.post(
                    "/v1/animations",
                    files={"audio": ("a.wav", audio)},
                    data={"profile_id": pid, "format": "npz"},
                    headers=auth(),
                )
                assert r.status_code == 201, r.text
                return r.json()

            generic = _npz_base(a, animate_on(a)["id"])
            assert enrol_through(a, 0.01)["status"] == "succeeded"
            first = animate_on(a)  # replica A loads v1 into its cache
            assert first["profile_version"] == 1
            v1 = _npz_base(a, first["id"])
            assert np.allclose(v1 - generic, 0.01, atol=1e-6)  # v1's bias, not the generic style
            # v2 published through replica B (a worker elsewhere swaps it in the shared database)
            assert enrol_through(b, 0.03)["status"] == "succeeded"
            second = animate_on(a)  # A's very next animation: v2, not its cached v1
            assert second["profile_version"] == 2
            v2 = _npz_base(a, second["id"])
            assert np.allclose(v2 - generic, 0.03, atol=1e-6)  # v2's, though A had v1 cached
            # an animation made on one replica downloads from the other, byte for byte, and its metadata too
            for made_on, other in ((a, b), (b, a)):
                aid = animate_on(made_on)["id"]
                assert other.get(f"/v1/animations/{aid}", headers=auth()).json()["profile_version"] == 2
                assert (
                    other.get(f"/v1/animations/{aid}.npz", headers=auth()).content
                    == made_on.get(f"/v1/animations/{aid}.npz", headers=auth()).content
                )
            # deleted through A: B answers 404 for it (it reads the database, not a cache)
            assert a.delete(f"/v1/profiles/{pid}", headers=auth()).status_code == 204
            r = b.post("/v1/animations", files={"audio": ("a.wav", audio)}, data={"profile_id": pid}, headers=auth())
            assert r.status_code == 404 and r.json()["type"].endswith("unknown-profile"), r.text
    finally:
        workers.stop()


# ---------------------------------------------------------------- readiness and database outages
def test_readyz_reports_the_database_and_the_broker(tmp_path, pg_url, queue_name):  # noqa: F811
    ok = fleet_settings(tmp_path / "ok", pg_url, queue_name)
    with running_server(ok) as url:
        r = httpx.get(f"{url}/readyz")
        assert r.status_code == 200, r.text
        assert (r.json()["database_reachable"], r.json()["broker_reachable"]) == (True, True)
    # a broker nobody listens on: the replica starts (jobs would wait in the database) but is not ready
    down = fleet_settings(tmp_path / "down", pg_url, queue_name, queue_url="amqp://guest:guest@127.0.0.1:1/%2F")
    with running_server(down) as url:
        r = httpx.get(f"{url}/readyz", timeout=30)
        body = r.json()
        assert r.status_code == 503 and body["status"] == "not ready", body
        assert body["broker_reachable"] is False and body["database_reachable"] is True
        assert "broker unreachable" in body["detail"], body


@pytest.fixture
def own_database():
    """A database of this test's own, whose connections the test can refuse and cut (a database outage)."""
    with fresh_database(PG_ADMIN) as url:
        yield url


def _database_outage(url: str, on: bool) -> None:
    name = url.rsplit("/", 1)[1]
    with psycopg.connect(PG_ADMIN, autocommit=True) as c:
        c.execute(f"ALTER DATABASE {name} ALLOW_CONNECTIONS {'false' if on else 'true'}")
        if on:  # and cut the pooled connections the server holds
            c.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))


def test_a_database_outage_is_a_503_problem_and_not_ready(tmp_path, own_database, queue_name):  # noqa: F811
    s = fleet_settings(tmp_path, own_database, queue_name)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=60) as c:
        assert c.post("/v1/profiles", json={"name": "x"}, headers=auth()).status_code == 201
        _database_outage(own_database, True)
        try:
            for method, path, kw in (
                ("GET", "/v1/profiles", {}),
                ("POST", "/v1/profiles", {"json": {"name": "y"}}),
                ("GET", f"/v1/jobs/{uuid.uuid4().hex}", {}),
            ):
                r = c.request(method, path, headers=auth(), **kw)
                assert r.status_code == 503, (path, r.status_code, r.text)
                assert r.headers["content-type"].startswith("application/problem+json")
                assert r.json()["type"].endswith("database-unavailable") and r.headers.get("Retry-After"), r.text
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["database_reachable"] is False, r.text
            assert "database unreachable" in r.json()["detail"]
        finally:
            _database_outage(own_database, False)
        # back: the pool replaces its dead connections (pre-ping) and the replica serves again
        assert c.get("/v1/profiles", headers=auth()).status_code == 200
        assert c.get("/readyz").status_code == 200


# ---------------------------------------------------------------- the fleet test
@pytest.mark.slow
def test_the_fleet_survives_a_killed_worker_a_killed_replica_and_a_broker_restart(tmp_path):
    """2 replicas (`imitator serve`) and 2 workers (`imitator worker`) on one database, queue and data directory;
    40 animations and 6 enrolments alternating across the replicas; meanwhile a worker is SIGKILLed mid-job, a
    replica is SIGKILLed (and restarted on its port), and RabbitMQ is stopped and started. The counts and recovery
    times go to the log (and, for the full-size run, to benchmarks/results/fleet.md)."""
    try:
        wait_broker(timeout_s=10)
    except Exception as e:
        pytest.fail(f"RabbitMQ is not reachable on 127.0.0.1:5672: {e}", pytrace=False)
    with fresh_database(PG_ADMIN) as db, amqp_queue() as q:
        fleet = Fleet(tmp_path, db, q, lease_s=2.0, work_s=1.5)
        try:
            for _ in range(2):
                fleet.start_api()
            for _ in range(2):
                fleet.start_worker()
            run = FaultRun(fleet, animations=40, enrolments=6, profiles=3, concurrency=2)
            summary = run.run()
            result = verify(run)
        except BaseException:
            print(fleet.logs())
            raise
        finally:
            try:
                wait_broker(timeout_s=5)
            except Exception:  # the run stopped between stop_app and start_app
                rabbitmq_start_app()
                wait_broker(timeout_s=60)
            fleet.stop()
    report = {"run": summary, **result}
    print(json.dumps(report, indent=1))
    (tmp_path / "fleet-test.json").write_text(json.dumps(report, indent=1))
    assert all(result["checks"].values()), json.dumps(report, indent=1)
    ev = summary["events"]
    assert ev["worker_kill"]["job_status"] == "succeeded"  # taken over by the other worker, one version
    assert result["enrolments"]["retried_after_a_lost_worker"] >= 1
    assert ev["replica_kill"]["restarted_ready_after_kill_s"] > 0
    outage = ev["broker_restart"]["readyz_during_outage"]
    assert all(r["status"] == 503 and r["broker_reachable"] is False for r in outage), outage
    assert ev["broker_restart"]["enrolments_submitted_during_outage"] >= 1, ev
    assert result["enrolments"]["status_counts"] == {"succeeded": 6}, result
