"""Live streams behind `GET /v1/stream` (routes/stream.py): the start message's schema, the per-stream
state (a runtime stream session plus the outputs it sends) and the hub where their compute goes (how many
may run is the Engine's admission, service/engine.py).

Compute runs in the hub's own thread pool (`IMITATOR_STREAM_THREADS`, one onnxruntime thread per
step), never on the event loop and never in the pool that request/response animations wait in, so a
stream's frames do not queue behind a 5-minute upload.
"""

from __future__ import annotations

import asyncio
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from imitator.constants import SAMPLE_RATE

if TYPE_CHECKING:
    from imitator.runtime.animator import ProfileRef
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.inference import Runtime

    from .engine import Engine

OUTPUTS = ("arkit", "basis")
ENCODINGS = {"pcm_s16le": 2, "pcm_f32le": 4}  # bytes per sample


class StreamError(Exception):
    """Ends a stream with an error frame, then a close with `close_code`."""

    def __init__(self, code: str, detail: str, close_code: int = 1008):
        super().__init__(detail)
        self.code, self.detail, self.close_code = code, detail, close_code


class StartMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["start"]
    profile_id: str | None = Field(None, max_length=64)
    sample_rate: int = SAMPLE_RATE
    encoding: Literal["pcm_s16le", "pcm_f32le"] = "pcm_s16le"
    outputs: list[Literal["arkit", "basis"]] = Field(default_factory=lambda: ["basis"], min_length=1, max_length=2)
    lookahead_ms: int = Field(300, ge=100, le=1000)
    # frames are finalised in blocks: one encoder run per block, so larger blocks cost less per second of
    # audio (more streams per core) and add up to one block of latency
    block_ms: int = Field(100, ge=33, le=1000)
    token: str | None = Field(None, max_length=512)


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
    return msg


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
    audio_samples: int = 0
    frames_sent: int = 0
    late_frames: int = 0
    compute_ms: list = field(default_factory=list)  # per audio message: push + outputs

    def summary(self) -> dict:
        c = np.asarray(self.compute_ms or [0.0])
        return {
            "audio_s": round(self.audio_samples / SAMPLE_RATE, 3),
            "frames": self.frames_sent,
            "late_frames": self.late_frames,
            "compute_ms_p50": round(float(np.percentile(c, 50)), 2),
            "compute_ms_p99": round(float(np.percentile(c, 99)), 2),
            "wall_s": round(time.perf_counter() - self.started, 3),
        }


class LiveStream:
    """One client's stream: audio in, the frames it made final out (as JSON-ready dicts). `runtime` opens the
    session: the service's Engine (whose admission slot the route holds around the stream), or a
    runtime.inference.Runtime in-process (client/local.py)."""

    def __init__(
        self,
        runtime: Engine | Runtime,
        arkit_solver: ArkitSolver,
        profile_dir: ProfileRef,
        start: StartMessage,
        max_seconds: float,
        encoder: str = "cached",
    ):
        from imitator.runtime.streaming import StreamOptions

        self.start = start
        self.fps = int(runtime.fps)
        self.options = StreamOptions(
            lookahead_ms=start.lookahead_ms,
            block_frames=max(1, round(start.block_ms * self.fps / 1000)),
            max_seconds=max_seconds,
            encoder=encoder,
        )
        self.stream = runtime.open_stream(profile_dir, self.options)
        # the ARKit solve against this profile's targets, prepared once for every block (runtime/blendshapes.py)
        self._arkit = arkit_solver.fit(self.stream.template) if "arkit" in start.outputs else None

    def names(self) -> dict:
        out = {}
        if "arkit" in self.start.outputs:
            from imitator.face.arkit import ARKIT_NAMES

            out["arkit"] = list(ARKIT_NAMES)
        if "basis" in self.start.outputs:
            out["basis"] = [f"basis_{k:02d}" for k in range(self.stream.num_weights)]
        return out

    def push(self, samples: np.ndarray) -> list[dict]:
        from imitator.runtime.streaming import StreamTooLong

        try:
            return [self._message(b) for b in self.stream.push(samples)]
        except StreamTooLong as e:
            raise StreamError("audio-too-long", f"{e}; end it and start another", close_code=1009) from None

    def finish(self) -> list[dict]:
        try:
            return [self._message(b) for b in self.stream.finish()]
        except ValueError as e:
            raise StreamError("audio-too-short", str(e)) from None

    def _message(self, block) -> dict:
        n = block.count
        msg = {
            "type": "frames",
            "start": block.start,
            "t": [round((block.start + i) / self.fps, 4) for i in range(n)],
            "audio_s": round(block.audio_samples / SAMPLE_RATE, 5),
        }  # the audio these frames waited for
        if self._arkit is not None:
            d = block.vertices - self.stream.template[None]
            msg["arkit"] = np.round(self._arkit.solve(d), 4).tolist()
        if "basis" in self.start.outputs:
            msg["basis"] = np.round(block.weights, 5).tolist()
        return msg


class StreamHub:
    """The compute pool shared by every stream (admission is the Engine's: service/engine.py)."""

    def __init__(self, threads: int):
        self._pool = ThreadPoolExecutor(max_workers=max(1, int(threads)), thread_name_prefix="imitator-stream")

    async def run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
