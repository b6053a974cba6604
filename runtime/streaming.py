"""Streaming animation: audio arrives in chunks of any size, frames leave as soon as they are final.

The offline path (runtime/animator.py) sees the whole clip at once. A stream sees only what has
arrived, so three things change, each kept as close to the offline computation as it can be:

* the Whisper front end is computed incrementally and is *exact* (mel frames are local: a frame is
  computed once the 200 samples past its centre have arrived; the clip's start is reflect-padded as
  offline, and so is its end when the stream ends). Only the floor differs: offline floors at 8 below
  the whole clip's maximum, a stream at 8 below the maximum of what it has heard so far;
* the frozen Whisper encoder attends over the whole clip offline. A stream hears only up to the
  lookahead. By default ("cached", runtime/whisper_stream.py) it runs incrementally: each block computes
  the new encoder frames and the lookahead's, attending to the keys/values kept at every layer for the
  frames already finalised (`cache_ms` back). The other mode ("window") re-runs it per block on a
  sliding window, `left_context_ms` of audio before the block and `lookahead_ms` after it: more compute
  per block, and farther from offline (docs/streaming.md). In both the convolutions are exact but at the
  right edge, and the attention is what is truncated;
* frames are finalised in blocks of `block_frames` on a fixed grid: block j (frames [jB, (j+1)B)) is
  final once the audio `lookahead_ms` past its last frame has arrived, and is computed from exactly
  that audio. So the frames do not depend on how the audio was chunked (10 ms or 1 s pieces give
  identical frames), only on the audio itself.

Each block goes through the same Animator steps as the offline clip (whisper_features / audio_features,
decode_step, run_motion, compose): the viseme decoder carries its state (previous output, KV cache, position)
across blocks exactly as the offline chunks do (the same rolling-cache trim), and the motion decoder is per
frame. The
motion decoder (the profile's style) is fixed when the stream starts: a profile re-enrolled or deleted
mid-stream does not change a stream already running.

Memory per stream is bounded: only the audio and mel frames the next step needs are kept, plus the
viseme decoder's KV cache (at most `max_cache_frames` positions) and, cached, the encoder's (`cache_ms`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from imitator.constants import num_frames_for

from . import whisper_mel as wm
from .animator import Animator, ProfileRef

SOURCE_HOP_S = 0.02  # Whisper encoder frames are 20 ms (two 10 ms mel frames each)
ADAPTER_CONTEXT = 6  # motion frames of context each side for the adapter's convolutions (receptive field 4)


@dataclass(frozen=True)
class StreamOptions:
    """How a stream trades latency against cost and closeness to the offline animation (docs/streaming.md)."""

    lookahead_ms: int = 300  # audio past a frame needed before the frame is final (the algorithmic latency)
    block_frames: int = 3  # frames finalised together (one encoder call); 3 = 100 ms at 30 fps
    max_seconds: float = 300.0  # longest stream
    # "cached": the encoder keeps each layer's keys/values of the frames it has finalised and computes only
    # new frames (runtime/whisper_stream.py); "window": it re-runs on a sliding window of audio per block
    encoder: str = "cached"
    cache_ms: int = 5000  # cached: how far back the kept keys/values reach (10 s measured no better)
    left_context_ms: int = 1000  # window: audio before a block that the encoder still sees

    def __post_init__(self):
        if not 0 <= self.lookahead_ms <= 2000:
            raise ValueError("lookahead_ms must be within 0..2000")
        if not 100 <= self.left_context_ms <= 20000:
            raise ValueError("left_context_ms must be within 100..20000")
        if not 1 <= self.block_frames <= 30:
            raise ValueError("block_frames must be within 1..30")
        if self.encoder not in ("cached", "window"):
            raise ValueError("encoder must be 'cached' or 'window'")
        if not 5000 <= self.cache_ms <= 29000:
            raise ValueError("cache_ms must be within 5000..29000")


@dataclass
class FrameBlock:
    """Final frames [start, start + n): basis coefficients (n,K) and vertices (n,V,3) in metres, and how
    much audio (samples from the stream's start) they needed."""

    start: int
    weights: np.ndarray
    vertices: np.ndarray
    audio_samples: int

    @property
    def count(self) -> int:
        return int(self.weights.shape[0])


StreamConfig = StreamOptions  # the earlier name (benchmarks/stream.py)


class StreamTooLong(ValueError):
    pass


class AnimationStream:
    """One stream's state (a runtime.inference.StreamSession; open it with Runtime.open_stream). Not
    thread-safe: one caller pushes at a time (the service runs each stream's steps one after another).
    `push` and `finish` return the blocks that became final."""

    def __init__(self, animator: Animator, profile_dir: ProfileRef = None, config: StreamOptions = StreamOptions()):
        if not animator.streams:
            raise ValueError("streaming needs a model on the Whisper front end (metadata frontend=whisper_mel)")
        self.animator, self.config = animator, config
        self.motion = animator.motion_for(profile_dir)  # the style is fixed for the whole stream
        self.sr, self.fps = animator.sample_rate, animator.fps
        grid = animator.meta.get("mel_grid") or {}
        self.ratio = float(grid.get("ratio") or 1.0 / (SOURCE_HOP_S * self.fps))
        self.offset = float(grid.get("offset", 0.0))
        self.lookahead_s = config.lookahead_ms / 1000.0
        B = config.block_frames
        # a fixed window length (in source frames) keeps every encoder call the same shape once warm
        self.window_source = (
            int(math.ceil((config.left_context_ms / 1000.0 + B / self.fps + self.lookahead_s) / SOURCE_HOP_S)) + 2
        )
        self._whisper = None
        if config.encoder == "cached":
            self._whisper = animator.streaming_encoder(int(round(config.cache_ms / 1000.0 / SOURCE_HOP_S)))
        self.received = 0  # samples received
        self._audio = np.zeros(0, np.float32)  # samples [_audio_off, received)
        self._audio_off = 0
        self._head = np.zeros(0, np.float32)  # the first samples (the start's reflect padding)
        self._mel = np.zeros((wm.N_MELS, 0), np.float32)  # log10 mel frames [_mel_off, _mel_next)
        self._peak = np.zeros(0, np.float32)  # running maximum at each of those frames
        self._mel_off = 0
        self._mel_next = 0
        self._max_so_far = -np.inf
        self.next_frame = 0  # the first frame not yet final
        self._decoder = animator.new_decoder_state()  # carried across blocks as across offline chunks
        self.finished = False

    @property
    def template(self) -> np.ndarray:
        """(V,3) the neutral face of the stream's style (vertices minus it are the motion)."""
        return self.motion.template

    @property
    def num_weights(self) -> int:
        """K, the basis coefficients in each frame's `weights`."""
        return int(self.motion.basis.shape[0])

    # -- audio in ----------------------------------------------------------------------------------
    def push(self, samples: np.ndarray) -> list[FrameBlock]:
        if self.finished:
            raise RuntimeError("the stream has ended")
        x = np.ascontiguousarray(np.asarray(samples, np.float32).reshape(-1))
        if x.size == 0:
            return []
        if not np.all(np.isfinite(x)):
            raise ValueError("audio contains NaN or infinite samples")
        if (self.received + x.size) / self.sr > self.config.max_seconds:
            raise StreamTooLong(f"the stream is longer than {self.config.max_seconds:g} s")
        if self._head.size < wm.N_FFT:
            self._head = np.concatenate([self._head, x[: wm.N_FFT - self._head.size]])
        self._audio = np.concatenate([self._audio, x])
        self.received += x.size
        # mel frame j is centred on sample j*HOP and needs the samples up to j*HOP + N_FFT/2 - 1
        # (the first frame also needs sample N_FFT/2, its reflection)
        ready = (self.received - wm.N_FFT // 2) // wm.HOP + 1 if self.received > wm.N_FFT // 2 else 0
        self._extend_mel(min(ready, self.received // wm.HOP), at_end=False)
        out = []
        while True:
            f0 = self.next_frame
            f1 = f0 + self.config.block_frames
            s_end = self._source_end(f1)
            if 2 * s_end > self._mel_next:
                break
            out.append(self._block(f0, f1, s_end, None, self._samples_for(s_end)))
        return out

    def finish(self) -> list[FrameBlock]:
        """The end of the audio: every remaining frame, the clip's end padded as offline."""
        if self.finished:
            return []
        self.finished = True
        if self.received <= wm.N_FFT // 2:
            raise ValueError(f"the stream is too short ({self.received} samples; need > {wm.N_FFT // 2})")
        n_mel = self.received // wm.HOP
        self._extend_mel(n_mel, at_end=True)
        T = num_frames_for(self.received, self.sr, self.fps)
        n_source = -(-n_mel // 2)
        out = []
        while self.next_frame < T:
            f0 = self.next_frame
            f1 = min(T, f0 + self.config.block_frames)
            out.append(self._block(f0, f1, min(n_source, self._source_end(f1)), T, self.received))
        self._audio = self._audio[:0]
        self._mel = self._mel[:, :0]
        return out

    # -- internals ---------------------------------------------------------------------------------
    def _source_end(self, f1: int) -> int:
        """One past the last encoder frame block [.., f1) may see: `lookahead_s` past its last frame."""
        return int(math.floor(((f1 - 1) / self.fps + self.lookahead_s) / SOURCE_HOP_S + 1e-6)) + 1

    def _extend_mel(self, upto: int, at_end: bool) -> None:
        """Compute log10 mel frames [_mel_next, upto)."""
        j0, j1 = self._mel_next, upto
        if j1 <= j0:
            return
        half = wm.N_FFT // 2
        a, b = j0 * wm.HOP - half, (j1 - 1) * wm.HOP + half  # samples [a, b) of the padded signal
        lo = max(a, 0)
        seg = self._audio[lo - self._audio_off : min(b, self.received) - self._audio_off]
        if a < 0:  # the clip's start: reflect, exactly as offline
            seg = np.concatenate([self._head[1 : 1 - a][::-1], seg])
        if b > self.received:  # the clip's end (only when finishing)
            assert at_end
            tail = self._audio[-(b - self.received) - 1 : -1][::-1]
            seg = np.concatenate([seg, tail])
        frames = np.lib.stride_tricks.sliding_window_view(seg, wm.N_FFT)[:: wm.HOP][: j1 - j0]
        mel = wm.log10_frames(frames)
        peaks = np.maximum.accumulate(np.maximum(mel.max(axis=0), self._max_so_far)).astype(np.float32)
        self._max_so_far = float(peaks[-1])
        self._mel = np.concatenate([self._mel, mel], axis=1)
        self._peak = np.concatenate([self._peak, peaks])
        self._mel_next = j1

    @staticmethod
    def _samples_for(s_end: int) -> int:
        """Samples needed before encoder frames [.., s_end) can be computed (their last mel frame's window)."""
        return (2 * s_end - 1) * wm.HOP + wm.N_FFT // 2

    def _block(self, f0: int, f1: int, s_end: int, total: int | None, needed: int) -> FrameBlock:
        an, cfg = self.animator, self.config
        m1 = min(2 * s_end, self._mel_next)
        # the floor: 8 below the loudest frame heard up to this block's audio (offline: the whole clip's)
        peak = float(self._peak[m1 - 1 - self._mel_off])
        if self._whisper is not None:
            # commit the encoder frames before the next block's first motion frame; the rest is lookahead
            s_commit = int(math.floor(f1 * self.ratio + self.offset)) - 1
            m0, m_end = self._whisper.mel_span(s_end)
            mel = wm.normalise(
                self._mel[:, m0 - self._mel_off : min(m_end, self._mel_next) - self._mel_off], clip_max=peak
            )
            feats, s0 = self._whisper.step(mel, s_end, s_commit)
            whisper = feats[None]
        else:
            # (at the clip's end s_end is clipped to the last frame; the window never reaches back past
            # what an earlier block let go)
            s0 = max(-(-self._mel_off // 2), s_end - self.window_source)
            m0 = 2 * s0
            mel = wm.normalise(self._mel[:, m0 - self._mel_off : m1 - self._mel_off], clip_max=peak)
            whisper = an.whisper_features(mel)
        # the adapter's frames: the block plus convolution context, within what the window covers
        n_src = whisper.shape[1]
        c0 = max(0, f0 - ADAPTER_CONTEXT)
        c1 = f1 + ADAPTER_CONTEXT
        if total is not None:
            c1 = min(c1, total)
        c1 = max(f1, min(c1, int(math.floor((s0 + n_src - 1 - self.offset) / self.ratio)) + 1))
        pos = np.arange(c0, c1, dtype=np.float32) * np.float32(self.ratio) + np.float32(self.offset)
        rel = np.clip(pos - np.float32(s0), 0.0, float(n_src - 1)).astype(np.float32)
        feats, probs = an.audio_features(whisper, rel)
        vis = an.decode_step(self._decoder, feats[f0 - c0 : f1 - c0], f0)
        coef, verts = an.run_motion(self.motion, vis)
        # the offline closures (runtime/guide.py) within this block: a closure across a block edge is judged on
        # each side's frames alone, so it can differ there
        block = an.compose(self.motion, coef, verts, vis, probs[f0 - c0 : f1 - c0] if probs is not None else None)
        self.next_frame = f1
        if self._whisper is not None:
            self._forget_before(self._whisper.mel_needed_from() // 2)
        else:
            self._forget_before(max(0, self._source_end(f1 + cfg.block_frames) - self.window_source))
        return FrameBlock(f0, block.weights, block.vertices, int(needed))

    def _forget_before(self, s0: int) -> None:
        """Drop mel frames and audio no later window needs (windows only move right)."""
        m = min(2 * s0, self._mel_next)
        if m > self._mel_off:
            cut = m - self._mel_off
            self._mel, self._peak = self._mel[:, cut:], self._peak[cut:]
            self._mel_off = m
        # audio: the next mel frame needs samples from (_mel_next*HOP - N_FFT/2); the end's reflection
        # needs one more sample before the last N_FFT/2
        keep_from = max(0, min(self._mel_next * wm.HOP - wm.N_FFT // 2, self.received - wm.N_FFT) - 1)
        if keep_from > self._audio_off:
            self._audio = self._audio[keep_from - self._audio_off :]
            self._audio_off = keep_from

    @property
    def state_bytes(self) -> int:
        return int(
            self._audio.nbytes
            + self._mel.nbytes
            + self._peak.nbytes
            + self._decoder.cache_bytes
            + self._head.nbytes
            + (self._whisper.state_bytes if self._whisper is not None else 0)
        )
