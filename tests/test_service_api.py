"""REST service against a real uvicorn server (loopback, free port) with httpx."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from support.service import (
    FAKE_V,
    KEY_A,
    KEY_B,
    auth,
    clip_npz,
    float_wav_bytes,
    make_fake_model_dir,
    running_server,
    settings_for,
    speech_like,
    wav_bytes,
)

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("svc")
    model_dir = make_fake_model_dir(tmp)
    settings = settings_for(
        tmp,
        model_dir,
        workers=0,
        max_clip_seconds=20,
        max_audio_seconds=20,
        max_audio_mb=1,
        max_clip_mb=2,
        body_read_timeout_s=1.0,
    )
    with running_server(settings) as url:
        with httpx.Client(base_url=url, timeout=30) as c:
            yield {"url": url, "client": c, "settings": settings}


def assert_problem(r: httpx.Response, status: int, slug: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert {"type", "title", "status", "detail"} <= set(body), body
    assert body["status"] == status
    if slug:
        assert body["type"].endswith(":" + slug), body
    return body


def new_profile(c, key=KEY_A, name="Ada") -> dict:
    r = c.post("/v1/profiles", json={"name": name}, headers=auth(key))
    assert r.status_code == 201, r.text
    return r.json()


def stored_jobs(settings) -> list:
    import sqlite3

    with sqlite3.connect(settings.db_path) as con:
        return con.execute("SELECT id, status FROM jobs").fetchall()


def job_blobs(settings) -> list:
    d = Path(settings.data_dir) / "blobs" / "jobs"
    return list(d.rglob("*")) if d.exists() else []


# ---------------------------------------------------------------- operations
def test_health_ready_metrics_docs(env):
    c = env["client"]
    assert c.get("/healthz").json() == {"status": "ok"}
    r = c.get("/readyz")  # the fake model dir has no ONNX graphs: not ready, and says why
    assert r.status_code == 503 and r.json()["model_loaded"] is False and r.json()["detail"]
    assert c.get("/docs").status_code == 200
    spec = c.get("/openapi.json").json()
    assert "/v1/profiles/{profile_id}/enrolment" in spec["paths"] and "Problem" in spec["components"]["schemas"]
    m = c.get("/metrics")
    assert m.status_code == 200
    assert 'imitator_http_requests_total{method="GET",route="/healthz",status="200"}' in m.text
    assert "imitator_http_request_duration_seconds_bucket" in m.text and "imitator_jobs{" in m.text


def test_unknown_route_is_problem(env):
    assert_problem(env["client"].get("/nope"), 404, "not-found")
    assert_problem(env["client"].put("/healthz"), 405)


# ---------------------------------------------------------------- auth and ownership
def test_auth_required(env):
    c = env["client"]
    r = c.get("/v1/profiles")
    assert_problem(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert_problem(c.get("/v1/profiles", headers=auth("wrong")), 401)
    assert_problem(c.get("/v1/profiles", headers={"Authorization": "Basic abc"}), 401)


def test_profiles_crud_and_isolation(env):
    c = env["client"]
    p = new_profile(c, name="  Grace ")
    assert p["name"] == "Grace" and p["status"] == "generic" and p["version"] == 0
    assert set(p) >= {"id", "name", "status", "version", "created_at", "updated_at"}
    assert c.get(f"/v1/profiles/{p['id']}", headers=auth()).json() == p
    assert p["id"] in [x["id"] for x in c.get("/v1/profiles", headers=auth()).json()["profiles"]]
    # another key sees nothing
    assert p["id"] not in [x["id"] for x in c.get("/v1/profiles", headers=auth(KEY_B)).json()["profiles"]]
    assert_problem(c.get(f"/v1/profiles/{p['id']}", headers=auth(KEY_B)), 404)
    assert_problem(c.delete(f"/v1/profiles/{p['id']}", headers=auth(KEY_B)), 404)
    files = {"clip": ("c.npz", clip_npz()), "audio": ("a.wav", wav_bytes(speech_like(4)))}
    assert_problem(c.post(f"/v1/profiles/{p['id']}/enrolment", files=files, headers=auth(KEY_B)), 404)
    r = c.post(
        "/v1/animations",
        files={"audio": ("a.wav", wav_bytes(speech_like(1)))},
        data={"profile_id": p["id"]},
        headers=auth(KEY_B),
    )
    assert_problem(r, 404, "unknown-profile")
    # delete
    assert c.delete(f"/v1/profiles/{p['id']}", headers=auth()).status_code == 204
    assert_problem(c.get(f"/v1/profiles/{p['id']}", headers=auth()), 404)


@pytest.mark.parametrize(
    "body", [{}, {"name": ""}, {"name": "   "}, {"name": "x" * 201}, {"name": 3}, {"name": "a", "extra": 1}]
)
def test_profile_bad_body(env, body):
    assert_problem(env["client"].post("/v1/profiles", json=body, headers=auth()), 422, "validation-error")


def test_profile_malformed_json(env):
    r = env["client"].post("/v1/profiles", content=b"{not json", headers={**auth(), "content-type": "application/json"})
    assert_problem(r, 422)


def test_generated_key_and_loopback_guard(tmp_path):
    from imitator.service.app import create_app
    from imitator.service.settings import ConfigurationError, Settings

    model_dir = make_fake_model_dir(tmp_path)
    said = []
    s = Settings(data_dir=tmp_path / "d", model_dir=model_dir, api_keys=[])
    app = create_app(s, announce=said.append)
    key_file = tmp_path / "d" / "api_key"
    key = key_file.read_text().strip()
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    assert len(said) == 1 and key in said[0]
    create_app(s, announce=said.append)  # second start: same key, not printed again
    assert len(said) == 1 and key_file.read_text().strip() == key
    assert app.state.keyring.owner_for(key) is not None
    with pytest.raises(ConfigurationError, match="IMITATOR_API_KEYS"):
        create_app(Settings(data_dir=tmp_path / "e", model_dir=model_dir, host="0.0.0.0", api_keys=[]))
    create_app(Settings(data_dir=tmp_path / "f", model_dir=model_dir, host="0.0.0.0", api_keys=["k"]))


def test_cli_refuses_public_bind_without_keys(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
    env.update(IMITATOR_HOST="0.0.0.0", IMITATOR_DATA_DIR=str(tmp_path))
    r = subprocess.run(
        [sys.executable, "-m", "imitator", "serve"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=str(Path(__file__).resolve().parent.parent),
    )
    assert r.returncode == 2, r.stderr
    assert "non-loopback" in r.stderr and "IMITATOR_API_KEYS" in r.stderr


# ---------------------------------------------------------------- enrolment validation
def enrol(c, pid, clip=None, audio=None, key=KEY_A):
    files = {
        "clip": ("clip.npz", clip if clip is not None else clip_npz()),
        "audio": ("a.wav", audio if audio is not None else wav_bytes(speech_like(4))),
    }
    return c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth(key))


BAD_CLIPS = {
    "not-npz": (b"this is not a zip file", "invalid-clip"),
    "empty": (b"", "empty-clip"),
    "no-vertices": (clip_npz(drop=("vertices",)), "invalid-clip"),
    "wrong-topology": (clip_npz(num_vertices=FAKE_V + 5, template=False), "wrong-topology"),
    "wrong-template": (None, "wrong-topology"),
    "nan": (clip_npz(nan=True), "non-finite-clip"),
    "too-short": (clip_npz(seconds=2.0), "clip-too-short"),
    "too-long": (clip_npz(seconds=21.0), "clip-too-long"),
    "millimetres": (clip_npz(scale=1000.0), "invalid-units"),
    "bad-fps": (clip_npz(fps=0.5), "invalid-clip"),
    "int-vertices": (None, "invalid-clip"),
    "pickled-vertices": (None, "invalid-clip"),
    "garbage-member": (None, "invalid-clip"),
}
SPECIAL = ("wrong-template", "int-vertices", "pickled-vertices", "garbage-member")


def _special(name):
    import io
    import zipfile

    buf = io.BytesIO()
    if name == "pickled-vertices":
        np.savez(buf, vertices=np.array([{"a": 1}] * 3, dtype=object))
        return buf.getvalue(), "invalid-clip"
    if name == "garbage-member":
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("vertices.npy", b"definitely not an npy header")
        return buf.getvalue(), "invalid-clip"
    if name == "wrong-template":
        np.savez(buf, vertices=np.zeros((120, FAKE_V, 3), np.float32), template=np.zeros((FAKE_V - 1, 3), np.float32))
        return buf.getvalue(), "wrong-topology"
    if name == "int-vertices":
        np.savez(buf, vertices=np.zeros((120, FAKE_V, 3), np.int16))
        return buf.getvalue(), "invalid-clip"
    return BAD_CLIPS[name]


@pytest.mark.parametrize("name", sorted(BAD_CLIPS))
def test_enrolment_rejects_bad_clip(env, name):
    c, s = env["client"], env["settings"]
    data, slug = _special(name) if name in SPECIAL else BAD_CLIPS[name]
    pid = new_profile(c)["id"]
    before = stored_jobs(s)
    audio = wav_bytes(speech_like(21.0 if name == "too-long" else 2.0 if name == "too-short" else 4.0))
    assert_problem(enrol(c, pid, clip=data, audio=audio), 422, slug)
    assert stored_jobs(s) == before and job_blobs(s) == []
    assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "generic"


BAD_AUDIO = {
    "corrupt": (b"\x00\x01garbage" * 100, "unsupported-audio"),
    "empty": (b"", "empty-audio"),
    "silent": (wav_bytes(np.zeros(4 * 16000, np.float32)), "silent-audio"),
    "nan": (float_wav_bytes(np.where(np.arange(64000) % 100 == 0, np.nan, 0.1).astype(np.float32)), "non-finite-audio"),
    "mismatch": (wav_bytes(speech_like(9.0)), "clip-audio-mismatch"),
    "too-long": (wav_bytes(speech_like(21.0)), "audio-too-long"),
}


@pytest.mark.parametrize("name", sorted(BAD_AUDIO))
def test_enrolment_rejects_bad_audio(env, name):
    c, s = env["client"], env["settings"]
    data, slug = BAD_AUDIO[name]
    pid = new_profile(c)["id"]
    before = stored_jobs(s)
    body = assert_problem(enrol(c, pid, audio=data), 422, slug)
    if name == "silent":
        assert "silent" in body["detail"].lower()
    assert stored_jobs(s) == before and job_blobs(s) == []


def test_enrolment_unknown_profile_and_missing_parts(env):
    c = env["client"]
    assert_problem(enrol(c, "0" * 32), 404)
    pid = new_profile(c)["id"]
    r = c.post(f"/v1/profiles/{pid}/enrolment", files={"clip": ("c.npz", clip_npz())}, headers=auth())
    assert_problem(r, 422, "validation-error")
    r = c.post(f"/v1/profiles/{pid}/enrolment", json={"clip": 1}, headers=auth())
    assert_problem(r, 422)


def test_enrolment_accepted_queued_conflict_and_delete(env):
    c, s = env["client"], env["settings"]
    pid = new_profile(c)["id"]
    # 60 fps input is resampled to 30 fps
    r = enrol(c, pid, clip=clip_npz(seconds=4.0, fps=60))
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    assert r.headers["location"] == f"/v1/jobs/{job_id}"
    j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
    assert j["status"] == "queued" and j["progress"] == 0 and j["error"] is None  # WORKERS=0 here
    assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "enrolling"
    assert_problem(c.get(f"/v1/jobs/{job_id}", headers=auth(KEY_B)), 404)
    assert_problem(enrol(c, pid), 409, "enrolment-in-progress")
    with np.load(Path(s.data_dir) / "blobs" / "jobs" / job_id / "input.npz") as z:
        assert int(z["n_clips"]) == 1
        assert z["vertices_0"].shape == (120, FAKE_V, 3) and z["audio_0"].shape == (64000,)
    assert c.delete(f"/v1/profiles/{pid}", headers=auth()).status_code == 204
    j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
    assert j["status"] == "failed" and j["error"] == "profile deleted"


# ---------------------------------------------------------------- animations: input errors
def test_animation_input_errors(env):
    c = env["client"]
    good = wav_bytes(speech_like(1.0))
    assert_problem(
        c.post("/v1/animations", files={"audio": ("a.wav", good)}, data={"format": "fbx"}, headers=auth()),
        422,
        "validation-error",
    )
    assert_problem(
        c.post("/v1/animations", files={"audio": ("a.wav", good)}, data={"profile_id": "nope"}, headers=auth()),
        404,
        "unknown-profile",
    )
    for name, (data, slug) in BAD_AUDIO.items():
        if name == "mismatch":
            continue
        assert_problem(c.post("/v1/animations", files={"audio": ("a", data)}, headers=auth()), 422, slug)
    assert_problem(c.post("/v1/animations", data={"format": "glb"}, headers=auth()), 422)
    assert_problem(c.get("/v1/animations/" + "0" * 32 + ".glb", headers=auth()), 404)
    assert_problem(c.get("/v1/animations/" + "0" * 32 + ".npz", headers=auth()), 404)


def test_animation_without_model_is_503_not_500(env):
    r = env["client"].post("/v1/animations", files={"audio": ("a.wav", wav_bytes(speech_like(1.0)))}, headers=auth())
    assert_problem(r, 503, "model-not-loaded")


# ---------------------------------------------------------------- streaming body limit
def _raw_request(url: str, head: bytes, body_chunks, total_declared: int | None):
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    sent = 0
    try:
        s.sendall(head)
        s.settimeout(0.05)
        response = b""
        for chunk in body_chunks:
            try:
                s.sendall(chunk)
                sent += len(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            try:
                got = s.recv(65536)
                if got:
                    response += got
                    break
            except TimeoutError:
                pass
        s.settimeout(10)
        try:
            while b"\r\n\r\n" not in response:
                got = s.recv(65536)
                if not got:
                    break
                response += got
        except (TimeoutError, ConnectionResetError):
            pass
        return response, sent
    finally:
        s.close()


def test_declared_oversize_body_rejected_before_reading(env):
    url = env["url"]
    big = 500 * 1024 * 1024
    head = (
        f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
        f"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: {big}\r\n\r\n"
    ).encode()
    t0 = time.time()
    resp, sent = _raw_request(url, head, [b"x" * 65536] * 4, big)
    assert resp.startswith(b"HTTP/1.1 413"), resp[:200]
    assert b"application/problem+json" in resp
    assert sent < 1024 * 1024 and time.time() - t0 < 10


def test_chunked_oversize_body_cut_off_at_limit(env):
    url = env["url"]  # MAX_AUDIO_MB = 1 here: limit = 2 MB on /v1/animations
    head = (
        f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
        f"Content-Type: multipart/form-data; boundary=b\r\nTransfer-Encoding: chunked\r\n\r\n"
    ).encode()
    piece = b"y" * 65536
    chunk = f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
    n_chunks = 400  # 25 MB offered, as a well-formed multipart file part
    part = b'--b\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n\r\n'
    first = f"{len(part):x}\r\n".encode() + part + b"\r\n"
    resp, sent = _raw_request(url, head, [first] + [chunk] * n_chunks, None)
    assert resp.startswith(b"HTTP/1.1 413"), resp[:200]
    assert sent < n_chunks * len(chunk) / 2, sent  # answered long before the body was all sent


def test_oversize_part_within_body_limit_is_413(env):
    big = b"RIFF" + b"\0" * int(1.2 * 1024 * 1024)  # MAX_AUDIO_MB = 1; body limit is audio + 1 MB
    r = env["client"].post("/v1/animations", files={"audio": ("a.wav", big)}, headers=auth())
    assert_problem(r, 413, "payload-too-large")


def test_stalled_body_times_out_with_408(env):
    host, port = env["url"].removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=15) as s:
        s.sendall(
            (
                f"POST /v1/profiles HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
                'Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"name": '
            ).encode()
        )
        t0 = time.time()
        resp = s.recv(65536)
    assert resp.startswith(b"HTTP/1.1 408"), resp[:200]
    assert time.time() - t0 < 10


def test_small_json_endpoint_limit(env):
    r = env["client"].post(
        "/v1/profiles",
        content=b'{"name": "' + b"a" * 200_000 + b'"}',
        headers={**auth(), "content-type": "application/json"},
    )
    assert_problem(r, 413, "payload-too-large")


# ---------------------------------------------------------------- jobs: worker failure, restart
def test_worker_failure_reported_and_restart_marks_running_failed(tmp_path, monkeypatch):
    model_dir = make_fake_model_dir(tmp_path)
    s = settings_for(tmp_path, model_dir, workers=1, test_enrolment_pipeline="support.service:fail_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)["id"]
        job_id = enrol(c, pid).json()["job_id"]
        deadline = time.time() + 90
        while True:
            j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
            if j["status"] in ("succeeded", "failed") or time.time() > deadline:
                break
            time.sleep(0.2)
        assert j["status"] == "failed" and "too static" in j["error"], j
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert p["status"] == "failed" and p["version"] == 0  # never enrolled: failed, generic style serves
        assert p["last_enrolment"]["status"] == "failed" and "too static" in p["last_enrolment"]["error"]
        assert job_blobs(s) == []  # the user's clip/speech is not kept
        assert "imitator_jobs_finished_total" in c.get("/metrics").text

    # a job left 'running' by a dead server is failed at the next start; queued jobs stay queued
    s0 = settings_for(tmp_path, model_dir, workers=0)
    with running_server(s0) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)["id"]
        job_id = enrol(c, pid).json()["job_id"]
        pid2 = new_profile(c)["id"]
        job2 = enrol(c, pid2).json()["job_id"]
    from imitator.service.storage import SQLiteStore

    store = SQLiteStore(s0.db_path)
    claimed = store.claim_next_job()
    assert claimed.id == job_id
    store.update_job_progress(job_id, "adapting: stage1", 0.4)
    with running_server(s0) as url, httpx.Client(base_url=url, timeout=30) as c:
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        assert j["status"] == "failed" and j["error"] == "interrupted by a server restart; please resubmit"
        assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "failed"
        assert c.get(f"/v1/jobs/{job2}", headers=auth()).json()["status"] == "queued"
        # the profile can be enrolled again
        assert enrol(c, pid).status_code == 202


def test_worker_crash_fails_job_and_enrolment_needs_run_dir(tmp_path, monkeypatch):
    model_dir = make_fake_model_dir(tmp_path)
    s = settings_for(tmp_path, model_dir, test_enrolment_pipeline="support.service:crash_pipeline")
    with running_server(s) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = new_profile(c)["id"]
        job_id = enrol(c, pid).json()["job_id"]
        deadline = time.time() + 90
        while (j := c.get(f"/v1/jobs/{job_id}", headers=auth()).json())["status"] not in ("succeeded", "failed"):
            assert time.time() < deadline, j
            time.sleep(0.2)
        assert j["status"] == "failed" and "exited unexpectedly (exit code 3)" in j["error"]
        assert job_blobs(s) == [] and not list((Path(s.data_dir) / "blobs" / "profiles").glob("*/versions/*"))
    s2 = settings_for(tmp_path, model_dir, run_dir=tmp_path / "missing_run")
    with running_server(s2) as url, httpx.Client(base_url=url, timeout=30) as c:
        assert c.get("/readyz").json()["enrolment_available"] is False
        pid = new_profile(c)["id"]
        assert_problem(enrol(c, pid), 503, "enrolment-unavailable")


@pytest.mark.slow
def test_service_never_imports_torch(tmp_path):
    """The API process (app, routes, runtime, a real animation when the runtime is installed) has no torch."""
    from support.service import runtime_available, tiny_model

    if runtime_available():
        run_dir, model_dir = tiny_model()
    else:
        run_dir, model_dir = tmp_path, make_fake_model_dir(tmp_path)
    audio_path = tmp_path / "speech.wav"
    audio_path.write_bytes(wav_bytes(speech_like(1.0)))
    code = f"""
import sys
from starlette.testclient import TestClient
from imitator.service.app import create_app
from imitator.service.settings import Settings
app = create_app(Settings(data_dir={str(tmp_path / "d")!r}, model_dir={str(model_dir)!r}, run_dir={str(run_dir)!r},
                          api_keys=['k'], workers=0))
h = {{'Authorization': 'Bearer k'}}
with TestClient(app) as c:
    assert c.get('/healthz').status_code == 200
    ready = c.get('/readyz').json()['model_loaded']
    c.get('/metrics')
    c.post('/v1/animations', headers=h, files={{'audio': ('a', b'junk')}})
    for fmt in ('glb', 'npz'):
        r = c.post('/v1/animations', headers=h, data={{'format': fmt}},
                   files={{'audio': ('a.wav', open({str(audio_path)!r}, 'rb').read())}})
        assert r.status_code == (201 if ready else 503), r.text
import imitator.service.worker, imitator.service.cli
bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))
print('READY' if ready else 'NOT-READY', 'TORCH' if bad else 'CLEAN')
"""
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(Path(__file__).resolve().parent.parent),
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("CLEAN"), r.stdout
    if runtime_available():
        assert "NOT-READY" not in r.stdout


def test_unexpected_error_is_logged_problem_500(tmp_path, caplog):
    from starlette.testclient import TestClient

    from imitator.service.app import create_app

    app = create_app(settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0))

    def boom():
        raise RuntimeError("kaboom")

    app.add_api_route("/boom", boom)
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/boom")
    body = assert_problem(r, 500, "internal-error")
    assert "kaboom" not in body["detail"]  # no internals leak to the client ...
    assert "kaboom" in caplog.text  # ... but they are logged


def test_enrolment_with_several_clips_pairs_clips_and_audio(env):
    c, s = env["client"], env["settings"]
    pid = new_profile(c)["id"]
    files = [
        ("clip", ("a.npz", clip_npz(seconds=4.0, seed=1))),
        ("clip", ("b.npz", clip_npz(seconds=5.0, seed=2))),
        ("audio", ("a.wav", wav_bytes(speech_like(4)))),
        ("audio", ("b.wav", wav_bytes(speech_like(5)))),
    ]
    r = c.post(f"/v1/profiles/{pid}/enrolment", files=files, headers=auth())
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    with np.load(Path(s.data_dir) / "blobs" / "jobs" / job_id / "input.npz") as z:
        assert int(z["n_clips"]) == 2
        assert z["vertices_0"].shape == (120, FAKE_V, 3) and z["audio_0"].shape == (64000,)
        assert z["vertices_1"].shape == (150, FAKE_V, 3) and z["audio_1"].shape == (80000,)
    assert c.delete(f"/v1/profiles/{pid}", headers=auth()).status_code == 204


def test_enrolment_with_several_clips_rejects_mismatches_and_stores_nothing(env):
    c, s = env["client"], env["settings"]
    pid = new_profile(c)["id"]
    jobs_dir = Path(s.data_dir) / "blobs" / "jobs"
    before = set(jobs_dir.iterdir()) if jobs_dir.exists() else set()
    two_clips = [("clip", ("a.npz", clip_npz(seconds=4.0))), ("clip", ("b.npz", clip_npz(seconds=4.0)))]
    # one audio for two clips
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        files=two_clips + [("audio", ("a.wav", wav_bytes(speech_like(4))))],
        headers=auth(),
    )
    assert_problem(r, 422, "validation-error")
    assert "2 clip(s) and 1 audio part(s)" in r.json()["detail"]
    # the second pair does not belong together: the error names the clip
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        files=two_clips
        + [("audio", ("a.wav", wav_bytes(speech_like(4)))), ("audio", ("b.wav", wav_bytes(speech_like(9))))],
    )
    assert r.status_code == 422 and r.json()["detail"].startswith("clip 2 of 2: "), r.text
    # a broken second clip
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        files=[
            ("clip", ("a.npz", clip_npz(seconds=4.0))),
            ("clip", ("b.npz", b"not a zip")),
            ("audio", ("a.wav", wav_bytes(speech_like(4)))),
            ("audio", ("b.wav", wav_bytes(speech_like(4)))),
        ],
    )
    assert_problem(r, 422, "invalid-clip")
    assert r.json()["detail"].startswith("clip 2 of 2: ")
    # too many clips
    many = [("clip", (f"{i}.npz", clip_npz(seconds=3.5))) for i in range(17)]
    assert_problem(c.post(f"/v1/profiles/{pid}/enrolment", files=many, headers=auth()), 422, "too-many-clips")
    after = set(jobs_dir.iterdir()) if jobs_dir.exists() else set()
    assert after == before  # nothing stored half-way
    p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
    assert p["status"] == "generic" and p["last_enrolment"] is None
