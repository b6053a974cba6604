"""A Pipecat frame processor: the pipeline's TTS audio goes to Imitator's `/v1/stream` (through
`imitator.client`), and the animation frames come back into the pipeline as `ImitatorAnimationFrame`s
(with `as_messages=True`, also as `OutputTransportMessageFrame`s, which transports such as Daily or a
WebSocket transport send on to the client app).

    pipeline = Pipeline([transport.input(), stt, llm, tts, ImitatorAnimator(url, key), transport.output()])

Each TTS utterance (TTSStartedFrame .. TTSStoppedFrame) is one stream; the audio frames themselves pass on
unchanged, so the transport still plays them. An interruption or cancel drops the stream in flight.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from imitator.client import AsyncClient
from pipecat.audio.utils import create_stream_resampler
from pipecat.frames.frames import (
    CancelFrame,
    DataFrame,
    EndFrame,
    Frame,
    InterruptionFrame,
    OutputAudioRawFrame,
    OutputTransportMessageFrame,
    TTSStartedFrame,
    TTSStoppedFrame,
)
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor

SAMPLE_RATE = 16000


@dataclass
class ImitatorAnimationFrame(DataFrame):
    """One animation frame of the utterance `utterance`: `index` from its start, at `t` seconds into its audio;
    `values[output]` the weights (e.g. `values["arkit"]`, 52 floats) named by `names[output]`."""

    utterance: int
    index: int
    t: float
    values: dict
    names: dict = field(default_factory=dict)
    latency_s: float | None = None

    def message(self) -> dict:
        return {
            "type": "imitator-frame",
            "utterance": self.utterance,
            "index": self.index,
            "t": self.t,
            **{k: [round(float(x), 4) for x in v] for k, v in self.values.items()},
        }


class _Utterance:
    """One open stream: its audio queue (None ends it) and the task that pushes its frames."""

    def __init__(self, number: int):
        self.number = number
        self.queue: asyncio.Queue = asyncio.Queue()
        self.task: asyncio.Task | None = None

    async def audio(self):
        while (chunk := await self.queue.get()) is not None:
            yield chunk


class ImitatorAnimator(FrameProcessor):
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        profile_id: str | None = None,
        outputs: Sequence[str] = ("arkit",),
        lookahead_ms: int = 300,
        block_ms: int = 100,
        as_messages: bool = False,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self._client = AsyncClient(url, api_key)
        self._opts = dict(profile_id=profile_id, outputs=list(outputs), lookahead_ms=lookahead_ms, block_ms=block_ms)
        self._as_messages = as_messages
        self._resampler = create_stream_resampler()
        self._current: _Utterance | None = None
        self._count = 0
        self._ending: list[asyncio.Task] = []  # utterances whose audio has ended, their last frames to come
        self.errors: list[BaseException] = []

    async def process_frame(self, frame: Frame, direction: FrameDirection):
        await super().process_frame(frame, direction)
        if isinstance(frame, (InterruptionFrame, CancelFrame)):
            await self._drop()
        elif isinstance(frame, TTSStartedFrame):
            await self._finish(wait=False)
            self._open()
        elif isinstance(frame, OutputAudioRawFrame) and direction == FrameDirection.DOWNSTREAM:
            if self._current is None:  # audio without a TTSStartedFrame: a stream of its own
                self._open()
            await self._current.queue.put(await self._pcm16k(frame))
        elif isinstance(frame, TTSStoppedFrame):
            await self._finish(wait=False)  # its last frames follow while the pipeline goes on
        elif isinstance(frame, EndFrame):
            await self._finish(wait=True)  # every frame goes out before the end
        await self.push_frame(frame, direction)

    async def _pcm16k(self, frame: OutputAudioRawFrame) -> bytes:
        audio = frame.audio
        if frame.num_channels > 1:  # the model hears one channel: their mean
            x = np.frombuffer(audio, "<i2").reshape(-1, frame.num_channels).mean(axis=1)
            audio = x.astype("<i2").tobytes()
        if frame.sample_rate != SAMPLE_RATE:
            audio = await self._resampler.resample(audio, frame.sample_rate, SAMPLE_RATE)
        return audio

    def _open(self) -> None:
        self._count += 1
        u = _Utterance(self._count)
        u.task = self.create_task(self._run(u), f"imitator-stream-{u.number}")
        self._current = u

    async def _run(self, u: _Utterance) -> None:
        try:
            async with self._client.stream(u.audio(), **self._opts) as s:
                async for f in s:
                    out = ImitatorAnimationFrame(
                        u.number,
                        f.index,
                        f.t,
                        {k: v.tolist() for k, v in f.values.items()},
                        s.header.names,
                        f.latency_s,
                    )
                    await self.push_frame(out)
                    if self._as_messages:
                        await self.push_frame(OutputTransportMessageFrame(message=out.message()))
        except asyncio.CancelledError:
            raise
        except Exception as e:  # the conversation goes on without a face; say why
            self.errors.append(e)
            await self.push_error(f"imitator stream failed: {e}", exception=e)

    async def _finish(self, wait: bool) -> None:
        u, self._current = self._current, None
        if u is not None:
            await u.queue.put(None)
            self._ending.append(u.task)
        if wait:
            for t in self._ending:
                await t
            self._ending.clear()

    async def _drop(self) -> None:
        u, self._current = self._current, None
        for t in self._ending + ([u.task] if u is not None and u.task is not None else []):
            await self.cancel_task(t)
        self._ending.clear()

    async def cleanup(self):
        await self._drop()
        await self._client.aclose()
        await super().cleanup()
