"""The gesture layer: determinism, off = zeros, blinks that close the mesh's lids, blink rate and timing on
speech, brow raises at accents, head motion of a few degrees, and a stream matching the offline layer."""

from pathlib import Path

import numpy as np
import pytest

from imitator.face import mediapipe_mesh as mm
from imitator.face.arkit import ARKIT_NAMES, MOVED, build_arkit_basis
from imitator.face.gestures import (
    GestureConfig,
    GestureConfigError,
    GestureStream,
    NonverbalStyle,
    gestures_for,
    gestures_from_prosody,
    head_rotations,
)
from imitator.face.prosody import ProsodyStream, analyse
from imitator.face.topology import default_topology
from imitator.runtime.audio import decode_audio

DEV = Path(__file__).resolve().parent / "data" / "real_speech_dev"
SR, FPS = 16000, 30
IDX = ARKIT_NAMES.index


@pytest.fixture(scope="module")
def dev_audio():
    """~3.6 min of real speech: the dev clips one after another (each with its own silences)."""
    return np.concatenate([decode_audio(c, max_seconds=None) for c in sorted(DEV.glob("*.wav"))])


def frames_of(a):
    return int(len(a) * FPS / SR)


def near(x, ref, k):
    x, ref = np.asarray(x), np.asarray(ref)
    return np.min(np.abs(ref[:, None] - x[None, :]), axis=0) <= k if len(ref) and len(x) else np.zeros(len(x), bool)


def test_same_seed_same_bytes_other_seed_differs(dev_audio):
    a = dev_audio[: 20 * SR]
    g1 = gestures_for(a, FPS, frames_of(a), GestureConfig(seed=5))
    g2 = gestures_for(a, FPS, frames_of(a), GestureConfig(seed=5))
    g3 = gestures_for(a, FPS, frames_of(a), GestureConfig(seed=6))
    for x, y in ((g1.arkit, g2.arkit), (g1.head_pose, g2.head_pose), (g1.gaze, g2.gaze)):
        assert x.tobytes() == y.tobytes()
    assert g1.blinks == g2.blinks and g1.head_pose.tobytes() != g3.head_pose.tobytes()
    mouth = [IDX(n) for n in MOVED if n.startswith(("mouth", "jaw", "cheek"))]
    assert np.all(g1.arkit[:, mouth] == 0)  # the layer leaves the speech channels alone


def test_disabled_is_all_zero(dev_audio):
    a = dev_audio[: 10 * SR]
    g = gestures_for(a, FPS, frames_of(a), GestureConfig(enabled=False))
    assert g.arkit.shape == (frames_of(a), 52) and not g.arkit.any() and not g.head_pose.any() and not g.gaze.any()
    assert g.blinks == []


def test_blinks_close_the_meshs_lids_for_two_frames(dev_audio):
    tpl = default_topology().template
    B = build_arkit_basis(tpl, gestures=True)
    a = dev_audio[: 30 * SR]
    g = gestures_for(a, FPS, frames_of(a), GestureConfig(seed=1))
    assert len(g.blinks) >= 5
    v = tpl[None] + np.einsum("tk,kvc->tvc", g.arkit, B)
    for side, (up, lo) in (("Left", mm.LEFT_EYELID_PAIR), ("Right", mm.RIGHT_EYELID_PAIR)):
        gap = np.linalg.norm(v[:, up] - v[:, lo], axis=-1) * 1000
        rest = np.linalg.norm(tpl[up] - tpl[lo]) * 1000
        assert rest > 8
        for b in g.blinks:
            win = gap[b.frame : b.frame + int(b.duration_s * FPS) + 1]
            assert (win < 1.0).sum() >= 2, (side, b, win)
            w = g.arkit[b.frame : b.frame + 12, IDX("eyeBlink" + side)]
            k = int(np.argmax(w))
            assert w.max() > 0.95 and k <= 4 and len(w) - k > k  # fast close, slower open


@pytest.mark.parametrize("seed", [0, 1])
def test_on_real_speech_blinks_sit_at_pauses_brows_at_accents_head_a_few_degrees(dev_audio, seed):
    T = frames_of(dev_audio)
    P = analyse(dev_audio, FPS, T)
    g = gestures_from_prosody(P, GestureConfig(seed=seed))
    minutes = T / FPS / 60
    rate = len(g.blinks) / minutes
    assert 15 <= rate <= 32, rate  # Bentivoglio 1997: 17 rest, 26 conversation
    bounds = np.array(
        sorted(
            set(P.frames("pause"))
            | set(P.frames("phrase_end"))
            | set(P.frames("phrase_start"))
            | {e for _, e in P.pauses()}
        )
    )
    share = near([b.frame for b in g.blinks], bounds, 6).mean()  # within 200 ms
    assert share >= 0.55, share
    brow = g.channel("browInnerUp")
    raises = np.flatnonzero((brow[1:] > 0.05) & (brow[:-1] <= 0.05)) + 1
    acc = np.array(sorted(set(P.frames("accent")) | set(P.frames("stressed"))))
    assert len(raises) >= 20 and near(raises + 3, acc, 4).mean() >= 0.5  # the raise peaks at its accent
    hp = g.head_pose
    rms = float(np.sqrt(((hp - hp.mean(0)) ** 2).sum(1).mean()))
    assert 1.5 <= rms <= 5.0, rms
    assert np.abs(hp).max() < 15


def test_style_scales_the_behaviour(dev_audio):
    a = dev_audio[: 60 * SR]
    P = analyse(a, FPS, frames_of(a))
    calm = gestures_from_prosody(
        P, GestureConfig(seed=2, style=NonverbalStyle(head_rms_deg=1.0, blink_rate_per_min=10))
    )
    lively = gestures_from_prosody(
        P, GestureConfig(seed=2, style=NonverbalStyle(head_rms_deg=4.0, blink_rate_per_min=30))
    )
    assert calm.head_pose.std() < 0.5 * lively.head_pose.std()
    assert len(calm.blinks) < len(lively.blinks)
    assert not gestures_from_prosody(P, GestureConfig(seed=2, brows=0.0)).channel("browInnerUp").any()


def test_the_stream_gives_the_offline_blinks(dev_audio):
    a = dev_audio[: 40 * SR]
    T = frames_of(a)
    cfg = GestureConfig(seed=3, lookahead_frames=9)
    offline = gestures_for(a, FPS, T, cfg)
    ps, gs, parts = ProsodyStream(FPS), GestureStream(cfg, FPS), []
    for k in range(0, len(a), 2400):  # 150 ms chunks
        ps.push(a[k : k + 2400])
        parts.append(gs.push(ps.prosody()))
    ps.finish(T)
    parts.append(gs.finish(ps.prosody()))
    blinks = [b for p in parts for b in p.blinks]
    arkit = np.concatenate([p.arkit for p in parts])
    assert arkit.shape == offline.arkit.shape and len(offline.blinks) >= 8
    assert [b.frame for b in blinks] == [b.frame for b in offline.blinks]
    assert np.abs(arkit - offline.arkit).max() < 1e-6
    assert np.abs(np.concatenate([p.head_pose for p in parts]) - offline.head_pose).max() < 1e-4


def test_head_rotation_convention():
    R = head_rotations(np.array([[90.0, 0, 0], [0, 90.0, 0], [0, 0, 90.0]]))
    nose = np.array([0, 0, 1.0])
    assert np.allclose(R[0] @ nose, [1, 0, 0], atol=1e-9)  # yaw +: the face turns to the subject's left
    assert np.allclose(R[1] @ nose, [0, -1, 0], atol=1e-9)  # pitch +: the nose tips down
    assert np.allclose(R[2] @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-9)  # roll +: the left side lifts


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"seed": -1}, "gestures.seed"),
        ({"blink_rate": 5.0}, "gestures.blink_rate"),
        ({"head": float("nan")}, "gestures.head"),
        ({"enabled": "yes"}, "gestures.enabled"),
        ({"gaze": "lots"}, "gestures.gaze"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(GestureConfigError) as e:
        GestureConfig(**kwargs)
    assert e.value.field == field
    with pytest.raises(GestureConfigError) as e:
        NonverbalStyle(blink_rate_per_min=100)
    assert e.value.field == "style.blink_rate_per_min"


@pytest.mark.tts
def test_blink_rate_on_a_minute_of_synthetic_speech():
    from imitator.corpus.tts import Voice, synthesize

    text = [
        "The weather was cold that morning, so we stayed inside and talked about the trip.",
        "Nobody knew where the old map had gone, but Maria thought it was in the kitchen.",
        "If you ask me, the best part of the journey was the long walk by the river.",
        "We bought bread, cheese and apples, and then we waited for the evening train.",
        "My brother says he will never travel by boat again, not even for a holiday.",
        "In the end, it was a quiet week, and I think everyone needed the rest.",
    ]
    parts = []
    for _ in range(2):
        for s in text:
            parts += [synthesize(s, Voice("espeak", "en-us")).audio, np.zeros(SR // 4, np.float32)]
    a = np.concatenate(parts)
    assert len(a) / SR > 45
    T = frames_of(a)
    P = analyse(a, FPS, T)
    g = gestures_from_prosody(P, GestureConfig(seed=0))
    rate = len(g.blinks) / (T / FPS / 60)
    assert 15 <= rate <= 30, rate
    bounds = np.array(sorted(set(P.frames("pause")) | set(P.frames("phrase_end")) | {e for _, e in P.pauses()}))
    assert near([b.frame for b in g.blinks], bounds, 6).mean() >= 0.6


def test_a_layered_glb_reuses_its_static_part_with_the_same_bytes():
    """A living face's basis is a new array per clip: the GLB's static part is found by content, and a hit
    writes exactly the bytes a cold cache writes."""
    from imitator.assets import default_model_dir
    from imitator.runtime import gltf
    from imitator.runtime.inference import Runtime

    rt = Runtime.load(default_model_dir(), threads=1)
    clips = [decode_audio(c, max_seconds=None) for c in sorted(DEV.glob("*.wav"))[:2]]
    anims = [rt.layers.apply(rt.animate(a), a, GestureConfig(seed=1, brows=0.0)) for a in clips]
    assert anims[0].basis is not anims[1].basis and anims[0].basis.shape == anims[1].basis.shape
    gltf._STATIC_CACHE.clear()
    first = gltf.write_glb(anims[0])
    assert len(gltf._STATIC_CACHE) == 1
    warm = gltf.write_glb(anims[1])
    assert len(gltf._STATIC_CACHE) == 1  # the second clip hit the first one's entry
    gltf._STATIC_CACHE.clear()
    assert gltf.write_glb(anims[1]) == warm and gltf.write_glb(anims[0]) == first and first != warm
    # another basis of the same shape and names is not taken for it
    other = anims[1].basis.copy()
    other[-1] *= 2.0
    from dataclasses import replace

    changed = gltf.write_glb(replace(anims[1], basis=other))
    assert changed != warm and len(gltf._STATIC_CACHE) == 1


def test_the_face_benchmark_reads_the_blinks_and_pauses_from_the_tracks(dev_audio):
    from benchmarks.face import blink_starts, brow_raises, pauses_of, saccades

    a = dev_audio[: 40 * SR]
    g = gestures_for(a, FPS, frames_of(a), GestureConfig(seed=2))
    found = blink_starts(g.channel("eyeBlinkLeft"))
    assert len(found) == len(g.blinks) >= 8
    assert np.abs(found - np.array([b.frame for b in g.blinks])).max() <= 1
    assert len(brow_raises(g.channel("browInnerUp"))) >= 5 and len(saccades(g.gaze)) >= 20
    phones = [("SIL", 0.0, 0.1), ("SIL", 0.1, 0.3), ("AH", 0.3, 0.5), ("SIL", 0.5, 0.6), ("M", 0.6, 0.7)]
    assert pauses_of(phones) == [(0.0, 0.3)]  # adjacent silences merge; 100 ms is no pause
