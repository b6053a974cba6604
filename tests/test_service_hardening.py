"""Failures found by probing the service (issue 17's list), each reproduced against a real server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from support.service import KEY_A, auth, make_fake_model_dir, running_server, settings_for, speech_like, wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"


def test_keys_are_compared_exactly(tmp_path):
    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=10) as c:
        assert c.get("/v1/profiles", headers=auth()).status_code == 200
        assert (
            c.get("/v1/profiles", headers={"Authorization": f"bearer {KEY_A}"}).status_code == 200
        )  # scheme: any case
        for header in (
            f"Bearer  {KEY_A}",  # two spaces
            f"Bearer {KEY_A}".encode() + b"\xc2\xa0",  # a trailing non-breaking space
            f"Bearer {KEY_A}x",
            f"Bearer {KEY_A[:-1]}",
            f"Basic {KEY_A}",
            "Bearer",
        ):
            r = c.get("/v1/profiles", headers={"Authorization": header})
            assert r.status_code == 401, (header, r.status_code)
            assert r.json()["type"] == "urn:imitator:problem:unauthorized"


# The liveness test's 48 clients and its probe each run in a process of their own, as real clients do. With them
# in the test's process (which hosts the server's threads too), they fought the server for one GIL and the probe
# measured that: 1.0-2.5 s for its first request, while the server answered curl in under 0.1 s at that moment.
_CLIENTS = """
import json, sys, threading, httpx
url, key, path, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
audio = open(path, "rb").read()
statuses = []
def post():
    try:
        r = httpx.post(url + "/v1/animations", files={"audio": ("a.wav", audio)}, data={"format": "npz"},
                       headers={"Authorization": "Bearer " + key}, timeout=300)
        statuses.append(r.status_code)
    except httpx.HTTPError as e:
        statuses.append(repr(e))
threads = [threading.Thread(target=post) for _ in range(n)]
for t in threads:
    t.start()
print("started", flush=True)
for t in threads:
    t.join()
print(json.dumps(statuses), flush=True)
"""
_PROBE = """
import http.client, json, sys, time, urllib.parse
u = urllib.parse.urlsplit(sys.argv[1])
def get(path):
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    c.request("GET", path)
    r = c.getresponse()
    body = r.read().decode()
    c.close()
    return r.status, body
out = {"waits": [], "statuses": []}
for _ in range(3):
    t0 = time.perf_counter()
    status, _ = get("/healthz")
    out["waits"].append(time.perf_counter() - t0)
    out["statuses"] += [status, get("/readyz")[0]]
    time.sleep(0.2)
metrics = get("/metrics")[1]
out["done"] = sum(float(line.rsplit(" ", 1)[1]) for line in metrics.splitlines()
                  if line.startswith("imitator_animations_total"))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_liveness_does_not_wait_behind_busy_animations(tmp_path):
    """48 animations queue for one inference slot (they hold every worker thread); /healthz still answers."""
    s = settings_for(tmp_path, EXPORT, workers=0, max_concurrent_animations=1)
    (tmp_path / "a.wav").write_bytes(wav_bytes(speech_like(10.0)))
    with running_server(s) as url:
        clients = subprocess.Popen(
            [sys.executable, "-c", _CLIENTS, url, KEY_A, str(tmp_path / "a.wav"), "48"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert clients.stdout.readline().strip() == "started"
            time.sleep(2.0)
            probe = json.loads(
                subprocess.run(
                    [sys.executable, "-c", _PROBE, url], capture_output=True, text=True, timeout=120, check=True
                ).stdout
            )
            out, _ = clients.communicate(timeout=300)
        finally:
            clients.kill()
    statuses = json.loads(out.strip().splitlines()[-1])
    assert probe["statuses"] == [200] * 6, probe
    assert 48 - probe["done"] > 8, probe  # the probe really ran while the animations were queued
    assert max(probe["waits"]) < 1.0, probe
    assert statuses.count(201) + statuses.count(503) == 48, statuses


def test_profile_deleted_mid_animation_is_a_404_not_a_500(tmp_path):
    from imitator.service.engine import Engine
    from imitator.service.problems import ProblemError

    engine = Engine(EXPORT)
    engine.load()
    assert engine.ready, engine.error
    with pytest.raises(ProblemError) as e:
        engine.animate(speech_like(1.0), tmp_path / "deleted-version")
    assert e.value.status == 404 and e.value.slug == "unknown-profile"
    # the slot was given back: the next animation runs
    anim, _ = engine.animate(speech_like(1.0), None)
    assert anim.vertices.shape[0] == 30


def test_unauthenticated_upload_is_refused_before_its_body(tmp_path):
    """Headers announcing a 245 MB upload and no key: 401 at once, without waiting for (or reading) a byte."""
    import socket
    from urllib.parse import urlparse

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0, max_audio_mb=300)
    with running_server(s) as url:
        u = urlparse(url)
        for auth_line in ("", "Authorization: Bearer wrong-key\r\n"):
            with socket.create_connection((u.hostname, u.port), timeout=10) as sock:
                sock.sendall(
                    (
                        f"POST /v1/animations HTTP/1.1\r\nHost: x\r\n{auth_line}Content-Length: {245 << 20}\r\n"
                        "Content-Type: multipart/form-data; boundary=b\r\n\r\n"
                    ).encode()
                )
                sock.sendall(b"--b\r\n" + b"\0" * 65536)  # the first bit of the body, then nothing
                t0 = time.perf_counter()
                head = sock.recv(65536).decode("latin-1")
                assert time.perf_counter() - t0 < 5
            assert head.startswith("HTTP/1.1 401"), head[:200]
            assert "www-authenticate: bearer" in head.lower()
        # a whole (small) upload with a wrong key: the same problem document
        r = httpx.post(
            url + "/v1/animations",
            files={"audio": ("a.wav", wav_bytes(speech_like(1.0)))},
            headers={"Authorization": "Bearer nope"},
            timeout=10,
        )
        assert r.status_code == 401 and r.json()["type"] == "urn:imitator:problem:unauthorized"


def _raw(url):
    import socket
    from urllib.parse import urlparse

    u = urlparse(url)
    return socket.create_connection((u.hostname, u.port), timeout=15)


@pytest.mark.slow
def test_slow_loris_bodies_and_headers_are_cut_off(tmp_path):
    s = settings_for(
        tmp_path,
        make_fake_model_dir(tmp_path),
        workers=0,
        body_read_timeout_s=1.0,
        body_total_timeout_s=2.5,
        header_timeout_s=1.5,
    )
    with running_server(s) as url:
        # a body that trickles in just inside the idle timeout: cut off by the total deadline
        with _raw(url) as sock:
            sock.sendall(
                (
                    f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
                    "Content-Length: 100000\r\nContent-Type: multipart/form-data; boundary=b\r\n\r\n"
                    '--b\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n\r\n'
                ).encode()
            )
            t0 = time.perf_counter()
            head = b""
            sock.settimeout(0.4)
            while time.perf_counter() - t0 < 10 and not head:
                try:
                    sock.sendall(b"x")
                    head = sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    break
            took = time.perf_counter() - t0
            sock.settimeout(2.0)
            while head and b"in all" not in head:  # the body can come in a later segment than the head
                try:
                    more = sock.recv(65536)
                except OSError:
                    break
                if not more:
                    break
                head += more
        assert head.startswith(b"HTTP/1.1 408"), head[:300]
        assert b"in all" in head and 2.0 < took < 6.0, (took, head[-300:])
        # headers sent a byte at a time: the connection is closed after header_timeout_s
        with _raw(url) as sock:
            t0 = time.perf_counter()
            closed = False
            for ch in "GET /healthz HTTP/1.1\r\nHost: localhost\r\nX-Slow: " + "a" * 200:
                try:
                    sock.sendall(ch.encode())
                    sock.settimeout(0.3)
                    if sock.recv(1024) == b"":
                        closed = True
                        break
                except TimeoutError:
                    continue
                except OSError:
                    closed = True
                    break
            took = time.perf_counter() - t0
        assert closed and 1.2 < took < 5.0, (closed, took)
        # a normal keep-alive client is not affected: requests on one connection spaced under the deadline
        with httpx.Client(base_url=url, timeout=10) as c:
            for _ in range(3):
                assert c.get("/healthz").status_code == 200
                time.sleep(1.0)
        # nor is a WebSocket that stays open longer than the header deadline
        from websockets.sync.client import connect

        with connect(url.replace("http://", "ws://") + "/v1/stream", additional_headers=auth()) as ws:
            time.sleep(2.0)
            ws.send('{"type": "start"}')
            msg = ws.recv(timeout=10)
        assert '"type": "error"' in msg and "model-not-loaded" in msg  # the fake model: a clean error, not a cut


@pytest.mark.slow
def test_a_second_server_on_the_same_data_dir_refuses_to_start(tmp_path):
    import os
    import subprocess
    import sys

    from benchmarks.service import free_port

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    env = dict(
        os.environ,
        IMITATOR_DATA_DIR=str(s.data_dir),
        IMITATOR_MODEL_DIR=str(s.model_dir),
        IMITATOR_API_KEYS=KEY_A,
        IMITATOR_PORT=str(free_port()),
        IMITATOR_LOG_LEVEL="warning",
    )
    with running_server(s) as url:
        r = subprocess.run(
            [sys.executable, "-m", "imitator", "serve"],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=str(ROOT),
        )
        assert r.returncode != 0
        assert "in use by another Imitator server" in r.stdout + r.stderr, (r.stdout + r.stderr)[-2000:]
        assert f"pid {os.getpid()}" in r.stdout + r.stderr  # it names the holder
        assert (
            httpx.get(url + "/v1/profiles", headers=auth(), timeout=10).status_code == 200
        )  # the first one is unharmed
    with running_server(s) as url:  # released on stop: a restart works
        assert httpx.get(url + "/healthz", timeout=10).status_code == 200


def test_owner_ids_are_keyed_and_old_databases_upgrade_in_place(tmp_path):
    import hashlib
    import hmac
    import sqlite3

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    with running_server(s) as url:
        pid = httpx.post(url + "/v1/profiles", json={"name": "a"}, headers=auth(), timeout=10).json()["id"]
    secret_file = s.data_dir / "owner_secret"
    assert secret_file.stat().st_mode & 0o777 == 0o600
    secret = secret_file.read_text().strip().encode()
    db = sqlite3.connect(s.db_path)
    (owner,) = db.execute("SELECT owner FROM profiles WHERE id=?", (pid,)).fetchone()
    unsalted = hashlib.sha256(KEY_A.encode()).hexdigest()
    assert owner != unsalted and owner == hmac.new(secret, KEY_A.encode(), hashlib.sha256).hexdigest()
    # a database written before keyed ids (unsalted SHA-256 owners) keeps working after the upgrade
    db.execute("UPDATE profiles SET owner=?", (unsalted,))
    db.commit()
    with running_server(s) as url:
        got = httpx.get(url + f"/v1/profiles/{pid}", headers=auth(), timeout=10)
        assert got.status_code == 200, got.text
    assert db.execute("SELECT owner FROM profiles WHERE id=?", (pid,)).fetchone()[0] == owner
    db.close()
    # the secret can come from the environment instead (servers sharing a database share it)
    s2 = settings_for(
        tmp_path / "other", make_fake_model_dir(tmp_path / "other"), workers=0, owner_secret="shared-secret"
    )
    with running_server(s2) as url:
        httpx.post(url + "/v1/profiles", json={"name": "b"}, headers=auth(), timeout=10)
    assert not (s2.data_dir / "owner_secret").exists()
    with sqlite3.connect(s2.db_path) as db2:
        assert (
            db2.execute("SELECT owner FROM profiles").fetchone()[0]
            == hmac.new(b"shared-secret", KEY_A.encode(), hashlib.sha256).hexdigest()
        )


# ---------------------------------------------------------------- issue 35: hostile clients of the new surfaces
def _chaos_server(tmp_path, **env):
    from benchmarks.reliability import Server

    return Server(tmp_path, model_dir=make_fake_model_dir(tmp_path), env=env)


def test_keyless_stream_clients_cannot_make_the_server_hold_their_frames(tmp_path):
    """Issue 35 (1): 90 clients without a key each send one 16 MiB text frame on /v1/stream. The server reads at
    most the frame cap (service/limits.py WS_MAX_MESSAGE_BYTES) of each: its RSS (the real server process, from
    /proc) grows by under 100 MB (it was 1.7 GB), and every client gets a close, none a hang."""
    from benchmarks.reliability import bad_key_ws, deep_json_start, keyless_ws_flood, run_attack

    srv = _chaos_server(tmp_path)
    srv.start()
    try:
        flood = run_attack(srv, "keyless-16MiB-frames", keyless_ws_flood(clients=90, frame_mb=16))
        assert flood.tried == 90 and flood.hangs == 0, flood
        assert set(flood.status) <= {"ws 1009", "closed"}, flood  # the transport's "message too big", or a reset
        assert flood.peak_rss_mb - flood.rss_before_mb < 100, flood
        # a wrong key on the upgrade request, 90 at once: each refused with HTTP 403 before the upgrade (no
        # WebSocket is opened, so nothing of the client's is read), and the server holds next to nothing for them
        bad = run_attack(srv, "bad-key-upgrade", bad_key_ws(clients=90))
        assert bad.tried == 90 and bad.status == {"http 403": 90}, bad
        assert bad.peak_rss_mb - bad.rss_before_mb < 10, bad
        # start messages nested deeper than the JSON parser goes: a protocol error (1008), not 1011 and a traceback
        for with_key in (False, True):
            for depth in (200_000, 5_000):  # over the start message's byte cap, and under it
                deep = run_attack(srv, "deep-json", deep_json_start(depth, with_key=with_key))
                assert deep.status == {"ws 1008": 2}, (depth, with_key, deep)
        assert "Traceback" not in srv.tail(100_000), srv.tail()
        assert srv.alive()
    finally:
        srv.stop()


def _still_clip(seconds: float, num_vertices: int) -> bytes:
    """An NPZ clip of a still face: deflates to almost nothing, inflates to seconds x 30 x V x 12 bytes."""
    import io

    import numpy as np

    tpl = (np.random.default_rng(0).standard_normal((num_vertices, 3)) * 0.03).astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.repeat(tpl[None], int(seconds * 30), 0), template=tpl)
    return buf.getvalue()


def _enrol_files(n: int, seconds: float, num_vertices: int) -> list:
    clip = _still_clip(seconds, num_vertices)
    audio = wav_bytes(speech_like(seconds))
    return [("clip", (f"c{i}.npz", clip)) for i in range(n)] + [("audio", (f"a{i}.wav", audio)) for i in range(n)]


def test_one_enrolment_request_is_bounded_as_a_whole(tmp_path):
    """Issue 35 (2): clips each within the per-clip limit, but many of them. Their total length is bounded (a 422
    before anything is inflated: it cost 2 GB), and an accepted request holds about one decoded clip at a time."""
    from benchmarks.reliability import KEY, RssSampler, Server

    v = 2000
    srv = Server(tmp_path, model_dir=make_fake_model_dir(tmp_path, num_vertices=v))
    srv.start()
    try:
        with httpx.Client(base_url=srv.url, timeout=120, headers=auth(KEY)) as c:
            pid = c.post("/v1/profiles", json={"name": "a"}).json()["id"]
            files = _enrol_files(16, 60.0, v)  # 16 x 60 s: 960 s in all, each clip under the 300 s limit
            with RssSampler(srv.pid) as rss:
                r = c.post(f"/v1/profiles/{pid}/enrolment", files=files)
            assert r.status_code == 422 and r.json()["type"].endswith(":clip-too-long"), r.text
            assert "together" in r.json()["detail"], r.text
            assert rss.peak - rss.base < 150, (rss.base, rss.peak)
            # 10 x 25 s (250 s, within the bound): accepted, decoded one clip at a time (each 18 MB here;
            # all ten held at once, twice over for the npz, were 360 MB and more)
            files = _enrol_files(10, 25.0, v)
            with RssSampler(srv.pid) as rss:
                r = c.post(f"/v1/profiles/{pid}/enrolment", files=files)
            assert r.status_code == 202, r.text
            assert rss.peak - rss.base < 150, (rss.base, rss.peak)
            job = r.json()["job_id"]
            import numpy as np

            with np.load(srv.data_dir / "blobs" / "jobs" / job / "input.npz") as z:  # what the worker reads
                assert int(z["n_clips"]) == 10 and z["vertices_9"].shape == (750, v, 3)
                assert z["audio_9"].shape == (750 * 16000 // 30,)
    finally:
        srv.stop()


def test_queued_enrolments_per_key_are_limited_and_deleted_with_their_profile(tmp_path):
    """Issue 35 (2): a key may have IMITATOR_MAX_QUEUED_JOBS_PER_KEY enrolments queued or running; the next is a
    429 with Retry-After (another key is not affected). Deleting a profile whose job is queued deletes the job's
    input with it (it stayed on disk until a restart)."""
    from benchmarks.reliability import KEY, Server

    srv = Server(tmp_path, model_dir=make_fake_model_dir(tmp_path), env={"IMITATOR_API_KEYS": f"{KEY},{KEY_A}"})
    srv.start()
    jobs_dir = srv.data_dir / "blobs" / "jobs"
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            files = _enrol_files(1, 4.0, 30)

            def enrol(key):
                p = c.post("/v1/profiles", json={"name": "p"}, headers=auth(key)).json()["id"]
                return p, c.post(f"/v1/profiles/{p}/enrolment", files=files, headers=auth(key))

            accepted = [enrol(KEY) for _ in range(4)]
            assert [r.status_code for _, r in accepted] == [202] * 4, [r.text for _, r in accepted]
            _, refused = enrol(KEY)
            assert refused.status_code == 429, refused.text
            assert refused.json()["type"].endswith(":too-many-jobs") and int(refused.headers["retry-after"]) > 0
            assert enrol(KEY_A)[1].status_code == 202  # another key's queue
            assert len(list(jobs_dir.iterdir())) == 5  # the refused one stored nothing
            pid, r = accepted[0]
            job = r.json()["job_id"]
            assert (jobs_dir / job / "input.npz").exists()
            assert c.delete(f"/v1/profiles/{pid}", headers=auth(KEY)).status_code == 204
            assert not (jobs_dir / job).exists()
            assert c.get(f"/v1/jobs/{job}", headers=auth(KEY)).json()["status"] == "failed"
            assert enrol(KEY)[1].status_code == 202  # the deleted profile's job no longer counts
    finally:
        srv.stop()


def _trickle(url: str, stop, every_s: float = 0.3) -> None:
    """A client sending an animation's body a byte at a time, just inside the idle timeout, until `stop`."""
    import socket
    from urllib.parse import urlparse

    from benchmarks.reliability import KEY

    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname, u.port), timeout=5) as sock:
            sock.sendall(
                (
                    f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                    "Content-Length: 100000\r\nContent-Type: multipart/form-data; boundary=b\r\n\r\n"
                    '--b\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n\r\n'
                ).encode()
            )
            while not stop.is_set():
                sock.sendall(b"x")
                time.sleep(every_s)
    except OSError:
        pass  # the server cut it off


@pytest.mark.slow
def test_sigterm_stops_the_server_within_its_deadline_and_starts_no_new_job(tmp_path):
    """Issue 35 (5): SIGTERM with a client trickling a body took 712 s (the body's own deadline), and a queued
    enrolment was started after the signal. Now the server exits within IMITATOR_SHUTDOWN_TIMEOUT_S (+ its own
    stopping), and the job queued behind the running one stays queued for the next start."""
    import signal
    import sqlite3
    import threading

    from benchmarks.reliability import KEY, Server

    srv = Server(
        tmp_path,
        model_dir=make_fake_model_dir(tmp_path),
        env={
            "IMITATOR_WORKERS": "1",
            "IMITATOR_STANDBY_WORKER": "false",
            "IMITATOR_SHUTDOWN_TIMEOUT_S": "3",
            "IMITATOR_TEST_ENROLMENT_PIPELINE": "harness.fleet:cpu_pipeline",
            "IMITATOR_FLEET_WORK_S": "4",  # the running job ends a few seconds after the signal
        },
    )
    srv.start()
    stop = threading.Event()
    try:
        with httpx.Client(base_url=srv.url, timeout=30, headers=auth(KEY)) as c:
            jobs = []
            for _ in range(2):
                pid = c.post("/v1/profiles", json={"name": "p"}).json()["id"]
                r = c.post(f"/v1/profiles/{pid}/enrolment", files=_enrol_files(1, 4.0, 30))
                assert r.status_code == 202, r.text
                jobs.append(r.json()["job_id"])
            deadline = time.time() + 30
            while c.get(f"/v1/jobs/{jobs[0]}").json()["status"] != "running":
                assert time.time() < deadline
                time.sleep(0.1)
        trickler = threading.Thread(target=_trickle, args=(srv.url, stop), daemon=True)
        trickler.start()
        time.sleep(1.0)
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        try:
            srv.proc.wait(40)
        except subprocess.TimeoutExpired:
            pass
        took = time.monotonic() - t0
        assert srv.proc.returncode is not None, f"still running {took:.0f} s after SIGTERM"
        assert took < 3 + 10, took
        with sqlite3.connect(srv.data_dir / "imitator.sqlite3") as db:
            status = dict(db.execute("SELECT id, status FROM jobs").fetchall())
        assert status[jobs[1]] == "queued", status  # not started after the signal
    finally:
        stop.set()
        srv.stop()


def test_fleet_worker_with_an_unreachable_database_exits_with_one_line(tmp_path):
    """Issue 35 (5): `imitator worker` with IMITATOR_DATABASE_URL on a dead port spun in rich's traceback printer
    for minutes. It exits non-zero at once with one line, as `serve` does."""
    from benchmarks.reliability import free_port

    env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
    env.update(
        IMITATOR_QUEUE_URL="amqp://guest:guest@127.0.0.1:5672/%2F",
        IMITATOR_DATABASE_URL=f"postgresql://imitator:s3cret-pw@127.0.0.1:{free_port()}/imitator",
        IMITATOR_OWNER_SECRET="x" * 32,
        IMITATOR_DATA_DIR=str(tmp_path / "data"),
    )
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "imitator", "worker"], env=env, capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    took = time.monotonic() - t0
    assert r.returncode != 0 and took < 30, (r.returncode, took, r.stderr[-2000:])
    import re

    # what is not a log record (those start with their time): the one line, no traceback
    lines = [line for line in r.stderr.splitlines() if line.strip() and not re.match(r"\d{4}-\d\d-\d\d ", line)]
    assert len(lines) == 1 and lines[0].startswith("imitator worker: error:"), r.stderr[-3000:]
    assert "database" in lines[0] and "s3cret-pw" not in lines[0], lines


def test_after_the_stop_signal_an_enrolment_is_refused_and_no_job_is_claimed(tmp_path):
    from fastapi.testclient import TestClient

    from imitator.service.app import create_app

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=1, standby_worker=False)
    app = create_app(s, announce=lambda m: None)
    with TestClient(app) as c:
        pid = c.post("/v1/profiles", json={"name": "a"}, headers=auth()).json()["id"]
        app.state.begin_shutdown()  # what `imitator serve` calls from its SIGTERM handler
        r = c.post(f"/v1/profiles/{pid}/enrolment", files=_enrol_files(1, 4.0, 30), headers=auth())
        assert r.status_code == 503 and r.json()["type"].endswith(":shutting-down"), r.text
        assert r.headers["retry-after"]
        # a job already queued stays queued: the dispatcher claims nothing once draining
        store = app.state.services.store
        assert store.create_enrolment_job(app.state.keyring.owner_for(KEY_A), pid, "j1", "jobs/j1/input.npz")
        app.state.services.dispatcher.wake()
        time.sleep(1.0)
        assert store.get_job("j1").status == "queued"


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 0])
def test_transcript_alignment_stalls_neither_the_server_nor_a_stream(tmp_path, workers):
    """Issue 35 (3): pocketsphinx holds the GIL, so a long text animation aligned in the request's thread stalled
    /healthz and a live stream's frames for seconds, and the stream's late_frames said 0. In the alignment
    processes (IMITATOR_ALIGNMENT_WORKERS=1, the default) /healthz answers within 0.5 s and the stream's frames
    keep coming; aligned in-thread (0) the stall is there, and late_frames now counts it."""
    from benchmarks.reliability import Server, run_attack, text_animation_beside_stream

    srv = Server(tmp_path, model_dir=EXPORT, env={"IMITATOR_ALIGNMENT_WORKERS": str(workers)})
    srv.start()
    try:
        out = run_attack(srv, "text-animation-beside-stream", text_animation_beside_stream(audio_s=120.0))
    finally:
        srv.stop()
    assert out.status.get("http 201") == 1 and out.status.get("stream end") == 1 and out.hangs == 0, out
    if workers:
        assert out.status["healthz_max_s"] < 0.5 and out.status["stream_max_gap_s"] < 1.0, out
    else:  # the stall, and the frames it made late counted as late
        assert out.status["stream_max_gap_s"] > 1.0, out
        # every frame due during the stall (30 fps) was late; measured from when the server read the audio
        # (the old count) a 2.9 s stall made 3 late frames
        assert out.status["stream_late_frames"] >= 30 * (out.status["stream_max_gap_s"] - 0.5), out


@pytest.mark.slow
def test_concurrent_text_animations_keep_memory_bounded(tmp_path):
    """Issue 35 (3): 32 short text animations at once took RSS from 0.8 to 2.55 GB (a pocketsphinx aligner per
    request thread, kept). With one alignment process the server grows by under 300 MB, and the pool's one
    process holds one aligner."""
    from benchmarks.reliability import Server, concurrent_text_animations, rss_mb, run_attack

    srv = Server(tmp_path, model_dir=EXPORT)
    srv.start()
    try:
        out = run_attack(srv, "32-text-animations", concurrent_text_animations(32))
        # the pool is started from a request's thread: its processes are that thread's children
        children = {
            int(p) for t in Path(f"/proc/{srv.pid}/task").iterdir() for p in (t / "children").read_text().split()
        }
        child_rss = [rss_mb(p)[0] for p in children]
    finally:
        srv.stop()
    assert out.tried == 32 and out.server_5xx == 0 and out.hangs == 0, out
    assert set(out.status) <= {"http 201", "http 503"} and out.status.get("http 201", 0) >= 1, out
    assert out.peak_rss_mb - out.rss_before_mb < 300, out
    assert 1 <= len(children) <= 2 and all(r < 400 for r in child_rss), child_rss  # the aligner (+ spawn's tracker)


def test_audio_shorter_than_one_frame_is_a_422(tmp_path):
    """Found by the chaos suite: a WAV of 8 samples reached the Whisper front end and was a 500 (which also reset
    the keep-alive connection it came on)."""
    s = settings_for(tmp_path, EXPORT, workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30, headers=auth()) as c:
        loud = speech_like(1.0)[4000:]  # not the silent first sample
        for n in (1, 8, 532):
            r = c.post("/v1/animations", files={"audio": ("a.wav", wav_bytes(loud[:n]))})
            assert r.status_code == 422 and r.json()["type"].endswith(":audio-too-short"), (n, r.text)
        assert (
            c.post("/v1/animations", files={"audio": ("a.wav", wav_bytes(speech_like(1.0)[:534]))}).status_code == 201
        )
