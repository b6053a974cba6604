"""`GET /v1/stream` through a real uvicorn server and a real WebSocket client (websockets), on the shipped
model: the protocol, chunking, auth and isolation, malformed input, disconnects and timeouts."""

from __future__ import annotations

import contextlib
import json
import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from benchmarks.real_speech import load_speech_dir
from imitator.constants import num_frames_for
from imitator.runtime.inference import Runtime, StreamOptions
from support.service import KEY_A, KEY_B, auth, running_server, settings_for

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"


@pytest.fixture(scope="module")
def speech():
    return load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")[3].audio


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(
        tmp_path_factory.mktemp("stream"), EXPORT, max_streams=3, stream_idle_timeout_s=2.0, stream_slow_timeout_s=1.0
    )
    with running_server(s) as url:
        yield url


def ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def pcm(x: np.ndarray) -> bytes:
    return (np.clip(x, -1, 1) * 32767).astype("<i2").tobytes()


def start_msg(**kw) -> str:
    m = {
        "type": "start",
        "profile_id": None,
        "sample_rate": 16000,
        "encoding": "pcm_s16le",
        "outputs": ["arkit", "basis"],
        "lookahead_ms": 300,
    }
    m.update(kw)
    return json.dumps(m)


def run_stream(url, audio, chunk, key=KEY_A, token_in_message=False, **start):
    headers = {} if token_in_message else auth(key)
    extra = {"token": key} if token_in_message else {}
    with connect(ws_url(url), additional_headers=headers, max_size=None) as ws:
        ws.send(start_msg(**start, **extra))
        header = json.loads(ws.recv())
        assert header["type"] == "header", header
        data = pcm(audio)
        for i in range(0, len(data), 2 * chunk):
            ws.send(data[i : i + 2 * chunk])
        ws.send(json.dumps({"type": "end"}))
        msgs = [json.loads(m) for m in ws]
    return header, msgs


def expect_error(url, messages, code, close_code, headers=None):
    """Send `messages` (str/bytes), expect an error frame with `code`, then a close with `close_code`."""
    got = []
    try:
        with connect(ws_url(url), additional_headers=headers if headers is not None else auth(), max_size=None) as ws:
            try:
                for m in messages:
                    ws.send(m)
            except ConnectionClosed:  # the server may close before the last message goes out
                pass
            with pytest.raises(ConnectionClosed) as e:
                while True:
                    got.append(json.loads(ws.recv(timeout=30)))
    except ConnectionClosed:  # leaving the block after a non-1000 close
        pass
    errors = [g for g in got if g["type"] == "error"]
    assert errors and errors[-1]["code"] == code and errors[-1]["detail"], got
    assert e.value.rcvd is not None and e.value.rcvd.code == close_code, e.value
    return errors[-1]


def test_stream_protocol_and_frames(server, speech):
    header, msgs = run_stream(server, speech, 1600)
    assert header["fps"] == 30 and header["lookahead_ms"] == 300 and header["model_version"]
    assert len(header["names"]["arkit"]) == 52 and "jawOpen" in header["names"]["arkit"]
    assert header["names"]["basis"][:2] == ["basis_00", "basis_01"]
    frames = [m for m in msgs if m["type"] == "frames"]
    end = msgs[-1]
    assert end["type"] == "end" and msgs[:-1] == frames
    T = num_frames_for(speech.size)
    assert end["frames"] == T and end["stats"]["audio_s"] == pytest.approx(speech.size / 16000, abs=1e-3)
    starts = [f["start"] for f in frames]
    assert starts == sorted(starts) and starts[0] == 0
    t = np.concatenate([f["t"] for f in frames])
    np.testing.assert_allclose(t, np.arange(T) / 30, atol=1e-4)
    basis = np.concatenate([f["basis"] for f in frames])
    arkit = np.concatenate([f["arkit"] for f in frames])
    assert basis.shape == (T, len(header["names"]["basis"])) and arkit.shape == (T, 52)
    assert arkit.min() >= 0 and arkit.max() <= 1
    jaw = arkit[:, header["names"]["arkit"].index("jawOpen")]
    assert jaw.max() > 0.05  # the mouth moves with the speech
    # the very frames the engine makes, run directly
    st = Runtime.load(EXPORT, threads=1).open_stream(None, StreamOptions())
    heard = np.frombuffer(pcm(speech), "<i2").astype(np.float32) / 32768.0  # what the server received
    direct = st.push(heard) + st.finish()
    np.testing.assert_allclose(basis, np.concatenate([b.weights for b in direct]), atol=2e-5)


@pytest.mark.slow
def test_chunk_sizes_give_the_same_frames_over_the_wire(server, speech):
    _, ref = run_stream(server, speech, 16000, outputs=["basis"])  # 1 s chunks
    for chunk in (160, 3200):  # 10 ms, 200 ms
        _, got = run_stream(server, speech, chunk, outputs=["basis"])
        a = np.concatenate([m["basis"] for m in ref if m["type"] == "frames"])
        b = np.concatenate([m["basis"] for m in got if m["type"] == "frames"])
        np.testing.assert_allclose(a, b, atol=2e-5)


def refused_upgrade(url, headers) -> int:
    """The HTTP status of an upgrade the server refuses (no WebSocket is opened)."""
    with pytest.raises(InvalidStatus) as e:
        connect(ws_url(url), additional_headers=headers, max_size=None).close()
    return e.value.response.status_code


def test_auth_and_isolation(server, speech):
    # a bad Authorization header is refused before the upgrade: HTTP 403, whatever the start message would say
    for bad in ("Bearer nope", "Bearer  " + KEY_A, "Basic " + KEY_A, ""):
        assert refused_upgrade(server, {"Authorization": bad}) == 403, bad
    expect_error(server, [start_msg()], "unauthorized", 4401, headers={})  # no key anywhere
    expect_error(server, [start_msg(token="nope")], "unauthorized", 4401, headers={})
    header, msgs = run_stream(server, speech[:16000], 1600, token_in_message=True)  # the browser way
    assert msgs[-1]["type"] == "end"
    with httpx.Client(base_url=server, timeout=30) as c:
        pid = c.post("/v1/profiles", json={"name": "alice"}, headers=auth(KEY_A)).json()["id"]
    expect_error(server, [start_msg(profile_id=pid)], "unknown-profile", 4404, headers=auth(KEY_B))
    expect_error(server, [start_msg(profile_id="nope")], "unknown-profile", 4404)
    header, msgs = run_stream(server, speech[:16000], 1600, profile_id=pid)  # the owner may
    assert header["profile_id"] == pid and msgs[-1]["type"] == "end"


@pytest.mark.parametrize(
    "messages, code",
    [
        ([b"\x00\x01" * 100], "bad-message"),  # audio before the start message
        (["not json"], "bad-message"),
        ([json.dumps({"type": "hello"})], "bad-message"),
        ([start_msg(sample_rate=44100)], "unsupported-sample-rate"),
        ([start_msg(encoding="mp3")], "bad-start"),
        ([start_msg(outputs=["vertices"])], "bad-start"),
        ([start_msg(outputs=[])], "bad-start"),
        ([start_msg(lookahead_ms=5)], "bad-start"),
        ([start_msg(surprise=1)], "bad-start"),
        ([start_msg(), b"\x00\x01\x02"], "bad-audio"),  # half a sample
        ([start_msg(), b"\x00" * 64000], "chunk-too-large"),  # 2 s in one frame
        ([start_msg(), json.dumps({"type": "pause"})], "bad-message"),
        ([start_msg(), json.dumps({"type": "end"})], "audio-too-short"),  # nothing to animate
        ([start_msg(encoding="pcm_f32le"), np.array([np.nan] * 8, "<f4").tobytes()], "bad-audio"),
    ],
)
def test_malformed_messages_get_error_frames(server, messages, code):
    expect_error(server, messages, code, 1008)
    assert httpx.get(server + "/healthz", timeout=10).status_code == 200


def active_streams(url) -> float:
    text = httpx.get(url + "/metrics", timeout=10).text
    return float(re.search(r"^imitator_streams_active (\S+)$", text, re.M).group(1))


def test_disconnect_mid_stream_frees_the_stream(server, speech):
    for _ in range(4):  # more than max_streams: each must be given back
        try:
            with connect(ws_url(server), additional_headers=auth(), max_size=None) as ws:
                ws.send(start_msg())
                assert json.loads(ws.recv())["type"] == "header"
                ws.send(pcm(speech[:8000]))
                ws.socket.close()  # gone without a close handshake
        except (ConnectionClosed, OSError):
            pass
    deadline = time.time() + 20
    while active_streams(server) != 0 and time.time() < deadline:
        time.sleep(0.1)
    assert active_streams(server) == 0
    header, msgs = run_stream(server, speech[:16000], 1600)
    assert msgs[-1]["type"] == "end"


@pytest.mark.slow
def test_busy_idle_and_slow_streams(server, speech):
    with contextlib.ExitStack() as held:
        for _ in range(3):  # max_streams = 3
            ws = held.enter_context(connect(ws_url(server), additional_headers=auth(), max_size=None))
            ws.send(start_msg())
            assert json.loads(ws.recv())["type"] == "header"
        expect_error(server, [start_msg()], "busy", 1013)
    # no message for stream_idle_timeout_s (2 s)
    t0 = time.time()
    expect_error(server, [start_msg(), pcm(speech[:1600])], "timeout", 1008)
    assert 1.5 < time.time() - t0 < 15
    # audio trickling in: 10 ms every 0.25 s falls behind real time by more than 1 s
    got = []
    with connect(ws_url(server), additional_headers=auth(), max_size=None) as ws:
        ws.send(start_msg())
        ws.recv()
        try:
            for i in range(40):
                ws.send(pcm(speech[i * 160 : (i + 1) * 160]))
                time.sleep(0.25)
        except ConnectionClosed:
            pass
        try:
            while True:
                got.append(json.loads(ws.recv(timeout=10)))
        except ConnectionClosed:
            pass
    assert [g["code"] for g in got if g["type"] == "error"] == ["too-slow"]
    assert ws.close_code == 1008
    deadline = time.time() + 10
    while active_streams(server) != 0 and time.time() < deadline:
        time.sleep(0.1)
    assert active_streams(server) == 0


def test_the_example_client_streams_at_the_setting_closest_to_offline(server, speech):
    """examples/stream_wav.py's client at 700 ms lookahead and 500 ms blocks (the setting that meets the
    offline-match targets, docs/streaming.md): the header says so, and every frame comes back once, in order."""
    import asyncio
    import importlib.util

    spec = importlib.util.spec_from_file_location("stream_wav", ROOT / "examples" / "stream_wav.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    r = asyncio.run(
        example.stream_file(
            ws_url(server), KEY_A, speech, chunk_ms=100, speed=0.0, lookahead_ms=700, block_ms=500, quiet=True
        )
    )
    assert r["header"]["lookahead_ms"] == 700 and r["header"]["block_frames"] == 15
    starts = [m["start"] for m in r["frames"]]
    assert starts == list(range(0, num_frames_for(speech.size), 15))
    assert r["end"]["frames"] == num_frames_for(speech.size)


@pytest.mark.slow
def test_a_model_without_the_streaming_encoder_says_how_to_make_it(tmp_path, speech):
    """A model directory whose set-up skipped whisper_stream.onnx: streams are refused with the command that
    writes it (1013), and the request/response API still animates."""
    model = tmp_path / "model"
    model.mkdir()
    for f in EXPORT.iterdir():
        if f.name != "whisper_stream.onnx":
            (model / f.name).symlink_to(f)
    with running_server(settings_for(tmp_path / "data", model)) as url:
        err = expect_error(url, [start_msg()], "model-not-loaded", 1013)
        assert "imitator.export.whisper" in err["detail"], err
        r = httpx.post(
            url + "/v1/animations",
            headers=auth(),
            data={"format": "npz"},
            files={"audio": ("a.wav", _wav_bytes(speech[:16000]), "audio/wav")},
            timeout=60,
        )
        assert r.status_code == 201 and r.json()["frames"] == 30, r.text


def _wav_bytes(x: np.ndarray) -> bytes:
    import io

    import soundfile as sf

    buf = io.BytesIO()
    sf.write(buf, x, 16000, format="WAV", subtype="PCM_16")
    return buf.getvalue()


def test_binary_f16_frames_round_trip():
    """The documented little-endian layout: header fields and float16 rows come back as they went in."""
    import struct

    from imitator.service.streams import F16_HEADER, decode_f16, encode_f16

    rng = np.random.default_rng(0)
    arkit, basis = rng.uniform(0, 1, (15, 52)), rng.normal(0, 2, (15, 64))
    data = encode_f16(45, 2.2125, arkit, basis)
    assert len(data) == 20 + 2 * 15 * (52 + 64) and F16_HEADER.size == 20
    magic, version, flags, n, start, audio_s, a, k = struct.unpack_from("<4sBBHIfHH", data)
    assert (magic, version, flags, n, start, a, k) == (b"IMF1", 1, 3, 15, 45, 52, 64)
    assert audio_s == pytest.approx(2.2125, abs=1e-6)
    first = np.frombuffer(data, "<f2", 52, 20)  # row 0 of the ARKit weights, right after the header
    np.testing.assert_array_equal(first, arkit[0].astype("<f2"))
    back = decode_f16(data, fps=30)
    assert back["start"] == 45 and back["t"][0] == 1.5 and len(back["t"]) == 15
    np.testing.assert_allclose(back["arkit"], arkit, rtol=0, atol=2.5e-4)  # float16: 11 significant bits
    np.testing.assert_allclose(back["basis"], basis, rtol=1e-3, atol=1e-4)
    only = decode_f16(encode_f16(0, 0.5, None, basis[:3]))
    assert "arkit" not in only and only["basis"].shape == (3, 64)
    with pytest.raises(ValueError, match="length"):
        decode_f16(data[:-2])
    with pytest.raises(ValueError, match="layout"):
        decode_f16(b"JSON" + data[4:])


def run_stream_f16(url, audio, chunk, **start):
    from imitator.service.streams import decode_f16

    with connect(ws_url(url), additional_headers=auth(), max_size=None) as ws:
        ws.send(start_msg(frame_format="f16", **start))
        header = json.loads(ws.recv())
        assert header["type"] == "header" and header["frame_format"] == "f16", header
        data = pcm(audio)
        for i in range(0, len(data), 2 * chunk):
            ws.send(data[i : i + 2 * chunk])
        ws.send(json.dumps({"type": "end"}))
        msgs = [decode_f16(m, header["fps"]) if isinstance(m, bytes) else json.loads(m) for m in ws]
    return header, msgs


def test_f16_frames_over_the_wire_are_the_json_frames(server, speech):
    _, js = run_stream(server, speech, 1600)
    header, bins = run_stream_f16(server, speech, 1600)
    assert [m["type"] for m in bins] == [m["type"] for m in js]  # frames as binary messages, the end as JSON
    frames_j = [m for m in js if m["type"] == "frames"]
    frames_b = [m for m in bins if m["type"] == "frames"]
    assert [m["start"] for m in frames_b] == [m["start"] for m in frames_j]
    assert [m["t"] for m in frames_b] == [m["t"] for m in frames_j]
    np.testing.assert_allclose([m["audio_s"] for m in frames_b], [m["audio_s"] for m in frames_j], atol=1e-5)
    for name, tol in (("arkit", 3e-4), ("basis", 5e-3)):
        np.testing.assert_allclose(
            np.concatenate([m[name] for m in frames_b]), np.concatenate([m[name] for m in frames_j]), atol=tol
        )
    assert bins[-1]["type"] == "end" and bins[-1]["frames"] == js[-1]["frames"]
    expect_error(server, [start_msg(frame_format="msgpack")], "bad-start", 1008)


def test_concurrent_streams_are_batched_get_their_own_phases_and_their_engine_frames(server, speech):
    """Three streams at once (max_streams = 3) at 500 ms blocks: the server spreads their block phases, batches
    their blocks, and each stream's frames are what the engine gives that audio on that grid alone."""
    import threading

    audios = [speech, speech[::-1].copy(), 0.5 * speech]
    results: list = [None] * 3

    def go(i):
        results[i] = run_stream(server, audios[i], 1600, lookahead_ms=700, block_ms=500, outputs=["basis"])

    threads = [threading.Thread(target=go, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
        time.sleep(0.05)
    for t in threads:
        t.join(120)
    phases = [h["block_phase_frames"] for h, _ in results]
    # phases are picked by when blocks fall due (streams 50 ms apart): not all on one grid, each a 100 ms step
    assert len(set(phases)) >= 2 and all(p in (0, 3, 6, 9, 12) for p in phases), phases
    batched = []
    runtime = Runtime.load(EXPORT, threads=1)
    for (header, msgs), audio in zip(results, audios, strict=True):
        frames = [m for m in msgs if m["type"] == "frames"]
        phase = header["block_phase_frames"]
        starts = [f["start"] for f in frames]
        assert starts == ([0] if phase else []) + list(range(phase, num_frames_for(audio.size), 15))
        st = runtime.open_stream(None, StreamOptions(lookahead_ms=700, block_frames=15, phase_frames=phase))
        heard = np.frombuffer(pcm(audio), "<i2").astype(np.float32) / 32768.0
        direct = st.push(heard) + st.finish()
        np.testing.assert_allclose(
            np.concatenate([f["basis"] for f in frames]), np.concatenate([b.weights for b in direct]), atol=2e-5
        )
        stats = msgs[-1]["stats"]
        assert stats["cpu_ms"] > 0 and stats["cpu_ms_per_audio_s"] > 0
        batched.append(max(int(k) for k in stats["batch_streams"]))
    # all three sent 100 ms chunks together: some of their messages were computed in one batch
    assert max(batched) >= 2, [m[-1]["stats"] for _, m in results]


def test_streams_starting_together_get_spread_phases():
    """Phases are chosen and held under one lock: five streams claiming at once at 500 ms blocks get the five
    100 ms phases; a lone stream gets 0 (the default grid); a released phase is free again."""
    from imitator.service.streams import StreamHub

    hub = StreamHub(1)
    try:
        tokens = [object() for _ in range(5)]
        phases = [hub.claim_phase(t, 15, 30, 700) for t in tokens]
        assert phases[0] == 0 and sorted(phases) == [0, 3, 6, 9, 12], phases
        assert hub.claim_phase(object(), 3, 30, 300) == 0  # another block period: its own circle
        for t in tokens[1:]:
            hub.release_phase(t)
        assert hub.claim_phase(object(), 15, 30, 700) != 0  # the first one still holds phase 0
        hub.release_phase(tokens[0])
    finally:
        hub.close()
