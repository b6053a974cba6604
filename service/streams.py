"""Live streams behind `GET /v1/stream` (routes/stream.py): the start message's schema, the per-stream
state (a runtime stream session plus the outputs it sends), the frame messages (JSON, or the binary `f16`
layout) and the hub where their compute goes (how many may run is the Engine's admission, service/engine.py).

Compute runs in the hub's own thread pool (`IMITATOR_STREAM_THREADS`, one onnxruntime thread per
step), never on the event loop and never in the pool that request/response animations wait in, so a
stream's frames do not queue behind a 5-minute upload. The hub batches: the audio messages of all streams
that arrive while its threads are busy, or within `batch_window_ms` of each other, are computed as one
batch (runtime/stream_batch.py: one model call per stage for all of them), and it gives each new stream the
block phase that puts its blocks farthest from the running streams' (docs/streaming.md).
"""

from __future__ import annotations

import asyncio
import functools
import json
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from imitator.constants import SAMPLE_RATE

if TYPE_CHECKING:
    from imitator.runtime.animator import ProfileRef
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.inference import Runtime
    from imitator.runtime.streaming import FrameBlock

    from .engine import Engine

OUTPUTS = ("arkit", "basis")
ENCODINGS = {"pcm_s16le": 2, "pcm_f32le": 4}  # bytes per sample


class StreamError(Exception):
    """Ends a stream with an error frame, then a close with `close_code`."""

    def __init__(self, code: str, detail: str, close_code: int = 1008):
        super().__init__(detail)
        self.code, self.detail, self.close_code = code, detail, close_code


def _basis_only() -> list[Literal["arkit", "basis"]]:
    return ["basis"]  # (a def, not a lambda: mypy reads a lambda's list as list[str])


class StartMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["start"]
    profile_id: str | None = Field(None, max_length=64)
    sample_rate: int = SAMPLE_RATE
    encoding: Literal["pcm_s16le", "pcm_f32le"] = "pcm_s16le"
    outputs: list[Literal["arkit", "basis"]] = Field(default_factory=_basis_only, min_length=1, max_length=2)
    lookahead_ms: int = Field(300, ge=100, le=1000)
    # frames are finalised in blocks: one encoder run per block, so larger blocks cost less per second of
    # audio (more streams per core) and add up to one block of latency
    block_ms: int = Field(100, ge=33, le=1000)
    token: str | None = Field(None, max_length=512)
    # "json" (default): frames messages as JSON text; "f16": binary messages, float16 weights (FRAME_LAYOUT)
    frame_format: Literal["json", "f16"] = "json"
    # where this stream's block grid starts, in frames (0 .. block frames - 1); null: the server picks one
    block_phase: int | None = Field(None, ge=0, le=29)
    # the living face (service/stream_face.py): the REST API's values; absent: a speech-only stream, as before
    gestures: Any = None
    emotion: Any = None
    # the transcript, or its first words (more may follow in {"type": "text"} messages): runtime/stream_text.py
    text: Any = None


def parse_start(raw: str) -> StartMessage:
    try:
        data = json.loads(raw)
    except ValueError:
        raise StreamError(
            "bad-message",
            "the first message must be a JSON text frame: "
            '{"type": "start", "sample_rate": 16000, "encoding": "pcm_s16le", ...}',
        ) from None
    if not isinstance(data, dict) or data.get("type") != "start":
        raise StreamError("bad-message", 'the first message must be {"type": "start", ...}')
    try:
        msg = StartMessage.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "message"
        raise StreamError("bad-start", f"start message: {where}: {first['msg']}") from None
    if msg.sample_rate != SAMPLE_RATE:
        raise StreamError(
            "unsupported-sample-rate",
            f"sample_rate {msg.sample_rate} is not supported: send "
            f"{SAMPLE_RATE} Hz mono (browsers: AudioContext({{sampleRate: {SAMPLE_RATE}}}))",
        )
    if len(set(msg.outputs)) != len(msg.outputs):
        raise StreamError("bad-start", "start message: outputs: each output at most once")
    from .stream_face import face_config

    face_config(msg.gestures, msg.emotion)  # a bad value ends the stream here, naming the field
    if msg.text is not None:
        check_text(msg.text, "start message")
    return msg


def check_text(text: Any, where: str) -> list[str]:
    """The words of a `text` field; StreamError invalid-text (1008) naming the field for unusable text."""
    from imitator.runtime.stream_text import text_words
    from imitator.runtime.text_alignment import TranscriptError

    try:
        return text_words(text)
    except TranscriptError as e:
        raise StreamError("invalid-text", f"{where}: text: {e}") from None


def block_frames_for(start: StartMessage, fps: int) -> int:
    return max(1, round(start.block_ms * fps / 1000))


# ----------------------------------------------------------------------------- the binary frame layout

F16_MAGIC = b"IMF1"
# little-endian: magic, layout version, flags (bit 0: ARKit follows, bit 1: basis follows), frames n,
# first frame index, audio_s (float32), ARKit channels, basis channels; then float16 ARKit (n, A) and
# float16 basis (n, K), row-major
F16_HEADER = struct.Struct("<4sBBHIfHH")
F16_VERSION = 1


def encode_f16(start: int, audio_s: float, arkit: np.ndarray | None, basis: np.ndarray | None) -> bytes:
    """One `frames` message in the binary layout (docs/streaming.md, "Binary frames")."""
    rows = arkit if arkit is not None else basis
    if rows is None:
        raise ValueError("a frames message holds ARKit weights, basis weights or both")
    n = int(rows.shape[0])
    flags = (1 if arkit is not None else 0) | (2 if basis is not None else 0)
    head = F16_HEADER.pack(
        F16_MAGIC,
        F16_VERSION,
        flags,
        n,
        int(start),
        float(audio_s),
        arkit.shape[1] if arkit is not None else 0,
        basis.shape[1] if basis is not None else 0,
    )
    body = b"".join(np.ascontiguousarray(a, "<f2").tobytes() for a in (arkit, basis) if a is not None)
    return head + body


def decode_f16(data: bytes, fps: int = 30) -> dict[str, Any]:
    """A binary `frames` message -> the dict its JSON twin holds (t from the stream's fps)."""
    if len(data) < F16_HEADER.size:
        raise ValueError(f"a binary frames message is at least {F16_HEADER.size} bytes; got {len(data)}")
    magic, version, flags, n, start, audio_s, a, k = F16_HEADER.unpack_from(data)
    if magic != F16_MAGIC or version != F16_VERSION:
        raise ValueError(f"not a frames message of layout {F16_VERSION} (magic {magic!r}, version {version})")
    sizes = [(name, ch) for name, bit, ch in (("arkit", 1, a), ("basis", 2, k)) if flags & bit]
    if len(data) != F16_HEADER.size + 2 * n * sum(ch for _, ch in sizes):
        raise ValueError("the binary frames message's length does not match its header")
    out: dict[str, Any] = {
        "type": "frames",
        "start": start,
        "t": [round((start + i) / fps, 4) for i in range(n)],
        "audio_s": audio_s,
    }
    at = F16_HEADER.size
    for name, ch in sizes:
        out[name] = np.frombuffer(data, "<f2", n * ch, at).reshape(n, ch).astype(np.float32)
        at += 2 * n * ch
    return out


@dataclass
class Outgoing:
    """A frames message ready to send: JSON text or binary, and how many frames it holds."""

    payload: str | bytes
    frames: int


def decode_pcm(data: bytes, encoding: str) -> np.ndarray:
    width = ENCODINGS[encoding]
    if len(data) % width:
        raise StreamError(
            "bad-audio", f"a {encoding} audio frame must hold whole samples ({width} bytes each); got {len(data)} bytes"
        )
    if encoding == "pcm_s16le":
        return np.frombuffer(data, "<i2").astype(np.float32) / 32768.0
    x = np.frombuffer(data, "<f4").astype(np.float32)
    if not np.all(np.isfinite(x)):
        raise StreamError("bad-audio", "the audio frame holds NaN or infinite samples")
    return x


@dataclass
class StreamStats:
    started: float = field(default_factory=time.perf_counter)
    first_audio: float | None = None
    audio_origin: float | None = None  # when sample 0 left a real-time client: first_audio - the first chunk's length
    audio_samples: int = 0
    frames_sent: int = 0
    late_frames: int = 0  # frames sent over 100 ms after their audio arrived, or was due from a real-time client
    compute_ms: list = field(default_factory=list)  # per audio message: arrival to frames sent
    cpu_ms: float = 0.0  # this stream's share of its batches' CPU time
    batch_streams: list = field(default_factory=list)  # per message that made frames: streams in its batch
    queued_ms: list = field(default_factory=list)  # per audio message: the wait for a compute thread

    def add(self, share: BatchShare, made_frames: bool) -> None:
        self.cpu_ms += share.cpu_ms
        self.queued_ms.append(share.queued_ms)
        if made_frames:
            self.batch_streams.append(share.batch_streams)

    def summary(self) -> dict:
        c = np.asarray(self.compute_ms or [0.0])
        q = np.asarray(self.queued_ms or [0.0])
        audio_s = self.audio_samples / SAMPLE_RATE
        sizes = np.bincount(np.asarray(self.batch_streams, np.int64)) if self.batch_streams else np.zeros(0)
        return {
            "audio_s": round(audio_s, 3),
            "frames": self.frames_sent,
            "late_frames": self.late_frames,
            "compute_ms_p50": round(float(np.percentile(c, 50)), 2),
            "compute_ms_p99": round(float(np.percentile(c, 99)), 2),
            "queued_ms_p99": round(float(np.percentile(q, 99)), 2),
            "cpu_ms": round(self.cpu_ms, 1),
            "cpu_ms_per_audio_s": round(self.cpu_ms / audio_s, 2) if audio_s > 0 else None,
            # how many streams the batches that made this stream's frames held: {size: messages}
            "batch_streams": {str(k): int(v) for k, v in enumerate(sizes) if v},
            "wall_s": round(time.perf_counter() - self.started, 3),
        }


class LiveStream:
    """One client's stream: audio in, the frames it made final out. `runtime` opens the session: the service's
    Engine (whose admission slot the route holds around the stream), or a runtime.inference.Runtime in-process
    (client/local.py). `push` / `finish` compute this stream alone and return JSON-ready dicts; the hub feeds
    many streams (`feed` / `end`) and computes their blocks together (StreamHub)."""

    def __init__(
        self,
        runtime: Engine | Runtime,
        arkit_solver: ArkitSolver,
        profile_dir: ProfileRef,
        start: StartMessage,
        max_seconds: float,
        encoder: str = "cached",
        phase_frames: int | None = None,
        lexicon: Any = None,
    ):
        from imitator.runtime.streaming import StreamOptions

        self.start = start
        self.fps = int(runtime.fps)
        block = block_frames_for(start, self.fps)
        phase = start.block_phase if start.block_phase is not None else (phase_frames or 0)
        if phase >= block:
            raise StreamError("bad-start", f"start message: block_phase: must be below the block's {block} frames")
        self.options = StreamOptions(
            lookahead_ms=start.lookahead_ms,
            block_frames=block,
            max_seconds=max_seconds,
            encoder=encoder,
            phase_frames=phase,
        )
        self.stream = runtime.open_stream(profile_dir, self.options)
        # the ARKit solve against this profile's targets, prepared once for every block (runtime/blendshapes.py)
        self._arkit = arkit_solver.fit(self.stream.template) if "arkit" in start.outputs else None
        from .stream_face import open_face

        self.face = open_face(start, self.stream, arkit_solver, profile_dir, runtime)  # None: speech only
        self._lexicon = lexicon  # the hub's shared dictionary (runtime/stream_text.py Lexicon); None: its own
        if start.text is not None:
            self.add_text(start.text, "start message")

    def add_text(self, text: Any, where: str = "text message") -> int:
        """Append transcript words (runtime/stream_text.py); StreamError invalid-text naming the field."""
        from imitator.runtime.text_alignment import TranscriptError

        check_text(text, where)
        try:
            return self.stream.add_text(text, self._lexicon)
        except TranscriptError as e:
            raise StreamError("invalid-text", f"{where}: text: {e}") from None

    def text_summary(self) -> dict | None:
        """The end message's `text_alignment`, None for a stream without text."""
        return self.stream.text.summary() if self.stream.text is not None else None

    def names(self) -> dict:
        out = {}
        if "arkit" in self.start.outputs:
            from imitator.face.arkit import ARKIT_NAMES

            out["arkit"] = list(ARKIT_NAMES)
        if "basis" in self.start.outputs:
            out["basis"] = [f"basis_{k:02d}" for k in range(self.stream.num_weights)]
        if self.face is not None:
            from .stream_face import face_names

            return face_names(self.face, out)
        return out

    def push(self, samples: np.ndarray) -> list[dict]:
        from imitator.runtime.streaming import StreamTooLong

        try:
            blocks = self.stream.push(samples)
            if self.face is not None:
                self.face.feed(samples)
                return self._face_messages(blocks)
            return [self._message(b) for b in blocks]
        except StreamTooLong as e:
            raise StreamError("audio-too-long", f"{e}; end it and start another", close_code=1009) from None

    def finish(self) -> list[dict]:
        try:
            blocks = self.stream.finish()
            if self.face is not None:
                self.face.end()
                return self._face_messages(blocks)
            return [self._message(b) for b in blocks]
        except ValueError as e:
            raise StreamError("audio-too-short", str(e)) from None

    def feed(self, samples: np.ndarray) -> None:
        from imitator.runtime.streaming import StreamTooLong

        try:
            self.stream.feed(samples)
        except StreamTooLong as e:
            raise StreamError("audio-too-long", f"{e}; end it and start another", close_code=1009) from None
        if self.face is not None:
            self.face.feed(samples)

    def end(self) -> None:
        try:
            self.stream.end()
        except ValueError as e:
            raise StreamError("audio-too-short", str(e)) from None
        if self.face is not None:
            self.face.end()

    @property
    def arkit_fit(self):
        """The prepared ARKit solve (runtime.blendshapes.WeightFit), None without the ARKit output."""
        return self._arkit

    def outgoing(self, blocks: list[FrameBlock], arkit: list[np.ndarray] | None) -> list[Outgoing]:
        """The blocks as messages in the stream's frame format; `arkit`: their solved weights (or None)."""
        if self.face is not None:
            return self._face_outgoing(blocks, arkit)
        out = []
        for i, b in enumerate(blocks):
            w = arkit[i] if arkit is not None else None
            if self.start.frame_format == "f16":
                basis = b.weights if "basis" in self.start.outputs else None
                out.append(Outgoing(encode_f16(b.start, b.audio_samples / SAMPLE_RATE, w, basis), b.count))
            else:
                out.append(Outgoing(json.dumps(self._message(b, w), separators=(",", ":")), b.count))
        return out

    # -- the living face (service/stream_face.py): blocks held until their layer rows are decided ------------
    def _face_messages(self, blocks: list[FrameBlock], arkit: list[np.ndarray] | None = None) -> list[dict]:
        from .stream_face import face_message

        assert self.face is not None
        if arkit is None and self._arkit is not None:
            arkit = [self._arkit.solve(b.vertices - self.stream.template[None]) for b in blocks]
        ready = self.face.release(blocks, arkit)
        return [face_message(fb, self.fps, SAMPLE_RATE, self.start.outputs) for fb in ready]

    def _face_outgoing(self, blocks: list[FrameBlock], arkit: list[np.ndarray] | None) -> list[Outgoing]:
        assert self.face is not None
        if self.start.frame_format == "f16":  # emotion only (open_face refuses gestures with f16)
            ready = self.face.release(blocks, arkit)
            return [
                Outgoing(
                    encode_f16(
                        fb.block.start,
                        fb.block.audio_samples / SAMPLE_RATE,
                        fb.arkit,
                        fb.basis if "basis" in self.start.outputs else None,
                    ),
                    fb.block.count,
                )
                for fb in ready
            ]
        return [Outgoing(json.dumps(m, separators=(",", ":")), len(m["t"])) for m in self._face_messages(blocks, arkit)]

    def _message(self, block: FrameBlock, arkit: np.ndarray | None = None) -> dict:
        n = block.count
        msg = {
            "type": "frames",
            "start": block.start,
            "t": [round((block.start + i) / self.fps, 4) for i in range(n)],
            "audio_s": round(block.audio_samples / SAMPLE_RATE, 5),
        }  # the audio these frames waited for
        if self._arkit is not None:
            if arkit is None:
                arkit = self._arkit.solve(block.vertices - self.stream.template[None])
            msg["arkit"] = np.round(arkit, 4).tolist()
        if "basis" in self.start.outputs:
            msg["basis"] = np.round(block.weights, 5).tolist()
        return msg


@dataclass
class _Job:
    live: LiveStream
    samples: np.ndarray | None  # None: the end of the stream
    future: asyncio.Future
    queued: float = field(default_factory=time.perf_counter)


@dataclass
class BatchShare:
    """What one audio message's batch did for its stream: the stream's share of the batch's CPU time, the
    number of streams in the batch, and how long the message waited for a thread."""

    cpu_ms: float
    batch_streams: int
    queued_ms: float


def phase_step(block_frames: int) -> int:
    """The server's phases are multiples of 3 frames (100 ms: 5 encoder frames) for blocks of 6 frames and more,
    so that every phase's blocks have the same encoder-step shape and streams on different phases still share
    a batch when their blocks fall due together; shorter blocks take any phase."""
    return 3 if block_frames >= 6 and block_frames % 3 == 0 else 1


class StreamHub:
    """The compute pool shared by every stream (admission is the Engine's: service/engine.py), batching their
    audio messages (module docstring) and spreading their block phases."""

    def __init__(self, threads: int, batch: bool = True, batch_window_ms: float = 2.0, spread_phases: bool = True):
        from .blas import limit_blas_threads

        limit_blas_threads(1)  # the pools below are the parallelism; BLAS's own would oversubscribe (service/blas.py)
        self.threads = max(1, int(threads))
        self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="imitator-stream")
        self.batch, self.window_s = bool(batch), max(0.0, float(batch_window_ms)) / 1000.0
        self.spread_phases = bool(spread_phases)
        self._pending: list[_Job] = []
        self._busy = 0  # batches computing now (at most `threads`)
        self._timer: asyncio.TimerHandle | None = None
        self._phases: dict[int, tuple[float, float]] = {}  # id(live) -> (block period s, due-time offset s)
        self._lock = threading.Lock()
        from imitator.runtime.stream_text import Lexicon

        self.lexicon = Lexicon()  # the streams' transcript pronunciations, read on the first text

    async def run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    # -- phases ------------------------------------------------------------------------------------
    def claim_phase(self, token: object, block_frames: int, fps: int, lookahead_ms: int) -> int:
        """A phase for a new stream, held under `token` until `release_phase(token)`: the phase (a multiple of
        phase_step) whose blocks fall due farthest, on the block period's circle, from those of the streams
        holding one with the same period; 0 when there are none (so a lone stream's frames are the default
        grid's). Chosen and recorded under one lock, so streams that start together get different phases."""
        period = block_frames / fps
        now = time.perf_counter()
        with self._lock:
            others = [off for per, off in self._phases.values() if abs(per - period) < 1e-9]
            best, best_gap = 0, -1.0
            if self.spread_phases and others:
                for phase in range(0, block_frames, phase_step(block_frames)):
                    off = self._offset(now, phase, fps, lookahead_ms, period)
                    gap = min(min(abs(off - o), period - abs(off - o)) for o in others)
                    if gap > best_gap + 1e-9:
                        best, best_gap = phase, gap
            self._phases[id(token)] = (period, self._offset(now, best, fps, lookahead_ms, period))
        return best

    @staticmethod
    def _offset(t0: float, phase: int, fps: int, lookahead_ms: int, period: float) -> float:
        """When (mod the period) a stream started at t0 has a block fall due: blocks end at frames = phase
        (mod B), and one is due `lookahead` after its last frame's time."""
        return (t0 + (phase - 1) / fps + lookahead_ms / 1000.0) % period

    def release_phase(self, token: object) -> None:
        with self._lock:
            self._phases.pop(id(token), None)

    # -- batched compute ---------------------------------------------------------------------------
    async def push(self, live: LiveStream, samples: np.ndarray) -> tuple[list[Outgoing], BatchShare]:
        """This stream's new frames messages for an audio message (computed in a batch with other streams')."""
        return await self._submit(live, samples)

    async def finish(self, live: LiveStream) -> tuple[list[Outgoing], BatchShare]:
        return await self._submit(live, None)

    async def _submit(self, live: LiveStream, samples: np.ndarray | None) -> tuple[list[Outgoing], BatchShare]:
        loop = asyncio.get_running_loop()
        job = _Job(live, samples, loop.create_future())
        self._pending.append(job)
        if self._busy < self.threads and self._timer is None:
            # a few ms for blocks falling due together to join; while every thread is busy, messages queue
            # and the next free thread takes them all
            self._timer = loop.call_later(self.window_s, self._flush, loop)
        return await job.future

    def _flush(self, loop: asyncio.AbstractEventLoop) -> None:
        self._timer = None
        while self._pending and self._busy < self.threads:
            jobs = self._pending if self.batch else self._pending[:1]
            self._pending = self._pending[len(jobs) :]
            self._busy += 1
            fut = loop.run_in_executor(self._pool, self._compute, jobs)
            fut.add_done_callback(functools.partial(self._done, loop, jobs))

    def _done(self, loop: asyncio.AbstractEventLoop, jobs: list[_Job], fut: asyncio.Future) -> None:
        self._busy -= 1
        exc = fut.exception()
        for i, job in enumerate(jobs):
            if job.future.done():
                continue
            if exc is not None:
                job.future.set_exception(exc)
                continue
            result = fut.result()[i]
            if isinstance(result, BaseException):
                job.future.set_exception(result)
            else:
                job.future.set_result(result)
        if self._pending:
            self._flush(loop)

    def _compute(self, jobs: list[_Job]) -> list:
        """In a pool thread: feed each job's audio, compute every due block of the batch together, solve their
        ARKit weights per prepared solve, and make the messages."""
        from imitator.runtime.stream_batch import run_blocks

        t_cpu = time.thread_time()
        started = time.perf_counter()
        results: list = [None] * len(jobs)
        ok = []
        for i, job in enumerate(jobs):
            try:
                job.live.feed(job.samples) if job.samples is not None else job.live.end()
                ok.append(i)
            except StreamError as e:
                results[i] = e
        blocks = run_blocks([jobs[i].live.stream for i in ok], batch=self.batch) if ok else []
        arkit = _solve_arkit([jobs[i].live for i in ok], blocks)
        cpu_ms = (time.thread_time() - t_cpu) * 1e3
        frames = sum(b.count for bl in blocks for b in bl) or 1
        for j, i in enumerate(ok):
            live, mine = jobs[i].live, blocks[j]
            share = cpu_ms * (sum(b.count for b in mine) / frames if blocks else 1.0 / len(ok))
            results[i] = (
                live.outgoing(mine, arkit[j]),
                BatchShare(share, len(ok), (started - jobs[i].queued) * 1e3),
            )
        return results

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def _solve_arkit(lives: list[LiveStream], blocks: list[list]) -> list[list[np.ndarray] | None]:
    """The ARKit weights of every block, blocks that share a prepared solve stacked (WeightFit.solve_batch)."""
    out: list[list[np.ndarray] | None] = [None if lv.arkit_fit is None else [] for lv in lives]
    groups: dict[int, list[tuple[int, int]]] = {}
    for j, lv in enumerate(lives):
        if lv.arkit_fit is not None:
            for k in range(len(blocks[j])):
                groups.setdefault(id(lv.arkit_fit), []).append((j, k))
    for members in groups.values():
        fit = lives[members[0][0]].arkit_fit
        d = [blocks[j][k].vertices - lives[j].stream.template[None] for j, k in members]
        solved = fit.solve_batch(d)
        for (j, _), w in zip(members, solved, strict=True):
            out[j].append(w)  # type: ignore[union-attr]
    return out
