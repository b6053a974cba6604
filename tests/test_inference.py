"""The runtime's public interface (runtime/inference.py) on the shipped model, the service Engine's one admission
path for animations and streams, and the one error vocabulary."""

from __future__ import annotations

import ast
import threading
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.runtime import errors
from imitator.runtime.inference import (
    AnimateOptions,
    Inference,
    Runtime,
    StreamOptions,
    StreamSession,
    text_alignment_of,
)

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load(EXPORT, threads=1)


@pytest.fixture(scope="module")
def speech():
    return load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")[0].audio


def test_runtime_implements_the_protocols(runtime):
    assert isinstance(runtime, Inference)
    assert isinstance(runtime.open_stream(None, StreamOptions()), StreamSession)


def test_animate_is_the_animators_clip(runtime, speech):
    got = runtime.animate(speech, None, AnimateOptions())
    direct = runtime.animator.animate(speech)
    np.testing.assert_array_equal(got.vertices, direct.vertices)
    assert text_alignment_of(got) is None


def test_a_transcript_leaves_its_alignment_on_the_animation(runtime):
    from imitator.runtime.text_alignment import TranscriptError

    sr = 16000
    t = np.arange(sr) / sr
    audio = (0.2 * np.sin(2 * np.pi * 180 * t)).astype(np.float32)
    anim = runtime.animate(audio, None, AnimateOptions(text="hello there"))
    alignment = text_alignment_of(anim)
    assert alignment is not None and alignment.summary()["used"] in (True, False)
    with pytest.raises(TranscriptError):
        runtime.animate(audio, None, AnimateOptions(text="   "))


def test_a_stream_that_hears_everything_is_the_clip(runtime, speech):
    """Stream blocks and the clip go through the same steps (encoder, decode_step, motion, closures): a stream
    whose one block hears the whole second (lookahead past its end, the window encoder over all of it) makes
    the clip's frames."""
    audio = speech[:16000]  # one block of 30 frames
    st = runtime.open_stream(None, StreamOptions(block_frames=30, lookahead_ms=2000, encoder="window"))
    blocks = st.push(audio) + st.finish()
    assert [b.start for b in blocks] == [0]
    off = runtime.animator.animate(audio)
    assert blocks[0].vertices.shape == off.vertices.shape
    np.testing.assert_allclose(blocks[0].vertices, off.vertices, rtol=0, atol=1e-6)
    np.testing.assert_allclose(blocks[0].weights, off.weights, rtol=0, atol=1e-6)


def test_streaming_uses_only_the_animators_public_steps():
    """runtime/streaming.py calls Animator's named steps, never its sessions or private members."""
    tree = ast.parse((ROOT / "runtime" / "streaming.py").read_text())
    used = {
        n.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in ("an", "animator")
    }
    assert used, "no Animator use found: the test no longer reads the module"
    assert not {a for a in used if a.startswith("_")}, used
    assert not used & {"encoder", "decoder", "whisper", "frontend"}, used  # the raw ORT sessions


# ---------------------------------------------------------------- the Engine's admission
def test_streams_are_admitted_through_the_engine_with_their_own_bound():
    from imitator.service.engine import Admission, Busy

    seen = []
    adm = Admission(max_animations=1, max_streams=2, on_streams=seen.append)
    a, b = adm.stream(), adm.stream()
    with pytest.raises(Busy) as e:
        adm.stream()
    assert e.value.status == 503 and e.value.slug == "busy"
    # a stream does not take the animations' slot, nor an animation a stream's
    with adm.animation(wait_s=0.1):
        with pytest.raises(Busy):
            with adm.animation(wait_s=0.05):
                pass
    a.release()
    a.release()  # once, however often
    c = adm.stream()
    assert adm.streams_active == 2
    b.release()
    c.release()
    assert adm.streams_active == 0 and seen == [1, 2, 1, 2, 1, 0]


def test_animation_slots_wait_then_refuse():
    from imitator.service.engine import Admission, Busy

    adm = Admission(max_animations=1, max_streams=1)
    held, go = threading.Event(), threading.Event()

    def hold():
        with adm.animation(wait_s=1.0):
            held.set()
            go.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    held.wait(5)
    with pytest.raises(Busy):
        with adm.animation(wait_s=0.05):
            pass
    go.set()
    t.join(5)
    with adm.animation(wait_s=1.0):  # given back
        pass


def test_engine_render_is_decode_animate_render(speech):
    import io

    import soundfile as sf

    from imitator.service.engine import AnimationRequest, Engine
    from imitator.service.problems import ProblemError

    engine = Engine(EXPORT)
    engine.load()
    assert engine.ready, engine.error
    buf = io.BytesIO()
    sf.write(buf, speech, 16000, format="WAV", subtype="FLOAT")
    out = engine.render(AnimationRequest(buf.getvalue(), None, "npz"), max_seconds=60)
    with np.load(io.BytesIO(out.data)) as z:
        vertices = z["vertices"]
    np.testing.assert_allclose(vertices, engine.animator.animate(speech).vertices, atol=1e-6)
    assert out.frames == vertices.shape[0] and out.fps == 30
    assert out.audio_seconds == pytest.approx(speech.size / 16000)
    with pytest.raises(ProblemError) as e:
        engine.render(AnimationRequest(b"", None, "npz"), max_seconds=60)
    assert e.value.slug == "empty-audio" and e.value.status == 422
    with pytest.raises(ProblemError) as e:
        engine.render(AnimationRequest(buf.getvalue(), None, "npz", text="a" * 5001), max_seconds=60)
    assert e.value.slug == "invalid-text"


# ---------------------------------------------------------------- one error vocabulary
def test_every_audio_error_code_is_in_the_vocabulary():
    from imitator.runtime import audio as rta

    classes = [rta.AudioError, rta.CorruptAudio, rta.EmptyAudio, rta.NonFiniteAudio, rta.SilentAudio, rta.TooLongAudio]
    for cls in classes:
        assert cls.code in errors.ERRORS, cls
    assert {c.code for c in classes} == {
        "unsupported-audio",
        "empty-audio",
        "non-finite-audio",
        "silent-audio",
        "audio-too-long",
    }


def test_validation_answers_with_the_decoders_code():
    import io

    import soundfile as sf

    from imitator.service.problems import ProblemError
    from imitator.service.validation import decode_audio_checked

    buf = io.BytesIO()
    sf.write(buf, np.zeros(16000, np.float32), 16000, format="WAV", subtype="PCM_16")
    with pytest.raises(ProblemError) as e:
        decode_audio_checked(buf.getvalue(), 10.0)
    entry = errors.ERRORS["silent-audio"]
    assert (e.value.status, e.value.slug, e.value.title) == (entry.status, entry.slug, entry.title)
