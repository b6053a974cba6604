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
* frames are finalised in blocks of `block_frames` on a fixed grid: block j (frames [jB, (j+1)B)), or
  with a phase p the blocks ending at frames = p (mod B), is final once the audio `lookahead_ms` past
  its last frame has arrived, and is computed from exactly that audio. So the frames do not depend on
  how the audio was chunked (10 ms or 1 s pieces give identical frames), only on the audio and the grid.

A block is computed in stages (BlockPlan; runtime/stream_batch.py runs each stage for a batch of streams'
blocks in one call). Each block goes through the same Animator steps as the offline clip (whisper_features /
audio_features, decode_step, run_motion, compose): the viseme decoder carries its state (previous output, KV
cache, position) across blocks exactly as the offline chunks do (the same rolling-cache trim), and the motion
decoder is per frame. The motion decoder (the profile's style) is fixed when the stream starts: a profile
re-enrolled or deleted mid-stream does not change a stream already running.

Memory per stream is bounded: only the audio and mel frames the next step needs are kept, plus the
viseme decoder's KV cache (at most `max_cache_frames` positions) and, cached, the encoder's (`cache_ms`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from imitator.constants import num_frames_for

from . import whisper_mel as wm
from .animator import Animator, ProfileRef

if TYPE_CHECKING:
    from .stream_text import Lexicon, StreamText
    from .whisper_stream import WhisperCall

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
    # where the block grid starts: blocks end at frames = phase_frames (mod block_frames), so a stream with
    # phase p > 0 has a first block of p frames (docs/streaming.md, "Block grid"). A server gives its streams
    # different phases so that their blocks do not all fall due at once.
    phase_frames: int = 0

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
        if not 0 <= self.phase_frames < self.block_frames:
            raise ValueError("phase_frames must be within 0..block_frames-1")


@dataclass
class FrameBlock:
    """Final frames [start, start + n): basis coefficients (n,K) and vertices (n,V,3) in metres, and how
    much audio (samples from the stream's start) they needed. `extra` holds further per-frame channels
    that later stages attach (each an array with n rows, e.g. a head pose), keyed by name."""

    start: int
    weights: np.ndarray
    vertices: np.ndarray
    audio_samples: int
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def count(self) -> int:
        return int(self.weights.shape[0])


@dataclass
class BlockPlan:
    """One block on its way through the stages (runtime/stream_batch.py fills it in, stage by stage, for
    a batch of streams' blocks at once): the frames [f0, f1), the encoder frames it may see [.., s_end),
    and each stage's output (arrays; Any because each is None until its stage has run)."""

    stream: AnimationStream
    f0: int
    f1: int
    s_end: int
    total: int | None  # the stream's frame count when it has ended, else None
    needed: int  # samples the block waited for
    whisper_call: WhisperCall | None = None  # cached encoder: the step's input
    window_mel: Any = None  # window encoder: its mel window
    whisper: Any = None  # (1, n_src, d_whisper) encoder output from source frame s0
    s0: int = 0
    c0: int = 0  # the adapter's frames [c0, c1) (the block and its convolution context)
    c1: int = 0
    rel: Any = None  # their positions in `whisper`'s frames
    feats: Any = None  # (c1-c0, 64) adapter features
    probs: np.ndarray | None = None  # (c1-c0, P) phone probabilities, None without the head
    visemes: Any = None  # (f1-f0, 64)
    coef: Any = None  # (f1-f0, K)
    verts: Any = None  # (f1-f0, V, 3)


StreamConfig = StreamOptions  # the earlier name (benchmarks/stream.py)


class StreamTooLong(ValueError):
    pass


class AnimationStream:
    """One stream's state (a runtime.inference.StreamSession; open it with Runtime.open_stream). Not
    thread-safe: one caller pushes at a time (the service runs each stream's steps one after another).
    `push` and `finish` return the blocks that became final; `feed` / `end` take audio only, and
    runtime/stream_batch.run_blocks computes the due blocks of many streams together."""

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
        self._total: int | None = None  # frames in all, once the audio has ended
        self.text: StreamText | None = None  # the transcript, once a first piece arrives (runtime/stream_text.py)

    @property
    def template(self) -> np.ndarray:
        """(V,3) the neutral face of the stream's style (vertices minus it are the motion)."""
        return self.motion.template

    @property
    def num_weights(self) -> int:
        """K, the basis coefficients in each frame's `weights`."""
        return int(self.motion.basis.shape[0])

    def add_text(self, text: object, lexicon: Lexicon | None = None) -> int:
        """Append a piece of the transcript (whole words): the blocks made final from now on close its aligned
        m/b/p (runtime/stream_text.py). Returns the words added; TranscriptError for unusable text."""
        from .stream_text import Lexicon, StreamText

        if self.text is None:
            words = StreamText.check(text)  # refuse bad text before loading a dictionary
            if not words:
                return 0
            an = self.animator
            self.text = StreamText(an.meta.get("phones", ()), self.fps, an.topology.lip_vertices, lexicon or Lexicon())
            self.text.next_frame = self.next_frame  # text that starts mid-stream is aligned from here on
        return self.text.add(text)

    # -- audio in ----------------------------------------------------------------------------------
    def push(self, samples: np.ndarray) -> list[FrameBlock]:
        self.feed(samples)
        from .stream_batch import run_blocks

        return run_blocks([self])[0]

    def finish(self) -> list[FrameBlock]:
        """The end of the audio: every remaining frame, the clip's end padded as offline."""
        if self.finished:
            return []
        self.end()
        from .stream_batch import run_blocks

        return run_blocks([self])[0]

    def feed(self, samples: np.ndarray) -> None:
        """Take audio without computing a block (runtime/stream_batch.py runs the blocks it made due, batched
        with other streams'); `push` is `feed` and then this stream's blocks alone."""
        if self.finished:
            raise RuntimeError("the stream has ended")
        x = np.ascontiguousarray(np.asarray(samples, np.float32).reshape(-1))
        if x.size == 0:
            return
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

    def end(self) -> None:
        """Mark the end of the audio (the remaining blocks become due, the clip's end padded as offline)."""
        if self.finished:
            return
        if self.received <= wm.N_FFT // 2:
            self.finished = True
            raise ValueError(f"the stream is too short ({self.received} samples; need > {wm.N_FFT // 2})")
        self.finished = True
        self._extend_mel(self.received // wm.HOP, at_end=True)
        self._total = num_frames_for(self.received, self.sr, self.fps)

    # -- the block grid ----------------------------------------------------------------------------
    def block_end(self, f0: int) -> int:
        """One past the last frame of the block starting at f0: blocks end at frames = phase (mod B)
        (with phase 0 the default grid [jB, (j+1)B); otherwise a first block of `phase` frames)."""
        B, ph = self.config.block_frames, self.config.phase_frames
        return ((f0 - ph) // B + 1) * B + ph

    def next_plan(self) -> BlockPlan | None:
        """The next block if it is due (its audio is all here), with its encoder input; else None."""
        f0 = self.next_frame
        if self._total is None:
            f1 = self.block_end(f0)
            s_end = self._source_end(f1)
            if 2 * s_end > self._mel_next:
                return None
            total, needed = None, self._samples_for(s_end)
        else:
            T = self._total
            if f0 >= T:
                if self._audio.size:  # the stream's last block is done: drop what is left of the audio
                    self._audio = self._audio[:0]
                    self._mel = self._mel[:, :0]
                return None
            f1 = min(T, self.block_end(f0))
            s_end = min(-(-(self.received // wm.HOP) // 2), self._source_end(f1))
            total, needed = T, self.received
        plan = BlockPlan(self, f0, f1, s_end, total, int(needed))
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
            plan.whisper_call = self._whisper.request(mel, s_end, s_commit)
        else:
            # (at the clip's end s_end is clipped to the last frame; the window never reaches back past
            # what an earlier block let go)
            plan.s0 = max(-(-self._mel_off // 2), s_end - self.window_source)
            m0 = 2 * plan.s0
            plan.window_mel = wm.normalise(self._mel[:, m0 - self._mel_off : m1 - self._mel_off], clip_max=peak)
        return plan

    def adapter_input(self, plan: BlockPlan) -> None:
        """The adapter's frames: the block plus convolution context, within what the encoder output covers."""
        n_src = plan.whisper.shape[1]
        f0, f1 = plan.f0, plan.f1
        c0 = max(0, f0 - ADAPTER_CONTEXT)
        c1 = f1 + ADAPTER_CONTEXT
        if plan.total is not None:
            c1 = min(c1, plan.total)
        c1 = max(f1, min(c1, int(math.floor((plan.s0 + n_src - 1 - self.offset) / self.ratio)) + 1))
        pos = np.arange(c0, c1, dtype=np.float32) * np.float32(self.ratio) + np.float32(self.offset)
        plan.c0, plan.c1 = c0, c1
        plan.rel = np.clip(pos - np.float32(plan.s0), 0.0, float(n_src - 1)).astype(np.float32)

    def decode(self, plan: BlockPlan) -> None:
        """The viseme decoder on the block's features, continuing this stream's decoder state."""
        plan.visemes = self.animator.decode_step(
            self._decoder, plan.feats[plan.f0 - plan.c0 : plan.f1 - plan.c0], plan.f0
        )

    def complete(self, plan: BlockPlan) -> FrameBlock:
        """The block's frames from its motion output (the last stage), and the state moved past it."""
        an = self.animator
        probs = plan.probs[plan.f0 - plan.c0 : plan.f1 - plan.c0] if plan.probs is not None else None
        # the offline closures (runtime/guide.py) within this block: a closure across a block edge is judged on
        # each side's frames alone, so it can differ there
        block = an.compose(self.motion, plan.coef, plan.verts, plan.visemes, probs)
        if self.text is not None:  # the transcript's m/b/p, as the offline text path closes them
            block = self.text.close(block, plan.f0, plan.f1, plan.probs, plan.c0)
        self.next_frame = plan.f1
        if self._whisper is not None:
            self._forget_before(self._whisper.mel_needed_from() // 2)
        else:
            self._forget_before(max(0, self._source_end(self.block_end(plan.f1)) - self.window_source))
        return FrameBlock(plan.f0, block.weights, block.vertices, plan.needed)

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
            + (self.text.state_bytes if self.text is not None else 0)
        )
