"""Streams computed together (runtime/stream_batch.py) give each stream the frames it gets alone; block grids
with a phase follow the documented boundary rule (docs/streaming.md, "Block grid"); the ARKit solve of a batch
of blocks is each block's own solve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.constants import num_frames_for
from imitator.runtime.animator import Animator
from imitator.runtime.blendshapes import ArkitSolver
from imitator.runtime.stream_batch import BatchStats, run_blocks
from imitator.runtime.streaming import AnimationStream, StreamOptions

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
DEV = ROOT / "tests" / "data" / "real_speech_dev"
CHUNK = 1600  # 100 ms


@pytest.fixture(scope="module")
def animator():
    an = Animator(EXPORT, threads=1)
    if an.whisper_stream_batch() is None:
        pytest.fail("whisper_stream_batch.onnx is missing: run python -m imitator.export.whisper " + str(EXPORT))
    return an


@pytest.fixture(scope="module")
def clips():
    return load_speech_dir(DEV)


def alone(animator, audio, config):
    """One stream, every stage per block on the single-stream graphs (the reference)."""
    st = AnimationStream(animator, None, config)
    blocks = []
    for i in range(0, audio.size, CHUNK):
        st.feed(audio[i : i + CHUNK])
        blocks += run_blocks([st], batch=False)[0]
    st.end()
    return blocks + run_blocks([st], batch=False)[0]


def together(animator, audios, config, delays, stats):
    """The streams fed 100 ms at a time in lockstep, stream k starting `delays[k]` chunks late (so their kept
    encoder frames differ in number), every round's due blocks computed in one run_blocks."""
    streams = [AnimationStream(animator, None, config) for _ in audios]
    out = [[] for _ in audios]
    pos, ended = [0] * len(audios), [False] * len(audios)
    step = 0
    while not all(ended):
        live = []
        for k, (st, a) in enumerate(zip(streams, audios, strict=True)):
            if ended[k] or step < delays[k]:
                continue
            if pos[k] < a.size:
                st.feed(a[pos[k] : pos[k] + CHUNK])
                pos[k] += CHUNK
            else:
                st.end()
                ended[k] = True
            live.append(k)
        for k, blocks in zip(live, run_blocks([streams[k] for k in live], stats=stats), strict=True):
            out[k] += blocks
        step += 1
    return out


# the 300/100 case (5-6 s) runs in make test only, to keep make test-fast under 90 s
@pytest.mark.parametrize("lookahead_ms,block_frames", [(700, 15), pytest.param(300, 3, marks=pytest.mark.slow)])
def test_batched_streams_get_the_frames_they_get_alone(animator, clips, lookahead_ms, block_frames):
    config = StreamOptions(lookahead_ms=lookahead_ms, block_frames=block_frames)
    # 8-14 s each, so that streams started up to 3.5 s apart overlap for a while
    audios = [np.concatenate([c.audio for c in clips[k : k + 3]]) for k in range(0, 15, 3)]
    stats = BatchStats()
    per_block = block_frames // 3  # 100 ms chunks per block: streams this many chunks apart fall due together
    got = together(animator, audios, config, delays=[0, 0, per_block, 3 * per_block, 7 * per_block], stats=stats)
    for a, blocks in zip(audios, got, strict=True):
        ref = alone(animator, a, config)
        assert [b.start for b in blocks] == [b.start for b in ref]
        assert [b.audio_samples for b in blocks] == [b.audio_samples for b in ref]
        # the bound is 1e-4; measured about 2e-8 m and 1e-6 in the weights (summation order)
        np.testing.assert_allclose(
            np.concatenate([b.weights for b in blocks]), np.concatenate([b.weights for b in ref]), rtol=0, atol=1e-4
        )
        np.testing.assert_allclose(
            np.concatenate([b.vertices for b in blocks]), np.concatenate([b.vertices for b in ref]), rtol=0, atol=1e-6
        )
    # the batches really formed: streams of different ages (kept frames padded) shared Whisper and adapter calls
    assert max(stats.whisper) >= 4 and max(stats.adapter) >= 4 and max(stats.motion) >= 4
    assert sum(stats.whisper) == sum(len(b) for b in got)


def test_a_stream_with_several_due_blocks_takes_them_in_order(animator, clips):
    """A 1 s chunk makes several 100 ms blocks due at once: a batch runs them one per round, in order."""
    config = StreamOptions(lookahead_ms=300, block_frames=3)
    a, b = clips[0].audio, clips[1].audio
    sa, sb = AnimationStream(animator, None, config), AnimationStream(animator, None, config)
    sa.feed(a[:16000])
    sb.feed(b[:8000])
    ra, rb = run_blocks([sa, sb])
    assert [x.start for x in ra] == list(range(0, 3 * len(ra), 3)) and len(ra) > len(rb) > 0
    ref = AnimationStream(animator, None, config).push(a[:16000])
    np.testing.assert_allclose(
        np.concatenate([x.vertices for x in ra]), np.concatenate([x.vertices for x in ref]), rtol=0, atol=1e-6
    )


def stream(animator, audio, config, sizes):
    st = AnimationStream(animator, None, config)
    blocks, i, k = [], 0, 0
    while i < audio.size:
        n = int(sizes[k % len(sizes)])
        blocks += st.push(audio[i : i + n])
        i, k = i + n, k + 1
    return blocks + st.finish()


def test_phase_grids_follow_the_block_boundary_rule(animator, clips):
    audio = clips[2].audio
    T = num_frames_for(audio.size)
    default = stream(animator, audio, StreamOptions(lookahead_ms=700, block_frames=15), [1600])
    zero = stream(animator, audio, StreamOptions(lookahead_ms=700, block_frames=15, phase_frames=0), [1600])
    np.testing.assert_array_equal(
        np.concatenate([b.vertices for b in zero]), np.concatenate([b.vertices for b in default])
    )
    v_default = np.concatenate([b.vertices for b in default])
    lips = animator.topology.lip_vertices
    for phase in (1, 7, 12):
        config = StreamOptions(lookahead_ms=700, block_frames=15, phase_frames=phase)
        blocks = stream(animator, audio, config, [160])
        # the rule: blocks end at frames = phase (mod 15); the first block holds `phase` frames
        assert [b.start for b in blocks] == [0] + list(range(phase, T, 15))
        for b in blocks:
            if b.audio_samples < audio.size:  # a block is final once the lookahead past its last frame is here
                last_t = (b.start + b.count - 1) / 30
                assert last_t + 0.7 <= b.audio_samples / 16000 <= last_t + 0.7 + 0.05
        # the frames depend on the grid, not on the chunking (10 ms pieces against 1 s ones)
        again = stream(animator, audio, config, [16000])
        np.testing.assert_allclose(
            np.concatenate([b.vertices for b in again]), np.concatenate([b.vertices for b in blocks]), rtol=0, atol=1e-6
        )
        # and only through which encoder frames each block commits: a frame's lips move from the default grid's
        # by less than the stream's own difference to the offline animation (0.26 mm mean at this setting)
        v = np.concatenate([b.vertices for b in blocks])
        assert v.shape == v_default.shape
        diff_mm = np.linalg.norm(v - v_default, axis=-1)[:, lips].mean() * 1000
        assert 0.0 < diff_mm < 0.26, diff_mm


def test_phase_is_validated():
    with pytest.raises(ValueError, match="phase_frames"):
        StreamOptions(block_frames=15, phase_frames=15)
    with pytest.raises(ValueError, match="phase_frames"):
        StreamOptions(block_frames=3, phase_frames=-1)


def test_the_arkit_solve_of_a_batch_of_blocks_is_each_blocks_own(animator, clips):
    anim = animator.animate(clips[0].audio[:48000])
    d = anim.vertices - anim.template[None]
    fit = ArkitSolver().fit(anim.template)
    blocks = [d[i : i + 15] for i in range(0, 75, 15)] + [d[:3], d[30:33], d[:0], d[40:41]]
    batch = fit.solve_batch(blocks)
    for b, w in zip(blocks, batch, strict=True):
        assert w.shape == (b.shape[0], 52)
        np.testing.assert_allclose(w, fit.solve(b), rtol=0, atol=1e-6)
    assert max(float(w.max()) for w in batch if w.size) > 0.1  # a real solve, not zeros
