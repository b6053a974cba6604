"""The person's non-verbal style: detectors on known curves, a mesh clip with eyelids, the generic fallbacks, the
profile's nonverbal.json, and (slow) the video fixture through the real tracker at three blink rates and head
amplitudes (issue 31's target: blink rate within 25 %, head RMS within 30 %)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from imitator.enrolment.nonverbal import (
    MIN_BLINK_RATE_S,
    SHORTEST_BLINK_S,
    NonverbalTracks,
    blink_duration_from_half_width,
    detect_blinks,
    detect_brow_raises,
    head_main_frequency,
    head_rms,
    measure_style,
    rotation_angles,
    save_profile_style,
    tracks_from_mesh,
)
from imitator.face.gestures import NonverbalStyle, blink_curve, head_rotations
from imitator.face.nonverbal import FILENAME, NonverbalStyleError, load_document, load_style, save_style

FPS = 30
SHIPPED = Path(__file__).resolve().parent.parent / "assets" / "default_model" / "export"


def _opening(num_frames: int, starts, duration_s: float = 0.35, seed: int = 0, noise: float = 0.004):
    """An eyelid-opening curve at 0.3 with tracker-like noise, a slow drift, and blinks of blink_curve's shape."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames)
    w = np.zeros(num_frames)
    for s in starts:
        w = np.maximum(w, blink_curve((t - s) / FPS, duration_s))
    level = 0.3 + 0.03 * np.sin(2 * np.pi * t / (12 * FPS))  # e.g. looking down a little, slowly
    return level * (1 - w) + rng.normal(0, noise, num_frames)


def test_rotation_angles_invert_head_rotations():
    hp = np.random.default_rng(0).uniform(-20, 20, (200, 3))
    np.testing.assert_allclose(rotation_angles(head_rotations(hp)), hp, atol=1e-9)


def test_blinks_detected_on_a_noisy_drifting_curve():
    starts = list(range(40, 1700, 77))
    found = detect_blinks(_opening(1800, starts))
    assert len(found) == len(starts)
    assert all(abs(b.start - s) <= 3 for b, s in zip(found, starts, strict=True))
    assert all(b.depth > 0.9 for b in found)


def test_hysteresis_counts_a_jittery_closure_once_and_skips_long_closures():
    o = np.full(600, 0.3)
    # one blink whose closed phase jitters across the close threshold (0.55 of open) several times
    o[100:112] = 0.3 * np.array([0.9, 0.6, 0.5, 0.58, 0.5, 0.57, 0.5, 0.58, 0.52, 0.6, 0.7, 0.9])
    o[300:345] = 0.02  # eyes shut for 1.5 s: a deliberate closure, not a blink
    found = detect_blinks(o)
    assert len(found) == 1 and 99 <= found[0].start <= 102


def test_blink_duration_from_half_width_inverts_the_generators_shape():
    for d in (0.34, 0.4, 0.5, 0.65):
        t = np.arange(0, d + 0.2, 1e-3)
        half = np.count_nonzero(blink_curve(t, d) >= 0.5) * 1e-3
        assert abs(blink_duration_from_half_width(half) - d) < 0.01
    assert blink_duration_from_half_width(0.05) == pytest.approx(SHORTEST_BLINK_S)


def test_head_rms_and_main_frequency_on_known_angles():
    T = 30 * FPS
    t = np.arange(T) / FPS
    angles = np.c_[2.0 * np.sin(2 * np.pi * 0.42 * t), 1.0 * np.sin(2 * np.pi * 0.9 * t + 1), np.zeros(T)]
    assert abs(head_rms(angles) - np.sqrt(2.0**2 / 2 + 1.0**2 / 2)) < 0.02
    drift = angles + np.c_[np.linspace(0, 6, T), np.zeros(T), np.zeros(T)]  # a slow turn: detrended away
    f, share = head_main_frequency(drift)
    assert abs(f - 0.42) <= 0.02 and share > 0.4


def test_brow_raises_counted_above_the_running_level():
    rng = np.random.default_rng(3)
    b = 0.4 + rng.normal(0, 0.001, 900)
    peaks = [100, 250, 400, 700]
    for p in peaks:
        b += 0.02 * np.exp(-0.5 * ((np.arange(900) - p) / 4.0) ** 2)
    found = detect_brow_raises(b)
    assert len(found) == len(peaks) and all(abs(f - p) <= 1 for f, p in zip(found, peaks, strict=True))


def _mesh_clip(seconds: float, rate: float, head_deg: float, seed: int = 0):
    """The template with blinks (face.arkit's eyeBlink targets, harness.video_fixture.with_blinks) and a known
    head rotation about the face's centre; returns (vertices, true blink count, true head RMS)."""
    from harness.video_fixture import Truth, head_angles, with_blinks
    from imitator.face.topology import default_topology

    tpl = default_topology().template.astype(np.float32)
    T = int(seconds * FPS)
    truth = with_blinks(Truth(np.repeat(tpl[None], T, 0), np.zeros(0, np.float32), tpl, "", "still"), rate, seed)
    angles = head_angles(T, seed, head_deg)
    R = head_rotations(angles)
    c = tpl.mean(0)
    verts = np.einsum("tij,tvj->tvi", R, truth.vertices - c) + c
    return verts.astype(np.float32), len(truth.blinks), head_rms(angles)


def test_a_mesh_clip_with_eyelids_gives_blinks_and_head_motion():
    verts, blinks, rms = _mesh_clip(20.0, 25.0, 3.0)
    tr = tracks_from_mesh(verts, None)
    assert len(detect_blinks(tr.opening)) == blinks
    style, prov = measure_style([tr])
    assert style.blink_rate_per_min == pytest.approx(60 * blinks / 20.0, rel=0.02)
    assert prov["blink_rate_per_min"]["source"] == "measured"
    assert style.head_rms_deg == pytest.approx(rms, rel=0.03)
    assert prov["brow_activity"] == {"source": "generic", "reason": prov["brow_activity"]["reason"]}
    assert "speech" in prov["brow_activity"]["reason"]


def test_a_pose_normalised_mesh_clip_keeps_the_generic_head_and_says_so():
    verts, blinks, _ = _mesh_clip(20.0, 25.0, 0.0)
    style, prov = measure_style([tracks_from_mesh(verts, None)])
    assert prov["head_rms_deg"]["source"] == "generic" and "pose-normalised" in prov["head_rms_deg"]["reason"]
    assert prov["head_frequency_hz"]["source"] == "generic"
    assert style.head_rms_deg == NonverbalStyle().head_rms_deg
    assert prov["blink_rate_per_min"]["source"] == "measured" and prov["blink_rate_per_min"]["blinks"] == blinks


def test_a_short_clip_keeps_the_generic_rate_and_says_why():
    verts, _, _ = _mesh_clip(MIN_BLINK_RATE_S - 4, 30.0, 3.0)
    style, prov = measure_style([tracks_from_mesh(verts, None)])
    assert style.blink_rate_per_min == NonverbalStyle().blink_rate_per_min
    assert prov["blink_rate_per_min"]["source"] == "generic"
    assert f"{MIN_BLINK_RATE_S:g} s" in prov["blink_rate_per_min"]["reason"]
    assert prov["head_rms_deg"]["source"] == "measured"  # 6 s is enough for the RMS (5 s) ...
    assert prov["head_frequency_hz"]["source"] == "generic"  # ... not for a frequency (10 s)


def test_other_topologies_and_still_lids_are_generic_with_reasons():
    flame = np.zeros((300, 5023, 3), np.float32)
    _, prov = measure_style([tracks_from_mesh(flame, None)])
    assert all(p["source"] == "generic" for p in prov.values())
    assert "5023 vertices" in prov["blink_rate_per_min"]["reason"]
    from imitator.face.topology import default_topology

    still = np.repeat(default_topology().template[None], 600, 0)
    _, prov = measure_style([tracks_from_mesh(still, None)])
    assert "do not move" in prov["blink_rate_per_min"]["reason"]


def test_no_blink_in_a_long_clip_is_a_low_measured_rate():
    tr = NonverbalTracks(FPS, 600, _opening(600, []), None, None)
    style, prov = measure_style([tr])
    assert prov["blink_rate_per_min"]["source"] == "measured" and prov["blink_rate_per_min"]["blinks"] == 0
    assert 0 < style.blink_rate_per_min < 2.0


def test_clips_pool():
    a = NonverbalTracks(FPS, 240, _opening(240, [60, 150]), None, None)
    b = NonverbalTracks(FPS, 240, _opening(240, [100]), None, None)
    style, prov = measure_style([a, b])  # 8 s each: too short alone, 16 s together
    assert prov["blink_rate_per_min"]["blinks"] == 3
    assert style.blink_rate_per_min == pytest.approx(60 * 3 / 16.0)


def test_save_and_load_round_trip(tmp_path):
    assert load_style(tmp_path) is None
    style = NonverbalStyle(blink_rate_per_min=12.5, blink_duration_s=0.41, head_rms_deg=1.7, head_frequency_hz=0.6)
    prov = {"blink_rate_per_min": {"source": "measured", "blinks": np.int64(5), "seconds": np.float32(24.0)}}
    save_style(tmp_path, style, prov)
    assert load_style(tmp_path) == style
    doc = load_document(tmp_path)
    assert doc["provenance"]["blink_rate_per_min"] == {"source": "measured", "blinks": 5, "seconds": 24.0}
    assert doc["provenance"]["brow_activity"] == {"source": "generic", "reason": "not measured"}
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="reason"):
        save_style(tmp_path, style, {"head_rms_deg": {"source": "generic"}})
    with pytest.raises(ValueError, match="unknown"):
        save_style(tmp_path, style, {"smile": {"source": "measured"}})


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not JSON"),
        ('{"format": "other"}', "not an"),
        ('{"format": "imitator.nonverbal", "version": 9, "style": {}}', "version 9"),
        ('{"format": "imitator.nonverbal", "version": 1, "style": {"blink_rate_per_min": 500}}', "blink_rate"),
        ('{"format": "imitator.nonverbal", "version": 1, "style": {"wink": 1}}', "fields among"),
    ],
)
def test_a_corrupt_file_raises(tmp_path, text, match):
    (tmp_path / FILENAME).write_text(text)
    with pytest.raises(NonverbalStyleError, match=match):
        load_style(tmp_path)


def test_save_profile_style_from_enrolment_clips(tmp_path):
    from imitator.enrolment.pipeline import EnrolmentClip

    verts, blinks, _ = _mesh_clip(15.0, 20.0, 2.0)
    doc = save_profile_style(tmp_path, [EnrolmentClip(verts, np.zeros(15 * 16000, np.float32))])
    assert json.loads((tmp_path / FILENAME).read_text()) == doc
    assert load_style(tmp_path).blink_rate_per_min == pytest.approx(60 * blinks / 15.0, rel=0.02)
    assert doc["provenance"]["blink_rate_per_min"]["clips"] == ["mesh clip"]


FIXTURES = [(10.0, 1.5, 11), (20.0, 3.0, 12), (35.0, 5.0, 13)]  # blinks/min, head amplitude (deg), seed
FIXTURE_S = 20.0
TEXT = (
    "Bob bought a big map of the moon and put it up by the window, before Pam came back home. "
    "She looked at it for a long time, and then she asked him where he had found such a thing. "
)


@pytest.fixture(scope="module")
def fixture_results(tmp_path_factory):
    """Each fixture rendered (blinks at a known rate, head motion of a known amplitude), tracked by the worker's
    path (enrolment.video.track_video_enrolment with the shipped model: mediapipe and the lift) and measured."""
    from harness.video_fixture import make_fixture, tts_truth, with_blinks
    from imitator.enrolment.video import track_video_enrolment

    base = tts_truth(TEXT * 4, seconds=FIXTURE_S)
    out = []
    for rate, deg, seed in FIXTURES:
        truth = with_blinks(base, rate, seed)
        data, truth = make_fixture(truth=truth, seed=seed, head_degrees=deg)
        path = tmp_path_factory.mktemp("nv") / "clip.mp4"
        path.write_bytes(data)
        clip = track_video_enrolment(path, SHIPPED, lambda s, f: None)
        style, prov = measure_style([clip.nonverbal])
        T = clip.nonverbal.num_frames
        true_rate = 60.0 * len(truth.blinks) / (T / FPS)
        out.append((rate, deg, true_rate, head_rms(truth.head_pose_deg[:T]), style, prov))
        print(
            f"fixture {rate:g}/min {deg:g} deg: blinks {len(truth.blinks)} -> "
            f"{prov['blink_rate_per_min'].get('blinks')}"
            f", rate {true_rate:.1f} -> {style.blink_rate_per_min:.1f}/min, head RMS "
            f"{head_rms(truth.head_pose_deg[:T]):.2f} -> {style.head_rms_deg:.2f} deg, frequency "
            f"{style.head_frequency_hz:.2f} Hz, blink duration {style.blink_duration_s:.3f} s"
        )
    return out


@pytest.mark.slow
def test_fixture_rates_and_amplitudes_recovered_through_the_tracker(fixture_results):
    for _rate, _deg, true_rate, true_rms, style, prov in fixture_results:
        assert prov["blink_rate_per_min"]["source"] == "measured"
        assert prov["head_rms_deg"]["source"] == "measured"
        assert abs(style.blink_rate_per_min - true_rate) <= 0.25 * true_rate
        assert abs(style.head_rms_deg - true_rms) <= 0.30 * true_rms
    # the three fixtures are told apart, in order
    assert [r[4].blink_rate_per_min for r in fixture_results] == sorted(
        r[4].blink_rate_per_min for r in fixture_results
    )
    assert [r[4].head_rms_deg for r in fixture_results] == sorted(r[4].head_rms_deg for r in fixture_results)


def test_the_enrolment_job_stores_and_reports_the_style(tmp_path):
    """Through the real server and worker (the adaptation replaced by support.service's copy of the generic
    decoder): the published version holds nonverbal.json and the job's result reports it."""
    import io
    import time

    import httpx

    from harness.audio import speech, wav_bytes
    from support.service import KEY_A, auth, running_server, settings_for

    verts, blinks, _ = _mesh_clip(12.0, 30.0, 2.0)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=verts, fps=np.float32(FPS), template=verts[0])
    settings = settings_for(tmp_path, SHIPPED, test_enrolment_pipeline="support.service:copy_generic_pipeline")
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        pid = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth(KEY_A)).json()["id"]
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(KEY_A),
            files={"clip": ("clip.npz", buf.getvalue()), "audio": ("a.wav", wav_bytes(speech(12.0)))},
        )
        assert r.status_code == 202, r.text
        deadline = time.time() + 120
        while (j := c.get(f"/v1/jobs/{r.json()['job_id']}", headers=auth(KEY_A)).json())["status"] not in (
            "succeeded",
            "failed",
        ):
            assert time.time() < deadline, j
            time.sleep(0.2)
    assert j["status"] == "succeeded", j
    nv = j["result"]["nonverbal"]
    assert nv["provenance"]["blink_rate_per_min"] == {
        "source": "measured",
        **{k: nv["provenance"]["blink_rate_per_min"][k] for k in ("method", "blinks", "seconds", "clips")},
    }
    assert nv["provenance"]["blink_rate_per_min"]["blinks"] == blinks
    assert nv["style"]["blink_rate_per_min"] == pytest.approx(60 * blinks / 12.0, rel=0.05)
    versions = list((Path(settings.data_dir) / "blobs" / "profiles" / pid / "versions").iterdir())
    assert len(versions) == 1 and load_document(versions[0]) == nv


def test_degenerate_tracks_keep_the_generic_value():
    tr = NonverbalTracks(FPS, 600, np.full(600, np.nan), None, np.full((600, 3), np.nan))
    style, prov = measure_style([tr])
    assert style == NonverbalStyle()
    assert prov["head_rms_deg"]["source"] == "generic" and "not finite" in prov["head_rms_deg"]["reason"]
    assert prov["blink_rate_per_min"]["source"] == "generic" and "not finite" in prov["blink_rate_per_min"]["reason"]
