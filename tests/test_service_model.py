"""End to end with a real (tiny, random-init) exported model: generic animation in GLB/NPZ, enrolment
through the real torch worker (adapt_profile + export_profile), the version swap, and a failed
re-enrolment leaving the previous version serving."""

from __future__ import annotations

import io
import sqlite3
import time

import httpx
import numpy as np
import pytest

from support.service import (
    KEY_B,
    TINY_ADAPT_CONFIG,
    auth,
    clip_npz,
    running_server,
    runtime_available,
    settings_for,
    speech_like,
    tiny_model,
    wav_bytes,
)

pytestmark = pytest.mark.skipif(not runtime_available(), reason="runtime/export/adapt not installed")


@pytest.fixture(scope="module")
def tiny():
    return tiny_model()


def wait_job(c, job_id, timeout=240):
    deadline = time.time() + timeout
    seen = []
    while time.time() < deadline:
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        seen.append((j["stage"], j["progress"]))
        if j["status"] in ("succeeded", "failed"):
            return j, seen
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} did not finish: {seen[-5:]}")


def animate(c, audio, **data):
    return c.post("/v1/animations", files={"audio": ("speech.wav", audio)}, data=data, headers=auth())


@pytest.mark.slow
def test_generic_animation_and_enrolment(tiny, tmp_path, monkeypatch):
    run_dir, model_dir = tiny
    s = settings_for(tmp_path, model_dir, run_dir=run_dir, adapt_config=TINY_ADAPT_CONFIG)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        ready = c.get("/readyz").json()
        assert ready["model_loaded"] is True and ready["enrolment_available"] is True
        speech = wav_bytes(speech_like(2.0))
        # generic style, GLB
        r = animate(c, speech)
        assert r.status_code == 201, r.text
        a = r.json()
        assert a["frames"] == 60 and a["fps"] == 30 and abs(a["duration_s"] - 2.0) < 1e-3
        assert a["profile_id"] is None and a["profile_version"] == 0 and set(a["urls"]) == {"glb"}
        glb = c.get(a["urls"]["glb"], headers=auth())
        assert glb.status_code == 200 and glb.content[:4] == b"glTF"
        assert glb.headers["content-type"] == "model/gltf-binary"
        assert c.get(f"/v1/animations/{a['id']}.npz", headers=auth()).status_code == 404
        assert c.get(a["urls"]["glb"], headers=auth(KEY_B)).status_code == 404
        # ARKit needs the MediaPipe mesh: this tiny model has 30 vertices -> a clear 422, nothing stored
        for fmt, extra in (("arkit", {}), ("livelink", {}), ("glb", {"targets": "arkit"})):
            r = animate(c, speech, format=fmt, **extra)
            assert r.status_code == 422 and r.json()["type"].endswith("format-unavailable"), r.text
            assert "468-vertex MediaPipe" in r.json()["detail"]
        # NPZ
        r = animate(c, speech, format="npz")
        assert r.status_code == 201, r.text
        npz = c.get(r.json()["urls"]["npz"], headers=auth())
        with np.load(io.BytesIO(npz.content), allow_pickle=False) as z:
            generic_vertices = z["vertices"]
        assert generic_vertices.shape == (60, 30, 3) and np.isfinite(generic_vertices).all()

        # enrolment through the real worker (torch adaptation + ONNX export); every stage it writes is logged by a
        # trigger in the server's own database (polling alone can miss stages that take a fraction of a second)
        with sqlite3.connect(s.db_path) as db:
            db.executescript(
                "CREATE TABLE stage_log (stage TEXT);"
                "CREATE TRIGGER log_stage AFTER UPDATE OF stage ON jobs "
                "BEGIN INSERT INTO stage_log VALUES (NEW.stage); END;"
            )
        pid = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth()).json()["id"]
        clip = clip_npz(seconds=4.0, seed=3)
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={"clip": ("c.npz", clip), "audio": ("a.wav", wav_bytes(speech_like(4.0, seed=3)))},
        )
        assert r.status_code == 202, r.text
        j, seen = wait_job(c, r.json()["job_id"])
        assert j["status"] == "succeeded", j
        assert j["progress"] == 1.0 and j["error"] is None
        # the job reports the held-out losses of the generic style and of the profile, and the profile keeps them
        gain = j["result"]["gain"]
        assert gain["holdout_loss_profile"] <= gain["holdout_loss_generic"]
        assert gain["basis"] in ("adapted", "generic") and j["result"]["n_uploaded_clips"] == 1
        with sqlite3.connect(s.db_path) as db:
            stages = [row[0] for row in db.execute("SELECT stage FROM stage_log ORDER BY rowid")]
        order = [
            "loading input",
            "adapting: visemes",
            "adapting: stage1",
            "adapting: stage2",
            "exporting",
            "verifying",
            "publishing",
            "done",
        ]
        assert [st for st in order if st in stages] == order, stages  # each stage reported ...
        assert [st for st in stages if st in order] == sorted((st for st in stages if st in order), key=order.index)
        assert [p for _, p in seen] == sorted(p for _, p in seen)  # ... in order, progress never back
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert p["status"] == "ready" and p["version"] == 1
        assert p["gain"] == gain
        r = animate(c, speech, profile_id=pid, format="npz")
        assert r.status_code == 201, r.text
        assert r.json()["profile_version"] == 1
        with np.load(io.BytesIO(c.get(r.json()["urls"]["npz"], headers=auth()).content), allow_pickle=False) as z:
            profile_vertices = z["vertices"]
        assert profile_vertices.shape == generic_vertices.shape
        assert not np.allclose(profile_vertices, generic_vertices)  # the user's template + refined basis

    # a failing re-enrolment leaves version 1 serving
    s2 = settings_for(tmp_path, model_dir, run_dir=run_dir, test_enrolment_pipeline="support.service:fail_pipeline")
    with running_server(s2) as url, httpx.Client(base_url=url, timeout=120) as c:
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={"clip": ("c.npz", clip), "audio": ("a.wav", wav_bytes(speech_like(4.0, seed=3)))},
        )
        j, _ = wait_job(c, r.json()["job_id"])
        assert j["status"] == "failed"
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        # a ready profile stays ready and serving; the failed attempt shows in last_enrolment
        assert p["status"] == "ready" and p["version"] == 1 and p["gain"] == gain  # version 1's gain
        assert p["last_enrolment"] == {"job_id": j["id"], "status": "failed", "error": j["error"]}
        listed = c.get("/v1/profiles", headers=auth()).json()["profiles"]
        assert [x["last_enrolment"]["status"] for x in listed if x["id"] == pid] == ["failed"]
        r = animate(c, wav_bytes(speech_like(2.0)), profile_id=pid, format="npz")
        assert r.status_code == 201 and r.json()["profile_version"] == 1
        with np.load(io.BytesIO(c.get(r.json()["urls"]["npz"], headers=auth()).content), allow_pickle=False) as z:
            np.testing.assert_allclose(z["vertices"], profile_vertices, atol=1e-6)
        m = c.get("/metrics").text
        assert 'imitator_animations_total{format="npz",style="profile"}' in m
