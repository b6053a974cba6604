"""`imitator.client` against the real server on the shipped model: typed results per format, problem+json
errors, retries honouring Retry-After, enrol() with progress, and the async stream of frames."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.client import (
    ApiError,
    ArkitAnimation,
    AsyncClient,
    Character,
    Client,
    LiveLinkTable,
    RetryPolicy,
    StreamError,
    VisemeAnimation,
)
from imitator.client.retry import parse_retry_after
from imitator.client.stream import frames_from_message
from imitator.constants import num_frames_for
from imitator.runtime.animator import Animator
from imitator.runtime.glb_io import pack_glb, unpack_glb
from imitator.runtime.streaming import AnimationStream
from support.service import KEY_A, KEY_B, clip_npz, running_server, settings_for, wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
V = 468


@pytest.fixture(scope="module")
def speech():
    return load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")[3].audio[: 3 * 16000]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(
        tmp_path_factory.mktemp("client"), EXPORT, test_enrolment_pipeline="support.service:copy_generic_pipeline"
    )
    with running_server(s) as url:
        yield url


def test_animate_returns_each_format_parsed(server, speech):
    T = num_frames_for(speech.size)
    with Client(server, KEY_A) as c:
        r = c.animate(speech, format="arkit")
        arkit = r.output
        assert isinstance(arkit, ArkitAnimation) and r.animation.format == "arkit" and r.animation.frames == T
        assert len(arkit.names) == 52 and arkit.fps == 30 and arkit.frames.shape == (T, 52)
        assert arkit.frames.dtype == np.float32 and 0 <= arkit.frames.min() and arkit.frames.max() <= 1
        assert arkit.weight("JAWOPEN").max() > 0.05 and len(arkit.timecodes) == T
        npz = c.animate(speech, format="npz").output
        assert npz["vertices"].shape == (T, V, 3) and np.isfinite(npz["vertices"]).all()
        glb = c.animate(speech, format="glb", targets="arkit").output
        assert isinstance(glb, bytes) and glb[:4] == b"glTF"
        ll = c.animate(speech, format="livelink").output
        assert isinstance(ll, LiveLinkTable) and ll.values.shape == (T, 61) and ll.names[17] == "JawOpen"
        np.testing.assert_allclose(ll.values[:, 17], arkit.weight("jawOpen"), atol=2e-5)
        vis = c.animate(speech, format="visemes").output
        assert isinstance(vis, VisemeAnimation) and vis.frames.shape == (T, 15) and vis.segments
        phones = c.animate(speech, format="phones").output
        assert isinstance(phones, dict)
        # the stored animation and its file
        again = c.get_animation(r.animation.id)
        assert again == r.animation and c.download(again) == r.data
        c.delete_animation(r.animation.id)
        with pytest.raises(ApiError) as e:
            c.get_animation(r.animation.id)
        assert e.value.status == 404 and e.value.slug == "not-found"


def test_errors_are_typed_problems(server, speech):
    with Client(server, KEY_A) as c:
        with pytest.raises(ApiError) as e:
            c.animate(speech, profile_id="nope")
        err = e.value
        assert err.status == 404 and err.type == "urn:imitator:problem:unknown-profile" and err.title and err.detail
        with pytest.raises(ApiError) as e:
            c.animate(np.zeros(16000, np.float32))
        assert e.value.status == 422 and e.value.slug == "silent-audio"
        with pytest.raises(ValueError):
            c.animate(speech, format="mp4")
    with Client(server, "wrong-key") as c, pytest.raises(ApiError) as e:
        c.list_profiles()
    assert e.value.status == 401 and e.value.slug == "unauthorized"


def test_retries_follow_retry_after_within_bounds(tmp_path, speech):
    # a server whose model directory is missing answers 503 model-not-loaded with Retry-After: 30
    s = settings_for(tmp_path, tmp_path / "no-model")
    waits = []
    with (
        running_server(s) as url,
        Client(url, KEY_A, retry=RetryPolicy(retries=2, max_wait_s=0.05), sleep=waits.append) as c,
    ):
        with pytest.raises(ApiError) as e:
            c.animate(speech)
    assert e.value.status == 503 and e.value.slug == "model-not-loaded" and e.value.retry_after == "30"
    assert waits == [0.05, 0.05]  # Retry-After 30 s, capped at max_wait_s; 2 retries
    p = RetryPolicy(backoff_s=0.5, max_wait_s=10)
    assert p.delay(0, "3") == 3 and p.delay(0, "120") == 10 and p.delay(2, None) == 2.0
    assert p.should_retry(429, 0) and p.should_retry(503, 2) and not p.should_retry(503, 3)
    assert not p.should_retry(500, 0)
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == pytest.approx(10.0)
    assert parse_retry_after("soon") is None


def test_enrol_waits_for_the_job_with_progress(server, speech):
    seen = []
    with Client(server, KEY_A) as c:
        p = c.create_profile("Ada")
        assert p.status == "generic" and p.version == 0
        # (the test pipeline copies the generic decoder: the job takes a fraction of a second)
        job = c.enrol(
            p.id,
            [clip_npz(seconds=4.0, num_vertices=V)],
            [wav_bytes(np.tile(speech, 2)[: 4 * 16000])],
            progress=seen.append,
            poll_s=0.05,
            timeout_s=180,
        )
        assert job.status == "succeeded" and job.progress == 1.0 and job.error is None
        assert seen and seen[-1] == job  # called on each change, last with the end
        progress = [j.progress for j in seen]
        assert progress == sorted(progress)
        assert len(seen) == len({(j.status, j.stage, j.progress) for j in seen})  # only on changes
        ready = c.get_profile(p.id)
        assert ready.status == "ready" and ready.version == 1 and p.id in {q.id for q in c.list_profiles()}
        r = c.animate(speech, profile_id=p.id, format="arkit")
        assert r.animation.profile_version == 1
        with pytest.raises(ApiError) as e:
            c.enrol(p.id, [b"not an npz"], [wav_bytes(speech)])
        assert e.value.status == 422
        c.delete_profile(p.id)
    with Client(server, KEY_B) as other, pytest.raises(ApiError) as e:
        other.get_profile(p.id)
    assert e.value.status == 404


def test_async_client_streams_frames_in_order(server, speech):
    async def go():
        async with AsyncClient(server, KEY_A) as c:
            offline = (await c.animate(speech, format="arkit")).output
            async with c.stream(speech, outputs=["arkit", "basis"], chunk_ms=50, speed=0) as s:
                frames = [f async for f in s]
            bare = [f async for f in c.stream(speech[:16000], speed=0)]  # no `async with`
            return offline, s, frames, bare

    offline, s, frames, bare = asyncio.run(go())
    T = num_frames_for(speech.size)
    assert s.header.fps == 30 and len(s.header.names["arkit"]) == 52 and s.end.frames == T
    assert [f.index for f in frames] == list(range(T))
    np.testing.assert_allclose([f.t for f in frames], np.arange(T) / 30, atol=1e-4)
    assert frames[0].arkit.shape == (52,) and frames[0].basis.shape == (len(s.header.names["basis"]),)
    assert all(f.latency_s is not None and f.latency_s >= 0 for f in frames)
    # the engine's own frames for the audio the server heard
    st = AnimationStream(Animator(EXPORT, threads=1))
    heard = (np.clip(speech, -1, 1) * 32767).astype("<i2").astype(np.float32) / 32768.0
    direct = np.concatenate([b.weights for b in st.push(heard) + st.finish()])
    np.testing.assert_allclose(np.stack([f.basis for f in frames]), direct, atol=2e-5)
    # a stream's ARKit weights follow the offline animation's (lookahead 300 ms: close, not equal)
    jaw = np.stack([f.arkit for f in frames])[:, list(s.header.names["arkit"]).index("jawOpen")]
    assert np.corrcoef(jaw, offline.weight("jawOpen"))[0, 1] > 0.8
    assert [f.index for f in bare] == list(range(num_frames_for(16000)))


def test_stream_errors_and_unknown_fields(server, speech):
    async def refused(**kw):
        async with AsyncClient(server, kw.pop("key", KEY_A)) as c:
            return [f async for f in c.stream(speech[:8000], speed=0, **kw)]

    with pytest.raises(StreamError) as e:  # refused before the upgrade: no WebSocket, no close code
        asyncio.run(refused(key="nope"))
    assert e.value.code == "unauthorized" and e.value.close_code is None
    assert "the server refused the key (HTTP 403)" in str(e.value), e.value
    with pytest.raises(StreamError) as e:
        asyncio.run(refused(lookahead_ms=5))
    assert e.value.code == "bad-start" and e.value.close_code == 1008
    # a newer server's extra fields: per-frame lists become values, the rest extra; nothing breaks
    msg = {
        "type": "frames",
        "start": 6,
        "t": [0.2, 0.2333],
        "audio_s": 0.5,
        "arkit": [[0.1] * 52, [0.2] * 52],
        "head": [[0.0, 0.1, 0.2], [0.0, 0.2, 0.3]],
        "note": "x",
    }
    fs = frames_from_message(msg, 1.0)
    assert [f.index for f in fs] == [6, 7] and fs[1].values["head"].tolist() == pytest.approx([0.0, 0.2, 0.3])
    assert fs[0].extra == {"note": "x"} and fs[0].arkit.shape == (52,)


# ---------------------------------------------------------------- the living face, vrma, compress, characters


def _blink(arkit) -> np.ndarray:
    return np.stack([arkit.weight("eyeBlinkLeft"), arkit.weight("eyeBlinkRight")], 1)


def test_animate_gestures_and_emotion(server, speech):
    with Client(server, KEY_A) as c:
        off = c.animate(speech, format="arkit", gestures=False)
        on = c.animate(speech, format="arkit", gestures=True)
        default = c.animate(speech, format="arkit")
        seeded = c.animate(speech, format="arkit", gestures={"seed": 7, "blink_rate": 2.0})
        joy = c.animate(speech, format="arkit", gestures=False, emotion="joy:0.8")
        keyed = c.animate(
            speech,
            format="arkit",
            gestures=False,
            emotion=[{"t": 0.0, "emotion": "joy", "intensity": 0.6}, {"t": 2.0, "emotion": "sadness"}],
        )
        with pytest.raises(ApiError) as e:
            c.animate(speech, emotion={"emotion": "rage", "intensity": 0.5})
        with pytest.raises(ApiError) as g:
            c.animate(speech, gestures={"seed": 0, "wobble": 1.0})
        with pytest.raises(TypeError):
            c.animate(speech, gestures=1)
    assert off.animation.living_face is None and not _blink(off.output).any()  # speech only: eyes untouched
    lf = on.animation.living_face
    assert lf["gestures"] is True and lf["emotion"] is False and lf["blinks"] > 0
    assert _blink(on.output).max() > 0.5  # the eyes close on a blink
    assert default.animation.living_face == lf and default.data == on.data  # on is the server's default
    assert seeded.animation.living_face["seed"] == 7 and seeded.data != on.data
    assert joy.animation.living_face["emotion"] is True and joy.animation.living_face["gestures"] is False
    assert joy.output.weight("mouthSmileLeft").mean() > off.output.weight("mouthSmileLeft").mean() + 0.05
    assert keyed.animation.living_face["emotion"] is True and keyed.data != joy.data
    err = e.value
    assert err.status == 422 and err.slug == "invalid-emotion" and "emotion.emotion" in err.detail
    assert err.errors == [{"field": "emotion.emotion", "message": err.detail}]
    assert g.value.status == 422 and g.value.slug == "invalid-gestures" and "gestures.wobble" in g.value.detail


def test_animate_vrma_and_compressed_glb(server, speech):
    with Client(server, KEY_A) as c:
        vrma = c.animate(speech, format="vrma")
        plain = c.animate(speech, format="glb", gestures=False)
        small = c.animate(speech, format="glb", gestures=False, compress=True)
        with pytest.raises(ApiError) as e:
            c.animate(speech, format="arkit", compress=True)
    assert isinstance(vrma.output, bytes) and vrma.output[:4] == b"glTF" and vrma.animation.urls["vrma"]
    doc, _ = unpack_glb(vrma.output)
    assert "VRMC_vrm_animation" in doc["extensionsUsed"]
    assert plain.output[:4] == b"glTF" and small.output[:4] == b"glTF"
    assert len(small.output) < 0.7 * len(plain.output)
    assert "KHR_mesh_quantization" in unpack_glb(small.output)[0]["extensionsRequired"]
    assert e.value.status == 422 and "compress" in e.value.detail


def tiny_character() -> bytes:
    """A quad (not our topology) under a "Head" node, with morph targets jawOpen, eyeBlinkLeft and one no rig
    table knows: the smallest GLB the upload checks (runtime/character.py) accept, built without Blender."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32) * 0.1
    idx = np.array([0, 1, 2, 2, 1, 3], np.uint16)
    names = ["jawOpen", "eyeBlinkLeft", "custom_wrinkle"]
    deltas = [
        np.array([[0, -0.02, 0]] * 2 + [[0, 0, 0]] * 2, np.float32),
        np.array([[0, 0, 0]] * 2 + [[0, -0.01, 0]] * 2, np.float32),
        np.full((4, 3), 0.001, np.float32),
    ]
    parts = [pos.tobytes(), idx.tobytes()] + [d.tobytes() for d in deltas]
    views, accessors, off = [], [], 0
    for i, (b, arr) in enumerate(zip(parts, [pos, idx, *deltas], strict=True)):
        views.append({"buffer": 0, "byteOffset": off, "byteLength": len(b), "target": 34963 if i == 1 else 34962})
        if i == 1:
            accessors.append({"bufferView": i, "componentType": 5123, "count": 6, "type": "SCALAR"})
        else:
            accessors.append(
                {
                    "bufferView": i,
                    "componentType": 5126,
                    "count": 4,
                    "type": "VEC3",
                    "min": arr.min(0).tolist(),
                    "max": arr.max(0).tolist(),
                }
            )
        off += len(b)
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "Head", "children": [1], "translation": [0, 1.6, 0]}, {"name": "Face", "mesh": 0}],
        "meshes": [
            {
                "primitives": [
                    {
                        "attributes": {"POSITION": 0},
                        "indices": 1,
                        "targets": [{"POSITION": 2 + k} for k in range(len(names))],
                    }
                ],
                "weights": [0.0] * len(names),
                "extras": {"targetNames": names},
            }
        ],
        "bufferViews": views,
        "accessors": accessors,
        "buffers": [{"byteLength": off}],
    }
    return pack_glb(doc, b"".join(parts))


def test_characters(server, speech, tmp_path):
    glb = tiny_character()
    path = tmp_path / "quad.glb"
    path.write_bytes(glb)
    with Client(server, KEY_A) as c:
        ch = c.create_character(path)
        named = c.create_character(glb, name="me")
        assert isinstance(ch, Character) and ch.name == "quad.glb" and named.name == "me"
        assert ch.size_bytes == len(glb) and ch.vertices == 4 and ch.head_node == "Head" and ch.meshes == 1
        assert ch.driven == {"jawOpen": "arkit", "eyeBlinkLeft": "arkit"} and ch.unmatched == ["custom_wrinkle"]
        assert sorted(ch.targets) == ["custom_wrinkle", "eyeBlinkLeft", "jawOpen"] and ch.extra == {}
        assert c.get_character(ch.id) == ch
        assert {x.id for x in c.list_characters()} == {ch.id, named.id}
        r = c.animate(speech, format="glb", character_id=ch.id)
        with pytest.raises(ApiError) as bad:
            c.create_character(b"hello")
        with pytest.raises(ApiError) as npz:
            c.animate(speech, format="npz", character_id=ch.id)
        c.delete_character(named.id)
        assert [x.id for x in c.list_characters()] == [ch.id]
        with pytest.raises(ApiError) as gone:
            c.get_character(named.id)
    # their GLB, every byte kept, plus our animation on their targets and their head
    before, blob0 = unpack_glb(glb)
    after, blob1 = unpack_glb(r.output)
    assert r.animation.format == "glb" and after["meshes"] == before["meshes"] and blob1[: len(blob0)] == blob0
    (anim,) = after["animations"]
    assert {(ch_["target"]["node"], ch_["target"]["path"]) for ch_ in anim["channels"]} == {
        (1, "weights"),
        (0, "rotation"),
    }
    assert bad.value.status == 422 and bad.value.slug == "invalid-character" and "magic" in bad.value.detail
    assert npz.value.status == 422 and "format=glb" in npz.value.detail
    assert gone.value.status == 404
    with Client(server, KEY_B) as other:
        assert other.list_characters() == []
        for call in (
            lambda: other.get_character(ch.id),
            lambda: other.animate(speech, format="glb", character_id=ch.id),
        ):
            with pytest.raises(ApiError) as e:
                call()
            assert e.value.status == 404
        assert e.value.slug == "unknown-character"


def test_stream_start_options_reach_the_server(server, speech):
    async def go(**kw):
        async with AsyncClient(server, KEY_A) as c:
            async with c.stream(speech[:16000], speed=0, **kw) as s:
                frames = [f async for f in s]
            return s, frames

    s, frames = asyncio.run(go(start_options={"block_phase": 2}))
    assert s.header.extra["block_phase_frames"] == 2 and frames[0].index == 0
    with pytest.raises(StreamError) as e:  # passed as given: the server names what it does not take
        asyncio.run(go(start_options={"no_such_field": 1}))
    assert e.value.code == "bad-start" and "no_such_field" in e.value.detail and e.value.close_code == 1008
    for bad in ({"type": "end"}, {"encoding": "pcm_f32le"}, {"frame_format": "f16"}):
        with pytest.raises(ValueError):
            asyncio.run(go(start_options=bad))


def test_async_client_has_the_same_new_arguments(server, speech):
    async def go():
        async with AsyncClient(server, KEY_A) as c:
            off = await c.animate(speech, format="arkit", gestures=False)
            joy = await c.animate(speech, format="arkit", gestures={"enabled": False}, emotion={"emotion": "joy"})
            ch = await c.create_character(tiny_character(), name="async")
            listed = await c.list_characters()
            got = await c.get_character(ch.id)
            r = await c.animate(speech, format="glb", character_id=ch.id)
            await c.delete_character(ch.id)
            with pytest.raises(ApiError) as e:
                await c.get_character(ch.id)
            return off, joy, ch, listed, got, r, e.value

    off, joy, ch, listed, got, r, err = asyncio.run(go())
    assert off.animation.living_face is None and not _blink(off.output).any()
    assert joy.animation.living_face["emotion"] is True and not _blink(joy.output).any()
    assert ch.name == "async" and got == ch and ch.id in {x.id for x in listed}
    assert unpack_glb(r.output)[0]["meshes"] == unpack_glb(tiny_character())[0]["meshes"] and err.status == 404
