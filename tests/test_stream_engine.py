"""The streaming engine (runtime/streaming.py) on the shipped model and real speech: frames that do not
depend on chunking, that match the offline animation, and state that stays bounded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.constants import num_frames_for
from imitator.face.lip_phones import score_clip, summarise
from imitator.face.topology import lip_distance
from imitator.runtime.animator import Animator
from imitator.runtime.inference import Runtime, StreamOptions, StreamTooLong
from imitator.runtime.streaming import AnimationStream

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
DEV = ROOT / "tests" / "data" / "real_speech_dev"


@pytest.fixture(scope="module")
def animator():
    return Animator(EXPORT, threads=1)


@pytest.fixture(scope="module")
def clips():
    return load_speech_dir(DEV)


def stream_all(animator, audio, sizes, config=StreamOptions()):
    st = Runtime(animator).open_stream(None, config)
    blocks, i, k = [], 0, 0
    while i < audio.size:
        n = int(sizes[k % len(sizes)])
        blocks += st.push(audio[i : i + n])
        i, k = i + n, k + 1
    blocks += st.finish()
    return blocks, st


@pytest.mark.slow
def test_chunk_size_does_not_change_the_frames(animator, clips):
    audio = clips[3].audio
    ref, st = stream_all(animator, audio, [160])  # 10 ms chunks
    starts = [b.start for b in ref]
    assert starts == list(range(0, num_frames_for(audio.size), st.config.block_frames))
    v_ref = np.concatenate([b.vertices for b in ref])
    assert v_ref.shape[0] == num_frames_for(audio.size)
    rng = np.random.default_rng(0)
    for sizes in ([1600], [16000], list(rng.integers(1, 20000, 64))):  # 100 ms, 1 s, ragged
        blocks, _ = stream_all(animator, audio, sizes)
        assert [b.start for b in blocks] == starts
        # the same computation; only BLAS summation order may differ (measured <= 2e-8 m)
        np.testing.assert_allclose(np.concatenate([b.vertices for b in blocks]), v_ref, rtol=0, atol=1e-6)
    # a block waits for its lookahead and no longer
    la = st.config.lookahead_ms / 1000
    for b in ref:
        if b.audio_samples == audio.size:  # made at the end of the stream: all of the audio
            continue
        last_t = (b.start + b.count - 1) / 30
        assert last_t + la <= b.audio_samples / 16000 <= last_t + la + 0.05


def test_the_streaming_encoder_step_is_the_offline_encoder_when_it_hears_everything(animator, clips):
    """whisper_stream.onnx with nothing kept and every frame taken is whisper_encoder.onnx; frames computed
    against the keys/values an earlier step kept are the one-pass frames when that step heard it all."""
    from imitator.runtime import whisper_mel as wm

    mel = wm.log_mel(clips[0].audio)[None].astype(np.float32)
    offline = animator.whisper.run(None, {"mel": mel})[0][0]
    step = animator.whisper_stream()
    n = offline.shape[0]
    none = np.zeros((0, 4, 6, 64), np.float32)
    every = np.arange(n, dtype=np.int64)
    feats, k, v = step.run(None, {"mel": mel, "take": every, "positions": every, "past_k": none, "past_v": none})
    assert k.shape == v.shape == (n, 4, 6, 64)
    np.testing.assert_allclose(feats[0], offline, rtol=0, atol=2e-4)
    later = every[60:]
    feats2 = step.run(None, {"mel": mel, "take": later, "positions": later, "past_k": k[:60], "past_v": v[:60]})[0]
    np.testing.assert_allclose(feats2[0], offline[60:], rtol=0, atol=2e-4)
    # and what the kept frames bring is real: without them the same frames come out different
    alone = step.run(None, {"mel": mel, "take": later, "positions": later, "past_k": none, "past_v": none})[0]
    assert np.abs(alone[0] - offline[60:]).mean() > 100 * np.abs(feats2[0] - offline[60:]).mean()


@pytest.mark.slow
@pytest.mark.parametrize("encoder", ["cached", "window"])
def test_stream_state_is_bounded(animator, encoder):
    rng = np.random.default_rng(1)
    config = StreamOptions(block_frames=15, encoder=encoder)  # big blocks: a quick 90 s
    st = AnimationStream(animator, None, config)
    sizes = []
    for second in range(90):  # three times past Whisper's 30 s positional table
        t = np.arange(16000) / 16000
        st.push((0.2 * np.sin(2 * np.pi * (150 + 40 * np.sin(second)) * t) * rng.uniform(0.2, 1.0)).astype(np.float32))
        sizes.append(st.state_bytes)
    # the audio and mel buffers stay a window long (cached: plus the mel frames a rebase recomputes, half the
    # cache); the viseme decoder's KV cache (<= 1800 positions, 0.9 MB) and, cached, the encoder's kept
    # keys/values (cache_ms of frames, 12 kB each, plus room to append) are the rest
    cache_frames = 0 if encoder == "window" else config.cache_ms // 20
    assert st._audio.size < 3 * 16000 and st._mel.shape[1] < 300 + cache_frames
    encoder_cache = 0 if encoder == "window" else (cache_frames + 64) * 4 * 6 * 64 * 4 * 2
    assert max(sizes) < 2_000_000 + encoder_cache
    assert st.next_frame >= 90 * 30 - 30
    if encoder == "cached":
        assert st._whisper.shift > 0  # it rebased
        assert st._whisper.committed - st._whisper.shift <= 1500


@pytest.mark.slow
def test_a_stream_past_whispers_positional_table_still_follows_offline(animator, clips):
    """Past 30 s the streaming encoder rebases (runtime/whisper_stream.py): the frames after it follow the
    offline animation as closely as those before it."""
    audio = np.concatenate([c.audio for c in clips[:12]])  # about 50 s of real speech
    assert audio.size > 40 * 16000
    lips = animator.topology.lip_vertices
    off = animator.animate(audio).vertices
    blocks, st = stream_all(animator, audio, [4000], StreamOptions(block_frames=15))
    assert st._whisper.shift > 0
    diff = np.linalg.norm(np.concatenate([b.vertices for b in blocks]) - off, axis=-1)[:, lips].mean(axis=1) * 1000
    # (offline, a clip this long is itself encoded in overlapping 20 s windows; measured: 0.73 mm before the
    # rebase, 0.74 after, and the sliding-window stream 0.84 / 0.76)
    before, after = diff[: 30 * 30].mean(), diff[32 * 30 :].mean()
    assert after <= 1.25 * before and after < 1.0, (before, after)


def test_stream_refuses_what_it_cannot_take(animator):
    st = AnimationStream(animator, None, StreamOptions(max_seconds=2.0))
    with pytest.raises(ValueError, match="NaN"):
        st.push(np.array([0.0, np.nan], np.float32))
    st.push(np.zeros(16000, np.float32))
    with pytest.raises(StreamTooLong):
        st.push(np.zeros(16001, np.float32))
    st.finish()
    with pytest.raises(RuntimeError, match="ended"):
        st.push(np.zeros(10, np.float32))
    with pytest.raises(ValueError, match="too short"):
        AnimationStream(animator).finish()
    with pytest.raises(ValueError, match="lookahead"):
        StreamOptions(lookahead_ms=-1)


@pytest.mark.slow
def test_stream_matches_offline_on_the_real_speech_dev_set(animator, clips):
    """Floors pinned a little under the measured values (benchmarks/results/stream.md, docs/streaming.md):
    * the default (300 ms lookahead, 100 ms blocks): closure recall within 0.03 of offline (measured 0.909
      against 0.927), mean lip-vertex difference to offline <= 0.6 mm (measured 0.557; the sliding window 0.685);
    * 700 ms lookahead, 500 ms blocks: the issue's targets, <= 0.3 mm (measured 0.264) with closure recall
      within 0.03 of offline (measured 0.909)."""
    lips, pair = animator.topology.lip_vertices, animator.topology.inner_lip_pair
    settings = {"default": StreamOptions(), "700ms": StreamOptions(lookahead_ms=700, block_frames=15)}
    off_scores, st_scores, diffs = [], {k: [] for k in settings}, {k: [] for k in settings}
    for c in clips:
        off = animator.animate(c.audio).vertices
        off_scores.append(score_clip(c.name, lip_distance(off, pair) * 1000, c.phones))
        for name, config in settings.items():
            blocks, _ = stream_all(animator, c.audio, [1600], config)
            v = np.concatenate([b.vertices for b in blocks])
            assert v.shape == off.shape
            diffs[name].append(float(np.linalg.norm(v - off, axis=-1)[:, lips].mean()) * 1000)
            st_scores[name].append(score_clip(c.name, lip_distance(v, pair) * 1000, c.phones))
    off_recall = summarise(off_scores)["closure_recall"]
    for name, limit in (("default", 0.6), ("700ms", 0.3)):
        recall = summarise(st_scores[name])["closure_recall"]
        assert recall >= off_recall - 0.03, (name, recall, off_recall)
        assert recall >= 0.87, (name, recall)
        assert float(np.mean(diffs[name])) <= limit, (name, np.mean(diffs[name]))
