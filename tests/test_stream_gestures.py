"""The living face on the stream: a start message's `gestures` / `emotion` give frames whose blinks, brows, gaze
channels and head pose are the offline layer's (the same seed and audio; the lookahead bounds what a frame may
know, the offline default's 300 ms here), a stream that asks for nothing is today's stream, and bad values close
the stream with 1008 naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.assets import default_model_dir
from imitator.face.arkit import ARKIT_NAMES
from imitator.face.emotion import emotion_weights
from imitator.face.gestures import GestureConfig, gestures_for
from imitator.runtime.blendshapes import ArkitSolver
from imitator.runtime.inference import Runtime
from imitator.runtime.living import emotion_from_field
from imitator.service.streams import LiveStream, StartMessage, StreamError, parse_start
from support.service import running_server, settings_for

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
SR, FPS = 16000, 30
EYE = [ARKIT_NAMES.index(n) for n in ("eyeBlinkLeft", "eyeBlinkRight", "browInnerUp", "browOuterUpLeft")]


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load(default_model_dir(), threads=1)


@pytest.fixture(scope="module")
def speech():
    clips = load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")
    return np.concatenate([c.audio for c in clips[:4]])  # ~17 s, with the clips' own pauses


def stream_frames(runtime, audio, chunk=1600, **fields):
    start = StartMessage(type="start", outputs=["arkit", "basis"], **fields)
    live = LiveStream(runtime, ArkitSolver(), None, start, 120.0)
    msgs = []
    for k in range(0, len(audio), chunk):
        msgs += live.push(audio[k : k + chunk])
    msgs += live.finish()
    return live, msgs


def stacked(msgs, key):
    return np.concatenate([np.asarray(m[key], np.float64) for m in msgs]) if msgs else np.zeros((0, 0))


def test_the_streams_gestures_are_the_offline_ones(runtime, speech):
    live, msgs = stream_frames(runtime, speech, gestures={"seed": 3})
    starts = [m["start"] for m in msgs]
    assert starts == sorted(starts) and starts[0] == 0  # in order, none lost to the hold-back
    T = sum(len(m["t"]) for m in msgs)
    assert T == starts[-1] + len(msgs[-1]["t"])
    off = gestures_for(speech, FPS, T, GestureConfig(seed=3))
    assert len(off.blinks) >= 4
    assert [b.frame for b in live.face.blinks] == [b.frame for b in off.blinks]
    head = stacked(msgs, "head")
    assert head.shape == (T, 3) and np.abs(head - off.head_pose).max() <= 5e-4 + 1e-6  # 3 decimals
    names = live.names()
    assert names["head"] == ["yaw", "pitch", "roll"]
    basis = stacked(msgs, "basis")
    K = runtime.animator.motion_for(None).basis.shape[0]
    assert basis.shape[1] == len(names["basis"]) and names["basis"][K:] == live.face.channel_names
    for j, name in enumerate(live.face.channel_names):  # the layer's channels as the offline layer has them
        assert np.abs(basis[:, K + j] - off.channel(name)).max() <= 5e-6 + 1e-7, name
    arkit = stacked(msgs, "arkit")
    assert np.abs(arkit[:, EYE] - np.clip(off.arkit[:, EYE], 0, 1)).max() <= 5e-5 + 1e-7
    closed = arkit[:, ARKIT_NAMES.index("eyeBlinkLeft")] > 0.95
    assert closed.sum() >= 2 * len(off.blinks)  # each blink closes the lids for frames


def test_a_short_lookahead_gives_the_offline_layer_with_that_lookahead(runtime, speech):
    a = speech[: 8 * SR]
    live, msgs = stream_frames(runtime, a, chunk=800, lookahead_ms=100, gestures={"seed": 1})
    T = sum(len(m["t"]) for m in msgs)
    same = gestures_for(a, FPS, T, GestureConfig(seed=1, lookahead_frames=3))
    assert [b.frame for b in live.face.blinks] == [b.frame for b in same.blinks]
    assert np.abs(stacked(msgs, "head") - same.head_pose).max() <= 5e-4 + 1e-6


def test_emotion_only_and_off_and_nothing(runtime, speech):
    a = speech[: 5 * SR]
    _, plain = stream_frames(runtime, a)
    live_off, off = stream_frames(runtime, a, gestures="off", emotion="neutral")
    assert live_off.face is None and off == plain  # asking for nothing (or off) is today's stream
    assert all("head" not in m for m in plain)
    live, joy = stream_frames(runtime, a, gestures=False, emotion="joy:1")
    assert all("head" not in m for m in joy) and len(joy) == len(plain)
    smile = ARKIT_NAMES.index("mouthSmileLeft")
    T = sum(len(m["t"]) for m in joy)
    want = emotion_weights(emotion_from_field("joy:1"), T, FPS)[:, smile]
    got = stacked(joy, "basis")[:, -len(live.face.channels) :][:, live.face.channels.index(smile)]
    assert np.abs(got - want).max() <= 5e-6 + 1e-7 and want.min() > 0.3
    assert stacked(joy, "arkit")[:, smile].mean() > stacked(plain, "arkit")[:, smile].mean() + 0.2


@pytest.mark.parametrize(
    "fields, code, where",
    [
        ({"gestures": {"head": 7}}, "invalid-gestures", "gestures.head"),
        ({"gestures": {"seed": -1}}, "invalid-gestures", "gestures.seed"),
        ({"gestures": {"wobble": 1}}, "invalid-gestures", "gestures.wobble"),
        ({"gestures": 12}, "invalid-gestures", "gestures"),
        ({"emotion": "joy:2"}, "invalid-emotion", "emotion.intensity"),
        ({"emotion": "glee"}, "invalid-emotion", "emotion"),
        (
            {"emotion": [{"t": 1.0, "emotion": "joy"}, {"t": 0.5, "emotion": "anger"}]},
            "invalid-emotion",
            "emotion[1].t",
        ),
    ],
)
def test_bad_values_end_the_start_naming_the_field(fields, code, where):
    with pytest.raises(StreamError) as e:
        parse_start(json.dumps({"type": "start", **fields}))
    assert e.value.code == code and e.value.close_code == 1008
    assert e.value.detail.startswith(f"start message: {where}"), e.value.detail


def test_over_the_wire(tmp_path, speech):
    """The real server: the header names the head, frames carry it, and a bad value is an error frame + 1008."""
    from test_stream_service import expect_error, run_stream, start_msg

    a = speech[: 6 * SR]
    with running_server(settings_for(tmp_path / "data", EXPORT)) as url:
        header, msgs = run_stream(url, a, 1600, gestures={"seed": 3})
        frames = [m for m in msgs if m["type"] == "frames"]
        assert header["names"]["head"] == ["yaw", "pitch", "roll"] and msgs[-1]["type"] == "end"
        T = sum(len(m["t"]) for m in frames)
        heard = (np.clip(a, -1, 1) * 32767).astype("<i2").astype(np.float32) / 32768.0  # what pcm_s16le carried
        off = gestures_for(heard, FPS, T, GestureConfig(seed=3))
        assert np.abs(stacked(frames, "head") - off.head_pose).max() <= 5e-4 + 1e-6
        blink = stacked(frames, "arkit")[:, ARKIT_NAMES.index("eyeBlinkLeft")]
        assert np.abs(blink - off.channel("eyeBlinkLeft")).max() <= 5e-5 + 1e-7
        err = expect_error(url, [start_msg(gestures={"blink_rate": 9})], "invalid-gestures", 1008)
        assert err["detail"].startswith("start message: gestures.blink_rate")
        expect_error(url, [start_msg(gestures="on", frame_format="f16")], "bad-start", 1008)
