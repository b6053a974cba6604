"""Video enrolment: tracking accuracy on the synthetic astronaut fixture (known ground truth), the
API's probe (4xx before queueing), and the worker's tracking stage with problem details for bad videos."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np
import pytest

pytest.importorskip("mediapipe")
pytest.importorskip("cv2")

from imitator.face.topology import lip_distance  # noqa: E402
from support.service import KEY_A, auth, running_server, settings_for, speech_like, wav_bytes  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def truth():
    from harness.video_fixture import default_truth

    return default_truth(seconds=4.0)


@pytest.fixture(scope="module")
def video(truth):
    from harness.video_fixture import make_fixture

    t = time.perf_counter()
    data, _ = make_fixture(truth=truth)
    return data, time.perf_counter() - t


def test_fixture_is_fast_and_decodable(video, truth):
    import av

    data, seconds = video
    assert seconds < 20, seconds  # a few seconds unloaded; generous for a busy CI box
    with av.open(__import__("io").BytesIO(data)) as c:
        assert c.streams.video[0].codec_context.name == "h264" and c.streams.audio[0].codec_context.name == "aac"
        assert (c.streams.video[0].codec_context.width, c.streams.video[0].codec_context.height) == (512, 512)
        assert sum(1 for _ in c.decode(video=0)) == len(truth.vertices)


def test_tracking_recovers_lip_motion(video, truth):
    from imitator.tracking.video import track_video

    clip = track_video(video[0])
    T = len(truth.vertices)
    assert abs(clip.vertices.shape[0] - T) <= 1 and clip.vertices.shape[1:] == (468, 3)
    assert abs(clip.audio.size - clip.vertices.shape[0] / 30 * 16000) <= 1
    n = min(T, clip.vertices.shape[0])
    r = np.corrcoef(lip_distance(clip.vertices[:n], (13, 14)), lip_distance(truth.vertices[:n], (13, 14)))[0, 1]
    assert r >= 0.9, r
    # pose removed, metric: the rigid points sit on the template's within a few millimetres
    rigid = np.array([10, 151, 9, 8, 168, 6, 197])
    err = np.linalg.norm(clip.vertices[:, rigid] - truth.template[rigid], axis=-1).mean()
    assert err < 4e-3, err
    # neutral template: mouth (nearly) closed
    assert np.linalg.norm(clip.template[13] - clip.template[14]) < 4e-3
    assert clip.info["lost_share"] == 0.0


def test_high_frame_rate_video_is_tracked_at_30_fps(video, truth):
    """A 60 fps recording (phones offer it) is decoded whole but only every second frame is tracked: the
    clip is resampled to 30 fps anyway, and face tracking is most of an enrolment's time."""
    from harness.video_fixture import render_frames, write_video
    from imitator.tracking.video import track_video

    T = len(truth.vertices)
    t60 = np.arange(2 * T) / 60.0
    src = np.clip(t60 * 30.0, 0, T - 1)
    lo = np.floor(src).astype(int)
    hi, w = np.minimum(lo + 1, T - 1), (src - lo)[:, None, None]
    v60 = (truth.vertices[lo] * (1 - w) + truth.vertices[hi] * w).astype(np.float32)
    data = write_video(render_frames(v60, truth.template), truth.audio, fps=60)
    clip, at30 = track_video(data), track_video(video[0])
    assert clip.info["frames_skipped"] >= 2 * T // 2 - 2  # every second frame ...
    assert abs(clip.info["frames_in"] - T) <= 2  # ... so the 30 fps clip's tracking work
    assert at30.info["frames_skipped"] == 0  # a 30 fps video loses none
    assert abs(clip.vertices.shape[0] - T) <= 1 and abs(clip.audio.size - clip.vertices.shape[0] / 30 * 16000) <= 1
    n = min(T, clip.vertices.shape[0])
    r = np.corrcoef(lip_distance(clip.vertices[:n], (13, 14)), lip_distance(truth.vertices[:n], (13, 14)))[0, 1]
    assert r >= 0.9, r


def _lip_motion_error(clip, truth):
    """The video benchmark's lip motion error (frame minus neutral face, tracked vs true), in mm."""
    from benchmarks.video import _tracking_metrics
    from imitator.face.topology import default_topology

    return _tracking_metrics(clip, truth, default_topology().lip_vertices)["lip_displacement_error_mm"]


def test_lifted_geometry_follows_the_lips_better(video, truth):
    """The shipped expression basis switches tracking to the model-based lift (2-D pose, optical flow,
    expression fit), which must follow the known lip motion better than mediapipe's own 3-D landmarks."""
    from imitator.tracking.lift import load_basis
    from imitator.tracking.video import track_video

    basis = load_basis(Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export")
    assert basis is not None, "the shipped model has no expression_basis.npz (imitator expression-basis)"
    lift_inputs: dict = {}
    plain, lifted = track_video(video[0]), track_video(video[0], basis=basis, lift_inputs=lift_inputs)
    # the lift's inputs are kept on request (benchmarks/lift_flow.py runs the lift again on them)
    assert (
        lift_inputs["points"].shape == lift_inputs["flow_points"].shape == (len(lift_inputs["tracked_frames"]), 468, 2)
    )
    assert lift_inputs["flow_ok"].any() and 0 <= lift_inputs["reference"] < len(lift_inputs["points"])
    assert "optical flow" in lifted.info["geometry"]["method"] and lifted.info["geometry"]["flow_accepted_share"] > 0.3
    assert "mediapipe" in plain.info["geometry"]["method"]
    n = min(len(truth.vertices), len(lifted.vertices))
    r = np.corrcoef(lip_distance(lifted.vertices[:n], (13, 14)), lip_distance(truth.vertices[:n], (13, 14)))[0, 1]
    assert r >= 0.9, r
    e_plain, e_lifted = _lip_motion_error(plain, truth), _lip_motion_error(lifted, truth)
    assert e_lifted < 0.9 * e_plain, (e_lifted, e_plain)
    # depth of the neutral face is the model template's (a monocular video does not show it), moved only by the
    # expression prior's level: the change lies in the expression basis's span
    _assert_depth_is_template_plus_basis(lifted.template, basis)


def test_dense_lip_flow_follows_the_lips_better_than_lucas_kanade_alone(video, truth):
    """LiftConfig.lip_dense_flow (the default): DIS flow around the lips, where LK's windows straddle the opening
    mouth, at the image's own resolution. Compared with every accepted track counted fully
    (flow_robust_iterations=0), which shows the tracks themselves: the lips' time-varying error 0.912 -> 0.666 mm on
    this 4 s fixture. The default first pass (robust weights) reaches 0.591 mm, against 0.699 for LK alone with robust
    weights and 0.647 with the dense flow at half resolution (DIS's medium preset, the default before 2026-12-24; on
    bench-enrol's 8 videos: docs/results/enrolment-history.md, "Full-resolution lip flow")."""
    from dataclasses import replace

    from imitator.face.metrics import l2_lip_mm
    from imitator.tracking.lift import LIP_CONTOUR, LiftConfig, load_basis
    from imitator.tracking.video import track_video

    assert LiftConfig().lip_dense_flow and LiftConfig().lip_flow_finest_scale == 0
    basis = load_basis(Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export")

    def varying_error(dense: bool, refits: int = 0, finest_scale: int = 0) -> tuple[float, float]:
        # the first pass only (lip_refine_passes=0): the second pass against the fitted motion is tested below
        clip = track_video(
            video[0],
            basis=basis,
            lift_config=replace(
                LiftConfig(),
                lip_dense_flow=dense,
                flow_robust_iterations=refits,
                lip_flow_finest_scale=finest_scale,
                lip_refine_passes=0,
            ),
        )
        n = min(len(clip.vertices), len(truth.vertices))
        tracked, true = clip.vertices[:n].astype(np.float64), truth.vertices[:n].astype(np.float64)
        # each vertex's mean over the clip removed from both: where zero motion lies is not the flow's job
        return l2_lip_mm(tracked - tracked.mean(0) + true.mean(0), true, LIP_CONTOUR), clip.info["geometry"][
            "flow_accepted_share"
        ]

    (lk, lk_share), (dense, dense_share) = varying_error(False), varying_error(True)
    assert dense < 0.92 * lk, (dense, lk)
    assert dense_share > lk_share, (dense_share, lk_share)  # the lip points LK refused are now tracked
    refits = LiftConfig().flow_robust_iterations
    default, _ = varying_error(True, refits)
    assert default < dense, (default, dense)
    lk_robust, _ = varying_error(False, refits)
    half_resolution, _ = varying_error(True, refits, finest_scale=1)
    assert default < 0.95 * lk_robust, (default, lk_robust)
    assert default < 0.95 * half_resolution, (default, half_resolution)


def test_lip_flow_refined_against_the_fitted_motion_pays_off_most_where_the_lips_move_most(video, truth):
    """LiftConfig.lip_refine_passes (1, the default): the lips' flow again on each frame warped back by the first
    lift's fitted motion (FlowTracker.refine_lips), then the lift again. Lip motion after a 1 s neutral hold (the
    worker's hold path), against one pass: on a sampled style that opens the mouth wide (tts_truth seed 1), 0.829 ->
    0.582 mm; on this module's 4 s fixture, whose style moves less, the time-varying error 0.591 -> 0.588 mm
    (bench-enrol's 8 hold videos: docs/results/enrolment-history.md, "Lip flow refined against the fitted motion")."""
    from dataclasses import replace

    from harness.video_fixture import Truth, make_fixture, tts_truth
    from imitator.enrolment.video import held_neutral_motion
    from imitator.face.metrics import l2_lip_mm
    from imitator.tracking.lift import LIP_CONTOUR, LiftConfig, load_basis
    from imitator.tracking.video import track_video

    assert LiftConfig().lip_refine_passes == 1
    basis = load_basis(Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export")

    def varying_error(passes: int) -> float:
        clip = track_video(video[0], basis=basis, lift_config=replace(LiftConfig(), lip_refine_passes=passes))
        n = min(len(clip.vertices), len(truth.vertices))
        tracked, true = clip.vertices[:n].astype(np.float64), truth.vertices[:n].astype(np.float64)
        return l2_lip_mm(tracked - tracked.mean(0) + true.mean(0), true, LIP_CONTOUR)

    refined, one_pass = varying_error(1), varying_error(0)
    assert refined < one_pass, (refined, one_pass)

    wide = tts_truth(seed=1, seconds=6.0)
    hold = 30
    shown = Truth(
        np.concatenate([np.repeat(wide.template[None], hold, 0), wide.vertices]),
        np.concatenate([np.zeros(hold * 16000 // 30, np.float32), wide.audio]),
        wide.template,
        wide.text,
        "hold",
    )
    data, _ = make_fixture(truth=shown)

    def held_error(passes: int) -> tuple[float, dict]:
        cfg = replace(LiftConfig(), lip_refine_passes=passes)
        clip = track_video(data, basis=basis, lift_config=cfg)
        v, _, neutral = held_neutral_motion(clip.vertices, clip.audio, 1.0, basis, cfg)
        n = min(len(v), len(wide.vertices))
        return l2_lip_mm(v[:n] - neutral + wide.template, wide.vertices[:n], LIP_CONTOUR), clip.info["lip_refine"]

    (refined, info), (one_pass, none) = held_error(1), held_error(0)
    assert refined < 0.85 * one_pass and refined < 0.65, (refined, one_pass)  # a floor: 0.582 measured
    assert none is None and info["frames"] == len(shown.vertices) and info["accepted_share"] > 0.6, info


def _assert_depth_is_template_plus_basis(template, basis, tol_m=1e-6):
    from imitator.face.topology import default_topology
    from imitator.tracking.lift import LiftConfig

    dz = template[:, 2].astype(np.float64) - default_topology().template[:, 2]
    Bz = basis.components[: LiftConfig().components, :, 2].T  # (V, n)
    level = np.linalg.lstsq(Bz, dz, rcond=None)[0]
    assert np.abs(dz).max() > 1e-5  # the level moved it ...
    assert np.abs(Bz @ level - dz).max() < tol_m  # ... within the basis, nowhere else


def test_worker_uses_the_models_expression_basis(tmp_path, video):
    import shutil

    from imitator.enrolment.video import track_video_clip
    from imitator.face.topology import default_topology
    from imitator.runtime.animator import Animator
    from imitator.tracking.lift import LiftConfig, load_basis
    from imitator.tracking.video import track_video

    shipped = Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export"
    src = tmp_path / "clip.video"
    src.write_bytes(video[0])
    without = tmp_path / "without"
    without.mkdir()
    shutil.copy2(shipped / "topology.npz", without / "topology.npz")
    z_prior = default_topology().template[:, 2]
    verts, audio, tpl_lifted = track_video_clip(src, shipped, lambda s, f: None)
    _, _, tpl_plain = track_video_clip(src, without, lambda s, f: None)
    lifted = track_video(src, basis=load_basis(shipped))
    # the worker's neutral: the lift's, moved half-way (generic_level_share) to the generic style's level
    generic = Animator(shipped, threads=1).animate(audio)
    expected = generic.vertices - generic.template[None]
    n = min(len(verts), len(expected))
    share = LiftConfig().generic_level_share
    assert 0 < share < 1
    mean_motion = lambda tpl: (verts[:n].astype(np.float64) - tpl).mean(0)  # noqa: E731
    np.testing.assert_allclose(
        mean_motion(tpl_lifted), (1 - share) * mean_motion(lifted.template) + share * expected[:n].mean(0), atol=1e-6
    )
    assert np.abs(mean_motion(lifted.template) - expected[:n].mean(0)).max() > 1e-4  # the two levels differ
    # depth: the template's plus level shifts, far from mediapipe's own depth
    assert np.abs(tpl_lifted[:, 2] - z_prior).mean() < 0.3 * np.abs(tpl_plain[:, 2] - z_prior).mean()


def test_umeyama_exact():
    from imitator.tracking.video import umeyama

    rng = np.random.default_rng(0)
    a = rng.standard_normal((20, 3))
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))
    b = 1.7 * a @ q.T + [1, 2, 3]
    s, R, t = umeyama(a, b)
    np.testing.assert_allclose(s * a @ R.T + t, b, atol=1e-9)


def _bad_video(truth, kind):
    from harness.video_fixture import make_fixture, write_video

    short = type(truth)(truth.vertices[:105], truth.audio[:56000], truth.template, truth.text, truth.source)
    if kind == "two_faces":
        return make_fixture(truth=short, faces=2)[0]
    if kind == "lost":
        return make_fixture(truth=short, blank_share=0.3)[0]
    if kind == "blank":
        return write_video((np.full((256, 256, 3), 90, np.uint8) for _ in range(105)), short.audio)
    if kind == "no_audio":
        return make_fixture(truth=short, audio=False)[0]
    if kind == "short":
        tiny = type(truth)(truth.vertices[:45], truth.audio[:24000], truth.template, truth.text, truth.source)
        return make_fixture(truth=tiny)[0]
    raise ValueError(kind)


@pytest.fixture(scope="module")
def bad_videos(truth):
    return {k: _bad_video(truth, k) for k in ("two_faces", "lost", "blank", "no_audio", "short")}


@pytest.mark.parametrize(
    "kind,slug",
    [
        ("two_faces", "multiple-faces"),
        ("lost", "face-lost"),
        ("blank", "no-face"),
        ("no_audio", "no-audio-track"),
        ("short", "clip-too-short"),
    ],
)
def test_tracking_rejects(bad_videos, kind, slug):
    from imitator.tracking.video import VideoError, track_video

    with pytest.raises(VideoError) as e:
        track_video(bad_videos[kind])
    assert e.value.code == slug, str(e.value)


# ---------------------------------------------------------------- through the service
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from support.service import make_fake_model_dir

    tmp = tmp_path_factory.mktemp("vid")
    model_dir = make_fake_model_dir(tmp, num_vertices=468)
    s = settings_for(tmp, model_dir, test_enrolment_pipeline="support.video:record_pipeline", max_clip_seconds=30)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=60) as c:
        yield c


def _profile(c):
    r = c.post("/v1/profiles", json={"name": "Vid"}, headers=auth(KEY_A))
    assert r.status_code == 201
    return r.json()["id"]


def _wait(c, job_id, timeout=120):
    seen, deadline = [], time.time() + timeout
    while time.time() < deadline:
        j = c.get(f"/v1/jobs/{job_id}", headers=auth()).json()
        seen.append(j["stage"])
        if j["status"] in ("succeeded", "failed"):
            return j, seen
        time.sleep(0.1)
    raise AssertionError(seen[-5:])


def test_service_video_enrolment_tracks_in_worker(server, video, truth):
    c = server
    pid = _profile(c)
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files={"clip": ("me.mp4", video[0], "video/mp4")})
    assert r.status_code == 202, r.text
    j, seen = _wait(c, r.json()["job_id"])
    assert j["status"] == "failed" and "RECORDED" in j["error"], j  # the recording pipeline ran
    assert "ok=True" in j["error"] and f"frames={len(truth.vertices)}" in j["error"], j["error"]
    # a video enrolment adapts with the video's settings (enrolment.pipeline.VIDEO_ADAPT_CONFIG)
    from imitator.enrolment.pipeline import VIDEO_ADAPT_CONFIG

    assert f"lr_basis={VIDEO_ADAPT_CONFIG['lr_basis']}" in j["error"], j["error"]
    assert j["problem"] is None
    stages = [s.split(":")[0] for s in seen]
    assert {"decoding", "tracking", "adapting"} <= set(stages), sorted(set(stages))


@pytest.mark.parametrize("kind,slug", [("two_faces", "multiple-faces"), ("blank", "no-face")])
def test_service_face_problems_fail_the_job(server, bad_videos, kind, slug):
    c = server
    pid = _profile(c)
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files={"clip": ("x.mp4", bad_videos[kind])})
    assert r.status_code == 202, r.text
    j, _ = _wait(c, r.json()["job_id"])
    assert j["status"] == "failed" and j["problem"]["type"].endswith(":" + slug), j
    assert j["problem"]["status"] == 422 and j["error"] == j["problem"]["detail"]


@pytest.mark.parametrize("kind,slug", [("no_audio", "no-audio-track"), ("short", "clip-too-short")])
def test_service_probe_rejects_before_queueing(server, bad_videos, kind, slug):
    c = server
    pid = _profile(c)
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files={"clip": ("x.mp4", bad_videos[kind])})
    assert r.status_code == 422 and r.json()["type"].endswith(":" + slug), r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "generic"


def test_service_garbage_video_and_npz_needs_audio(server):
    c = server
    pid = _profile(c)
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files={"clip": ("x.webm", b"\x1a\x45\xdf\xa3junk")})
    assert r.status_code == 422 and r.json()["type"].endswith(":invalid-video"), r.text
    from support.service import clip_npz

    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files={"clip": ("c.npz", clip_npz(num_vertices=468))})
    assert r.status_code == 422 and "audio" in r.json()["detail"], r.text
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        files={"clip": ("c.npz", clip_npz(num_vertices=468)), "audio": ("a.wav", wav_bytes(speech_like(4)))},
    )
    assert r.status_code == 202, r.text


@pytest.mark.parametrize("container", ["webm", "mkv", "mov"])
def test_other_containers(truth, container):
    """webm (vp8 + opus, what a browser's MediaRecorder writes), mkv and mov (h264 + aac)."""
    from harness.video_fixture import make_fixture
    from imitator.tracking.video import probe, track_video

    frames = min(105, len(truth.vertices))  # the truth's length depends on whether a corpus exists
    samples = frames * 16000 // 30
    short = type(truth)(truth.vertices[:frames], truth.audio[:samples], truth.template, truth.text, truth.source)
    data, _ = make_fixture(truth=short, container=container)
    assert probe(data).duration_s == pytest.approx(frames / 30, abs=0.15)
    clip = track_video(data)
    assert clip.vertices.shape == (frames, 468, 3) and clip.audio.size == samples
    r = np.corrcoef(lip_distance(clip.vertices, (13, 14)), lip_distance(short.vertices, (13, 14)))[0, 1]
    assert r >= 0.85, r
    # audio on the video's time line (encoder priming / pre-skip handled): within 2 ms
    n = min(48000, samples - 96)
    a, b = clip.audio[:n], short.audio[:n]
    lag = max(
        range(-96, 97, 4), key=lambda L: float(np.dot(a[max(0, L) : n + min(0, L)], b[max(0, -L) : n + min(0, -L)]))
    )
    assert abs(lag) <= 32, lag


def test_api_process_stays_light(tmp_path):
    """A video enrolment request (probe + queue) imports neither mediapipe, cv2 nor torch in the API process."""
    import subprocess
    import sys

    code = f"""
import sys
sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
import numpy as np
from pathlib import Path
from starlette.testclient import TestClient
from imitator.service.app import create_app
from support.service import make_fake_model_dir, settings_for
from harness.video_fixture import write_video
tmp = Path({str(tmp_path)!r})
app = create_app(settings_for(tmp, make_fake_model_dir(tmp, num_vertices=468), workers=0))
t = np.arange(56000) / 16000
frames = (np.full((64, 64, 3), 120, np.uint8) for _ in range(105))
vid = write_video(frames, (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32))
with TestClient(app) as c:
    h = {{'Authorization': 'Bearer test-key-alpha'}}
    pid = c.post('/v1/profiles', json={{'name': 'x'}}, headers=h).json()['id']
    assert c.post(f'/v1/profiles/{{pid}}/enrolment', headers=h, files={{'clip': ('a.mp4', vid)}}).status_code == 202
    assert c.get('/').status_code == 200
heavy = sorted(m for m in ('mediapipe', 'cv2', 'torch') if m in sys.modules)
print('HEAVY', heavy)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "HEAVY []" in r.stdout, r.stdout[-2000:] + r.stderr[-3000:]


def test_service_video_enrolment_with_several_videos(server, video, truth):
    c = server
    pid = _profile(c)
    files = [("clip", ("one.mp4", video[0], "video/mp4")), ("clip", ("two.mp4", video[0], "video/mp4"))]
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), files=files)
    assert r.status_code == 202, r.text
    j, seen = _wait(c, r.json()["job_id"])
    n = len(truth.vertices)
    assert f"RECORDED clips=2 frames={n},{n}" in j["error"] and "ok=True" in j["error"], j["error"]
    assert any("(clip 2 of 2)" in s for s in seen), sorted(set(seen))  # progress names the clip being tracked
    # videos carry their own sound; an extra audio part, or a video mixed with an NPZ clip, is refused
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        files=[("clip", ("one.mp4", video[0], "video/mp4")), ("audio", ("a.wav", b"RIFF"))],
    )
    assert r.status_code == 422 and "own audio track" in r.json()["detail"], r.text
    from support.service import clip_npz

    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        files=[("clip", ("one.mp4", video[0], "video/mp4")), ("clip", ("c.npz", clip_npz(num_vertices=468)))],
    )
    assert r.status_code == 422 and r.json()["type"].endswith("mixed-clips"), r.text


# ---------------------------------------------------------------- the neutral hold
HOLD_FRAMES = 30


@pytest.fixture(scope="module")
def hold_video(truth):
    """1 s of the truth's neutral face in silence, then the 4 s clip: a user who holds a relaxed face first."""
    from harness.video_fixture import make_fixture

    held = type(truth)(
        np.concatenate([np.repeat(truth.template[None], HOLD_FRAMES, 0), truth.vertices]),
        np.concatenate([np.zeros(HOLD_FRAMES * 16000 // 30, np.float32), truth.audio]),
        truth.template,
        truth.text,
        truth.source,
    )
    return make_fixture(truth=held)[0]


def test_neutral_hold_is_the_neutral_face(tmp_path, hold_video, truth):
    """With neutral_seconds the worker's neutral face is the hold's and the clip is what follows it. Measured on
    this fixture: the lips' motion error 1.85 mm with the neutral estimated, 1.22 mm from the hold with the lift's
    depth, 0.84 mm with the depth predicted from the x/y motion (the default)."""
    from imitator.enrolment.video import track_video_clip
    from imitator.face.metrics import l2_lip_mm
    from imitator.tracking.lift import LIP_CONTOUR

    shipped = Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export"
    src = tmp_path / "held.mp4"
    src.write_bytes(hold_video)
    T = len(truth.vertices)

    def motion_error(vertices, neutral):
        n = min(len(vertices), T)
        return l2_lip_mm(vertices[:n] - neutral[None] + truth.template[None], truth.vertices[:n], LIP_CONTOUR)

    verts, audio, neutral = track_video_clip(src, shipped, lambda s, f: None, neutral_seconds=1.0)
    assert abs(len(verts) - T) <= 1 and abs(len(audio) - len(verts) / 30 * 16000) <= 1
    est_verts, _, est_neutral = track_video_clip(src, shipped, lambda s, f: None)
    assert len(est_verts) == len(verts) + HOLD_FRAMES
    held, estimated = motion_error(verts, neutral), motion_error(est_verts[HOLD_FRAMES:], est_neutral)
    assert held < 0.8 * estimated, (held, estimated)
    # against the held neutral, depth is predicted from the x/y motion (tracking.lift.depth_from_image_motion)
    from imitator.tracking.lift import LiftConfig

    lift_verts, _, lift_neutral = track_video_clip(
        src, shipped, lambda s, f: None, neutral_seconds=1.0, lift_config=LiftConfig(depth_from_xy_sigma_mm=0.0)
    )
    np.testing.assert_array_equal(lift_neutral, neutral)
    lift_depth = motion_error(lift_verts, lift_neutral)
    assert held < 0.9 * lift_depth, (held, lift_depth)


def test_service_neutral_hold_cuts_the_hold_and_refuses_speech_in_it(server, hold_video, video, truth):
    c = server
    pid = _profile(c)
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        data={"neutral_seconds": "1"},
        files={"clip": ("me.mp4", hold_video, "video/mp4")},
    )
    assert r.status_code == 202, r.text
    j, _ = _wait(c, r.json()["job_id"])
    # the recording pipeline saw the speech only: the hold's 30 frames are not a reference
    assert j["status"] == "failed" and "RECORDED" in j["error"] and f"frames={len(truth.vertices)}" in j["error"], j
    # the plain fixture speaks from its start: a hold was promised and not kept
    r = c.post(
        f"/v1/profiles/{pid}/enrolment",
        headers=auth(),
        data={"neutral_seconds": "1"},
        files={"clip": ("me.mp4", video[0], "video/mp4")},
    )
    assert r.status_code == 202, r.text
    j, _ = _wait(c, r.json()["job_id"])
    assert j["status"] == "failed" and j["problem"]["type"].endswith(":speech-in-neutral-hold"), j
    assert "neutral_seconds" in j["problem"]["detail"]


@pytest.mark.parametrize(
    "value,kind,slug",
    [
        ("5", "video", "validation-error"),
        ("0.2", "video", "validation-error"),
        ("nan", "video", "validation-error"),
        ("3", "video", "clip-too-short"),
        ("1", "npz", "validation-error"),
    ],
)
def test_service_neutral_seconds_is_checked_before_queueing(server, video, value, kind, slug):
    from support.service import clip_npz

    c = server
    pid = _profile(c)
    files = (
        {"clip": ("me.mp4", video[0], "video/mp4")}
        if kind == "video"
        else {"clip": ("c.npz", clip_npz(num_vertices=468)), "audio": ("a.wav", wav_bytes(speech_like(4)))}
    )
    r = c.post(f"/v1/profiles/{pid}/enrolment", headers=auth(), data={"neutral_seconds": value}, files=files)
    assert r.status_code == 422 and r.json()["type"].endswith(":" + slug), r.text
    assert "neutral" in r.json()["detail"], r.text
    assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] == "generic"
    assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["last_enrolment"] is None
