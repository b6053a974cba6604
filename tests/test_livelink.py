"""`imitator livelink`: Live Link Face UDP packets from a live stream, decoded on 127.0.0.1 by pylivelinkface
(someone else's decoder of the protocol), against the real server and the in-process stream."""

from __future__ import annotations

import asyncio
import datetime
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.client import livelink_packet as llp
from imitator.client.livelink import LiveLinkTarget, frames_since_midnight, open_stream, parse_target, send_stream
from imitator.constants import num_frames_for
from imitator.face.arkit import LIVE_LINK_EXTRA
from imitator.face.gestures import HALF_IPD_M, VERGENCE_DISTANCE_M, GestureConfig, gestures_for
from imitator.runtime.formats import livelink_csv, livelink_rotations
from support.service import KEY_A, running_server, settings_for

pylivelinkface = pytest.importorskip("pylivelinkface")
from pylivelinkface import FaceBlendShape, PyLiveLinkFace  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"


@pytest.fixture(scope="module")
def speech():
    return load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")[3].audio[: 3 * 16000]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(settings_for(tmp_path_factory.mktemp("livelink"), EXPORT)) as url:
        yield url


class Receiver:
    """UDP on 127.0.0.1: every datagram and when it came."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.packets: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.packets.append((time.perf_counter(), data))

    def close(self) -> list:
        time.sleep(0.2)  # the last datagrams on loopback
        self._stop.set()
        self._thread.join(5)
        self.sock.close()
        return [(t, PyLiveLinkFace.decode(d)) for t, d in self.packets]


class Recording:
    """Wraps an entered stream: the frames it gave, for comparing with the packets."""

    def __init__(self, stream):
        self.stream, self.frames = stream, []
        self.header, self.log = stream.header, stream.log

    async def __aiter_impl(self):
        async for f in self.stream:
            self.frames.append(f)
            yield f

    def __aiter__(self):
        return self.__aiter_impl()


def run_bridge(audio, target, url=None, **kw):
    async def go():
        async with open_stream(audio, url, KEY_A, **kw) as s:
            rec = Recording(s)
            stats = await send_stream(rec, target)
        return stats, rec

    return asyncio.run(go())


def rotations_of(face) -> np.ndarray:
    """A decoded packet's 9 rotation slots (HeadYaw .. RightEyeRoll)."""
    return np.array([face.get_blendshape(FaceBlendShape[r]) for r in llp.ROTATIONS], np.float64)


def eye_rotations_from_looks(frame, names) -> np.ndarray:
    """Live Link's [LeftEyeYaw, LeftEyePitch, RightEyeYaw, RightEyePitch] in radians from a frame's eyeLook weights,
    written out from docs/gestures.md: gaze yaw = (out - in) x 30 deg for the left eye, (in - out) x 30 deg for the
    right (ours positive towards the subject's left), pitch = (up - down) x 25 deg (ours positive up); Live Link's
    yaw and eye pitch are minus ours."""
    w = {n.lower(): float(v) for n, v in zip(names, frame.arkit, strict=True)}
    yaw_l = (w["eyelookoutleft"] - w["eyelookinleft"]) * 30
    yaw_r = (w["eyelookinright"] - w["eyelookoutright"]) * 30
    pitch_l = (w["eyelookupleft"] - w["eyelookdownleft"]) * 25
    pitch_r = (w["eyelookupright"] - w["eyelookdownright"]) * 25
    return -np.radians([yaw_l, pitch_l, yaw_r, pitch_r])


def test_packet_layout_decodes_with_pylivelinkface():
    # our slot names are the third-party decoder's, in the same order; the rotations are the CSV's columns
    assert list(llp.SLOTS) == [e.name for e in sorted(FaceBlendShape, key=lambda e: e.value)]
    assert llp.ROTATIONS == LIVE_LINK_EXTRA
    values = np.linspace(0, 1, 61, dtype=np.float32)
    dev = llp.new_device_id()
    data = llp.encode(dev, "MetaHuman Face", llp.FrameTime(123456, 30), values)
    ok, face = PyLiveLinkFace.decode(data)
    assert ok and face.name == "MetaHuman Face" and face.uuid == "$" + dev
    assert face.fps == 30 and face._frames == 123456 and face._denominator == 1 and face._version == 6
    np.testing.assert_array_equal(np.asarray(face._blend_shapes, np.float32), values)
    assert face.get_blendshape(FaceBlendShape.JawOpen) == pytest.approx(values[17])
    # ARKit camelCase names land in their PascalCase slots; unknown names are dropped
    slots = llp.slot_map(["jawOpen", "mouthClose", "somethingElse"])
    out = llp.to_slots(np.array([0.7, 0.2, 0.9]), slots)
    assert out[FaceBlendShape.JawOpen.value] == pytest.approx(0.7)
    assert out[FaceBlendShape.MouthClose.value] == pytest.approx(0.2) and out.sum() == pytest.approx(0.9)
    with pytest.raises(ValueError):
        llp.encode("short-id", "S", llp.FrameTime(0, 30), values)
    with pytest.raises(ValueError):
        llp.encode(dev, "S", llp.FrameTime(0, 30), values[:52])
    assert parse_target("10.0.0.5:7000") == ("10.0.0.5", 7000) and parse_target("host") == ("host", 11111)
    assert parse_target("[::1]:9000") == ("::1", 9000)
    with pytest.raises(ValueError):
        LiveLinkTarget(port=0)


@pytest.mark.slow
def test_bridge_over_the_server_sends_each_frame_as_a_packet(server, speech):
    rx = Receiver()
    wall_before = frames_since_midnight(30)
    stats, rec = run_bridge(
        speech, LiveLinkTarget("127.0.0.1", rx.port, "ImitatorTest"), url=server, chunk_ms=20, speed=1.0
    )
    got = rx.close()
    T = num_frames_for(speech.size)
    assert len(rec.frames) == T and stats.packets == T and len(got) == T
    names = rec.header.names["arkit"]
    for (_, (ok, face)), frame in zip(got, rec.frames, strict=True):
        assert ok and face.name == "ImitatorTest" and face.fps == 30 and face._denominator == 1
        for name in ("JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthSmileLeft", "EyeBlinkLeft"):
            want = frame.arkit[[n.lower() for n in names].index(name.lower())]
            assert face.get_blendshape(FaceBlendShape[name]) == pytest.approx(float(want), abs=1e-6)
        # gestures are on by default: the head slots are the frame's `head` through the Live Link CSV's conversion
        rot = rotations_of(face)
        want = livelink_rotations(np.asarray(frame.values["head"], np.float64)[None], None, 1)[0]
        np.testing.assert_allclose(rot[:3], want[:3], atol=1e-6)
        # and the eyes are the frame's eyeLook channels, read back by docs/gestures.md's mapping; no eye roll
        np.testing.assert_allclose(rot[[3, 4, 6, 7]], eye_rotations_from_looks(frame, names), atol=1e-6)
        assert rot[5] == 0.0 and rot[8] == 0.0
    jaw = np.array([f.get_blendshape(FaceBlendShape.JawOpen) for _, (_, f) in got])
    assert jaw.max() > 0.05  # the mouth moves
    rot = np.array([rotations_of(f) for _, (_, f) in got])
    head_deg = np.degrees(rot[:, :3])
    assert np.ptp(head_deg, axis=0).min() > 0.1, np.ptp(head_deg, axis=0)  # yaw, pitch and roll all move
    assert np.abs(head_deg).max() < 20  # degrees sent as radians would be 57x this
    w = {n.lower(): np.array([fr.arkit[i] for fr in rec.frames]) for i, n in enumerate(names)}
    # Live Link's signs, as its own takes show them (docs/gestures.md): an eye turned towards the subject's left
    # (left eye out, right eye in) has a negative yaw, an eye looking down a positive pitch
    left = w["eyelookoutleft"] - w["eyelookinleft"]
    down = w["eyelookdownleft"] - w["eyelookupleft"]
    assert (np.abs(left) > 0.02).any() and (np.abs(down) > 0.02).any()
    assert (np.sign(rot[np.abs(left) > 0.02, 3]) == -np.sign(left[np.abs(left) > 0.02])).all()
    assert (np.sign(rot[np.abs(down) > 0.02, 4]) == np.sign(down[np.abs(down) > 0.02])).all()
    # the eyes converge on a point 1 m away: the left eye turned towards the subject's right, the right eye left
    verge = np.degrees(np.arctan2(HALF_IPD_M, VERGENCE_DISTANCE_M))
    np.testing.assert_allclose(np.degrees(rot[:, 3] - rot[:, 6]), 2 * verge, atol=0.004)
    # timecodes: consecutive frames from the time of day the first packet left
    numbers = np.array([f._frames for _, (_, f) in got])
    np.testing.assert_array_equal(np.diff(numbers), 1)
    assert wall_before <= numbers[0] <= wall_before + 30 * 5 or datetime.datetime.now().hour == 0
    # paced at the frame rate: packets 1/30 s apart, not in bursts of a block
    arrivals = np.array([t for t, _ in got])
    assert np.median(np.diff(arrivals)) == pytest.approx(1 / 30, rel=0.15)
    assert arrivals[-1] - arrivals[0] == pytest.approx((T - 1) / 30, abs=0.25)
    # audio to packet: the 300 ms lookahead and up to one 100 ms block, plus compute
    lat = np.asarray(stats.latency_ms)
    assert lat.size == T and np.percentile(lat, 50) < 300 + 100 + 150, stats.summary()


@pytest.mark.slow  # 4 s; make test runs it
def test_in_process_bridge_matches_the_server_and_resamples_to_60fps(server, speech):
    clip = speech[: int(1.5 * 16000)]
    rx = Receiver()
    _, served = run_bridge(clip, LiveLinkTarget("127.0.0.1", rx.port), url=server, speed=0)
    rx.close()
    rx = Receiver()
    stats, local = run_bridge(clip, LiveLinkTarget("127.0.0.1", rx.port, fps=60), speed=0)
    got = rx.close()
    a = np.stack([f.arkit for f in served.frames])
    b = np.stack([f.arkit for f in local.frames])
    np.testing.assert_allclose(a, b, atol=2e-4)  # the same engine; the server rounds to 4 decimals
    T = len(local.frames)
    assert stats.packets == len(got) == 2 * T - 1 and all(f.fps == 60 for _, (_, f) in got)
    jaw = np.array([f.get_blendshape(FaceBlendShape.JawOpen) for _, (_, f) in got])
    k = [n.lower() for n in local.header.names["arkit"]].index("jawopen")
    np.testing.assert_allclose(jaw[::2], b[:, k], atol=1e-6)  # the frames themselves
    np.testing.assert_allclose(jaw[1::2], (b[:-1, k] + b[1:, k]) / 2, atol=1e-6)  # and halfway between
    arrivals = np.array([t for t, _ in got])
    assert np.median(np.diff(arrivals)) == pytest.approx(1 / 60, rel=0.2)


def test_the_packets_rotations_are_the_livelink_csvs(speech):
    """In process: the bridge's head and eye rotations equal `format=livelink`'s columns for the offline gestures
    of the same audio and seed (the stream's gestures are the offline ones at 300 ms; the head comes rounded to
    3 decimals of a degree and the eyeLook weights to 4, i.e. 0.0015 deg of gaze)."""
    clip = speech[: 2 * 16000]
    rx = Receiver()
    _, rec = run_bridge(clip, LiveLinkTarget("127.0.0.1", rx.port), speed=0, seed=5)
    got = rx.close()
    T = len(rec.frames)
    assert len(got) == T == num_frames_for(clip.size)
    heard = (np.clip(clip, -1, 1) * 32767).astype("<i2").astype(np.float32) / 32768.0  # what the stream heard
    off = gestures_for(heard, 30, T, GestureConfig(seed=5))
    csv = livelink_csv(np.zeros((T, 52), np.float32), 30, off.head_pose, off.gaze).splitlines()
    columns = csv[0].split(",")
    want = np.array([[float(v) for v in row.split(",")[columns.index("HeadYaw") :]] for row in csv[1:]])
    sent = np.array([rotations_of(f) for _, (_, f) in got])
    assert np.abs(want[:, :3]).max() > 0.005 and np.abs(want[:, [3, 4, 6, 7]]).max() > 0.02  # they move
    np.testing.assert_allclose(sent[:, :3], want[:, :3], atol=np.radians(5e-4) + 1e-6)
    np.testing.assert_allclose(sent[:, 3:], want[:, 3:], atol=np.radians(0.0016) + 1e-6)


def test_no_gestures_sends_zero_rotations_and_a_speech_only_stream(server, speech):
    clip = speech[:16000]
    rx = Receiver()
    _, rec = run_bridge(clip, LiveLinkTarget("127.0.0.1", rx.port), url=server, speed=0, gestures=False)
    got = rx.close()
    assert len(got) == len(rec.frames) == num_frames_for(clip.size)
    assert "head" not in rec.header.names and all("head" not in f.values for f in rec.frames)
    assert all(rotations_of(f).tolist() == [0.0] * 9 for _, (_, f) in got)
    names = [n.lower() for n in rec.header.names["arkit"]]
    assert all(f.arkit[names.index("eyeblinkleft")] == 0.0 for f in rec.frames)  # no gesture layer at all


@pytest.mark.slow
def test_cli_streams_stdin_pcm(speech, tmp_path):
    import typer
    from typer.testing import CliRunner

    from imitator.client.livelink import register

    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # a second command keeps typer's subcommand layout
    clip = speech[:16000]
    pcm = (np.clip(clip, -1, 1) * 32767).astype("<i2").tobytes()
    rx = Receiver()
    r = CliRunner().invoke(app, ["livelink", "-", "--target", f"127.0.0.1:{rx.port}", "--subject", "Piped"], input=pcm)
    got = rx.close()
    assert r.exit_code == 0, r.output
    assert len(got) == num_frames_for(clip.size) and {f.name for _, (_, f) in got} == {"Piped"}
    assert "packets" in r.output
    assert np.abs([rotations_of(f)[:3] for _, (_, f) in got]).max() > 0  # gestures by default: the head moves
    rx = Receiver()
    r = CliRunner().invoke(
        app, ["livelink", "-", "--target", f"127.0.0.1:{rx.port}", "--no-gestures", "--emotion", "joy:0.5"], input=pcm
    )
    got = rx.close()
    assert r.exit_code == 0, r.output
    assert len(got) == num_frames_for(clip.size) and all(not rotations_of(f).any() for _, (_, f) in got)
    smile = np.array([f.get_blendshape(FaceBlendShape.MouthSmileLeft) for _, (_, f) in got])
    assert smile.max() > 0.1  # the emotion reached the stream
    r = CliRunner().invoke(app, ["livelink", "--target", "127.0.0.1:1"])
    assert r.exit_code != 0 and "one of them" in r.output
    r = CliRunner().invoke(app, ["livelink", "-", "--target", "127.0.0.1:1", "--emotion", "joy:7"], input=pcm)
    assert r.exit_code == 2 and "emotion" in r.output and "intensity" in r.output.lower(), r.output


def test_microphone_without_portaudio_is_a_clear_error():
    try:
        import sounddevice  # noqa: F401

        pytest.skip("sounddevice works here; no microphone in the test")
    except (ImportError, OSError):
        pass
    from imitator.client.livelink import microphone_chunks

    async def first():
        async for c in microphone_chunks():
            return c

    with pytest.raises(RuntimeError, match="sounddevice"):
        asyncio.run(first())
