"""The stream in this process, without a server: the same frames as `/v1/stream` gives (the service's own
LiveStream over runtime.streaming), behind the same interface as `stream.Stream`."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Sequence
from pathlib import Path

import numpy as np

from .stream import (
    SAMPLE_RATE,
    AudioSource,
    Frame,
    SendLog,
    StreamEnd,
    StreamHeader,
    _chunks,
    frames_from_message,
    start_fields,
)


class LocalStream:
    """`async with LocalStream(samples) as s: async for frame in s: ...`. Compute runs in a worker thread,
    so a consumer on the event loop (packet pacing) is not held up by a block's encoder run."""

    def __init__(
        self,
        audio: AudioSource,
        *,
        model_dir: Path | None = None,
        outputs: Sequence[str] = ("arkit",),
        lookahead_ms: int = 300,
        block_ms: int = 100,
        chunk_ms: int = 100,
        speed: float = 1.0,
        threads: int = 1,
        max_seconds: float = 3600.0,
        start_options: dict | None = None,
    ):
        self._audio, self._chunk_ms, self._speed = audio, chunk_ms, speed
        self._model_dir, self._threads, self._max_seconds = model_dir, threads, max_seconds
        # the start message's other fields (gestures, emotion, text, ...), checked as stream.Stream checks them
        self._opts = {
            "outputs": list(outputs),
            "lookahead_ms": int(lookahead_ms),
            "block_ms": int(block_ms),
            **start_fields(start_options),
        }
        self.header: StreamHeader | None = None
        self.end: StreamEnd | None = None
        self.log = SendLog()
        self._live = None

    def _open(self):
        from imitator.assets import default_model_dir
        from imitator.runtime.blendshapes import ArkitSolver
        from imitator.runtime.inference import Runtime
        from imitator.service.streams import LiveStream, StartMessage

        runtime = Runtime.load(Path(self._model_dir or default_model_dir()), threads=self._threads)
        start = StartMessage(type="start", **self._opts)
        return LiveStream(runtime, ArkitSolver(), None, start, self._max_seconds), start

    async def __aenter__(self) -> LocalStream:
        self._live, start = await asyncio.to_thread(self._open)
        self.header = StreamHeader(
            fps=self._live.fps,
            names=self._live.names(),
            lookahead_ms=start.lookahead_ms,
            block_frames=self._live.stream.config.block_frames,
            sample_rate=SAMPLE_RATE,
            model_version=None,
        )
        return self

    async def __aexit__(self, *exc) -> None:
        self._live = None

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames() if self._live is not None else self._own()

    async def _own(self) -> AsyncIterator[Frame]:
        async with self:
            async for f in self._frames():
                yield f

    async def _frames(self) -> AsyncIterator[Frame]:
        total, count = 0, 0
        async for pcm in _chunks(self._audio, self._chunk_ms, self._speed):
            samples = np.frombuffer(pcm, "<i2").astype(np.float32) / 32768.0  # what a server would hear
            total += samples.size
            self.log.add(total, time.perf_counter())
            for m in await asyncio.to_thread(self._live.push, samples):
                for f in frames_from_message(m, time.perf_counter(), self.log.sent_at):
                    count += 1
                    yield f
        t0 = time.perf_counter()
        for m in await asyncio.to_thread(self._live.finish):
            for f in frames_from_message(m, time.perf_counter(), self.log.sent_at):
                count += 1
                yield f
        self.end = StreamEnd(
            count, {"audio_s": round(total / SAMPLE_RATE, 3), "finish_ms": round((time.perf_counter() - t0) * 1e3, 2)}
        )
