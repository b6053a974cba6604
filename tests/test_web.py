"""The web page in a real headless Chromium (playwright-core from npm, Debian `chromium`): create a
profile, upload speech, wait for the animation, the canvas renders a non-blank face, playback advances."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from support.service import KEY_A, running_server, runtime_available, settings_for, speech_like, tiny_model, wav_bytes

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason="Debian package chromium not installed"),
    pytest.mark.skipif(
        shutil.which("node") is None or not (REPO / "node_modules" / "playwright-core").exists(),
        reason="npm install (playwright-core) not run",
    ),
    pytest.mark.skipif(
        not (REPO / "node_modules" / "three" / "build" / "three.module.js").exists(),
        reason="npm install (three) not run",
    ),
    pytest.mark.skipif(not runtime_available(), reason="runtime/export not installed"),
]


def _png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img.astype(np.float64)


def test_page_assets_served_locally(tmp_path):
    from support.service import make_fake_model_dir

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url) as c:
        r = c.get("/")
        assert r.status_code == 200 and "text/html" in r.headers["content-type"] and "importmap" in r.text
        assert "http://" not in r.text.replace("http://127.0.0.1", "") and "https://" not in r.text
        assert c.get("/web/app.js").status_code == 200
        assert c.get("/vendor/three/build/three.module.js").status_code == 200
        assert c.get("/vendor/three/examples/jsm/loaders/GLTFLoader.js").status_code == 200
        assert c.get("/vendor/three/package.json").status_code == 404  # only build/ and examples/jsm/
        assert "/" not in c.get("/openapi.json").json()["paths"]


@pytest.mark.browser
def test_browser_create_profile_animate_play(tmp_path):
    run_dir, model_dir = tiny_model()
    s = settings_for(tmp_path, model_dir, run_dir=run_dir, workers=0)
    audio = tmp_path / "speech.wav"
    audio.write_bytes(wav_bytes(speech_like(3.0)))
    out = Path(os.environ.get("IMITATOR_WEB_SHOTS", tmp_path / "shots"))
    out.mkdir(parents=True, exist_ok=True)
    video = tmp_path / "me.mp4"
    video.write_bytes(_small_video())
    with running_server(s) as url:
        r = subprocess.run(
            ["node", str(REPO / "tests" / "web_smoke.mjs"), url, KEY_A, str(audio), CHROMIUM, str(out), str(video)],
            capture_output=True,
            text=True,
            timeout=240,
            cwd=str(REPO),
        )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result: {r.stdout[-2000:]} {r.stderr[-2000:]}"
    res = json.loads(lines[-1])
    print(json.dumps(res, indent=1))
    assert res["ok"], res
    assert res["error"] is None, res
    assert res["session_key"] == KEY_A
    assert res["external"] == [], res["external"]  # nothing fetched from outside the service
    assert abs(res["duration"] - 3.0) < 0.1 and res["morph_targets"] > 0, res
    t0, t1 = res["playhead"]
    assert t1 - t0 > 0.3 and res["renders"] > 5, res  # playback advances, frames are drawn
    assert res["weights_change"] > 0, res  # the animation drives the morph targets
    still, playing = _png(out / "still.png"), _png(out / "playing.png")
    bg = np.array([0x30, 0x22, 0x1C], np.float64)  # the viewer's background (BGR)
    face = np.abs(still - bg).sum(axis=2) > 30
    assert 0.005 < face.mean() < 0.9, face.mean()  # something drawn, not everything
    assert still.std() > 5, still.std()
    assert np.abs(playing - still).mean() > 0 or res["weights_change"] > 0
    # the tiny test model has a 30-vertex topology: the page shows the API's 422 for a video enrolment
    assert "topology" in res["enrol_status"], res["enrol_status"]


@pytest.mark.browser
def test_browser_living_face_controls_blink_the_lids_and_turn_the_head(tmp_path):
    """The page's gesture toggle and emotion picker reach the API, and the GLB it plays (the shipped model's
    MediaPipe mesh) closes an eyelid (eyeBlinkLeft > 0.8 at some frame) and turns the face's node."""
    from imitator.assets import default_model_dir

    s = settings_for(tmp_path, default_model_dir(), workers=0)
    audio = REPO / "tests" / "data" / "real_speech_dev" / "common_voice_en_17770420.wav"
    with running_server(s) as url:
        r = subprocess.run(
            ["node", str(REPO / "tests" / "web_living.mjs"), url, KEY_A, str(audio), CHROMIUM],
            capture_output=True,
            text=True,
            timeout=240,
            cwd=str(REPO),
        )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result: {r.stdout[-2000:]} {r.stderr[-2000:]}"
    res = json.loads(lines[-1])
    assert res["ok"] and res["error"] is None, res
    assert res["sent"] == {"gestures": '{"enabled":true,"seed":0}', "emotion": "joy:1.00"}, res["sent"]
    assert res["intensityLabel"] == "1.00"
    assert "eyeBlinkLeft" in res["names"] and "mouthSmileLeft" in res["names"]
    blink = [b for b in res["blink"] if b is not None]
    assert max(blink) > 0.8 and min(blink) < 0.3, (max(blink), min(blink))  # the lids close and open again
    q = np.array(res["quaternion"])
    turn = np.degrees(2 * np.arccos(np.clip(np.abs(q @ q[0]), 0, 1)))
    assert turn.max() > 0.5, turn.max()  # the head node rotates over the clip


def _small_video() -> bytes:
    """3.5 s of a grey frame with a tone (h264 + aac): enough for the API's probe."""
    from harness.video_fixture import write_video

    t = np.arange(56000) / 16000
    return write_video(
        (np.full((64, 64, 3), 120, np.uint8) for _ in range(105)),
        (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32),
    )


@pytest.mark.browser
def test_api_docs_work_offline(tmp_path):
    """/docs renders Swagger UI from npm's swagger-ui-dist with every non-local request blocked."""
    from support.service import make_fake_model_dir

    s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0)
    with running_server(s) as url:
        with httpx.Client(base_url=url) as c:
            html = c.get("/docs").text
            assert "/vendor/swagger/swagger-ui-bundle.js" in html and "cdn" not in html.lower()
        r = subprocess.run(
            ["node", str(REPO / "tests" / "docs_offline.mjs"), url, CHROMIUM],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=str(REPO),
        )
    res = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1])
    assert res["error"] is None, res
    assert res["external"] == [], res["external"]
    assert res["title"].startswith("Imitator") and res["operations"] >= 10, res


@pytest.mark.browser
@pytest.mark.parametrize("latency, lookahead_ms, block_frames", [(None, 300, 3), ("700,500", 700, 15)])
def test_browser_live_mode_streams_the_microphone(tmp_path, latency, lookahead_ms, block_frames):
    """Live mode with the shipped model: Chromium's fake microphone plays a real-speech clip, the page
    streams it over /v1/stream and the face's basis morph targets follow the frames that come back; at the
    quick default and at the setting closest to the offline animation."""
    from benchmarks.real_speech import load_speech_dir

    clip = load_speech_dir(REPO / "tests" / "data" / "real_speech_dev")[3].audio
    wav = tmp_path / "mic.wav"
    wav.write_bytes(wav_bytes(np.tile(clip, 3)))  # the fake device loops it anyway
    s = settings_for(tmp_path, REPO / "assets" / "default_model" / "export", workers=0)
    with running_server(s) as url:
        r = subprocess.run(
            ["node", str(REPO / "tests" / "web_live.mjs"), url, KEY_A, str(wav), CHROMIUM]
            + ([latency] if latency else []),
            capture_output=True,
            text=True,
            timeout=180,
            cwd=str(REPO),
        )
        metrics = httpx.get(url + "/metrics").text
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result: {r.stdout[-2000:]} {r.stderr[-2000:]}"
    res = json.loads(lines[-1])
    print(json.dumps(res, indent=1))
    assert res["ok"] and res["error"] is None, res
    assert res["names"] == 64 and res["morph_targets"] >= 64, res
    assert res["header"] == {"lookahead_ms": lookahead_ms, "block_frames": block_frames}, res
    assert res["frames"] >= 60 and res["shown"] > 10, res  # frames arrived and were put on the face
    assert res["weights_change"] > 0.01, res  # the face moves with the speech
    assert res["stopped"], res
    assert "imitator_stream_frames_total" in metrics
