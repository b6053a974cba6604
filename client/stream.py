"""`/v1/stream` from Python: audio in (an array, PCM bytes, or chunks as they are captured), frames out.

    async with client.stream(samples, outputs=["arkit"]) as s:
        print(s.header.names["arkit"])
        async for frame in s:            # one Frame per animation frame, in order
            frame.arkit                  # (52,) float32
    s.end.stats

Unknown message fields are kept (per-frame lists in `Frame.values`, the rest in `Frame.extra`), and
unknown message types are skipped, so a server that sends more (head pose, ...) does not break a client.
"""

from __future__ import annotations

import asyncio
import bisect
import json
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import StreamError

SAMPLE_RATE = 16000
MAX_CHUNK = SAMPLE_RATE  # the server takes at most 1 s per audio message
FRAME_KEYS = ("type", "start", "t", "audio_s")

Chunk = np.ndarray | bytes
AudioSource = np.ndarray | bytes | Iterable[Chunk] | AsyncIterable[Chunk]


@dataclass(frozen=True)
class StreamHeader:
    fps: int
    names: dict  # output -> its names, e.g. {"arkit": [52 names], "basis": [...]}
    lookahead_ms: int
    block_frames: int
    sample_rate: int
    model_version: str | None = None
    profile_id: str | None = None
    profile_version: int | None = None
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_message(cls, m: dict) -> StreamHeader:
        known = {
            k: m[k]
            for k in (
                "fps",
                "names",
                "lookahead_ms",
                "block_frames",
                "sample_rate",
                "model_version",
                "profile_id",
                "profile_version",
            )
            if k in m
        }
        return cls(**known, extra={k: v for k, v in m.items() if k not in known and k != "type"})


@dataclass(frozen=True)
class Frame:
    """One final animation frame. `values`: each output's weights (`arkit`, `basis`, and whatever per-frame
    lists a newer server adds); `audio_s`: how much audio it waited for; `audio_sent_at` / `received_at`:
    time.perf_counter() when that audio had been sent and when the frame came."""

    index: int
    t: float
    audio_s: float
    values: dict
    received_at: float
    audio_sent_at: float | None = None
    extra: dict = field(default_factory=dict)
    batch_start: int = 0  # the first frame of the message this one came in (frames come in blocks)

    @property
    def arkit(self) -> np.ndarray | None:
        return self.values.get("arkit")

    @property
    def basis(self) -> np.ndarray | None:
        return self.values.get("basis")

    @property
    def latency_s(self) -> float | None:
        """From the moment the audio that made this frame final had been sent, to its arrival."""
        return None if self.audio_sent_at is None else self.received_at - self.audio_sent_at


@dataclass(frozen=True)
class StreamEnd:
    frames: int
    stats: dict
    extra: dict = field(default_factory=dict)


def frames_from_message(m: dict, received_at: float, sent_at=None) -> list[Frame]:
    """The frames of one `frames` message; `sent_at(seconds)` gives when that much audio had been sent."""
    ts = list(m["t"])
    n = len(ts)
    per_frame = {
        k: np.asarray(v, np.float32)
        for k, v in m.items()
        if k not in FRAME_KEYS and isinstance(v, list) and len(v) == n
    }
    extra = {k: v for k, v in m.items() if k not in FRAME_KEYS and k not in per_frame}
    audio_s = float(m.get("audio_s", 0.0))
    when = sent_at(audio_s) if sent_at is not None else None
    start = int(m["start"])
    return [
        Frame(
            start + i, float(ts[i]), audio_s, {k: v[i] for k, v in per_frame.items()}, received_at, when, extra, start
        )
        for i in range(n)
    ]


def start_fields(options: dict | None) -> dict:
    """Extra start-message fields, passed through as given so a server's new fields need no client change;
    the ones this client's own framing depends on are refused here."""
    options = dict(options or {})
    for key, why in (
        ("type", "the message type is the client's"),
        ("encoding", "the client sends pcm_s16le"),
        ("sample_rate", "the client sends 16 kHz"),
    ):
        if key in options:
            raise ValueError(f"start_options: {key!r} cannot be set ({why})")
    if options.get("frame_format", "json") != "json":
        raise ValueError("start_options: this client reads JSON frames (frame_format 'json')")
    return options


def to_pcm16(x: Chunk) -> bytes:
    if isinstance(x, (bytes, bytearray, memoryview)):
        return bytes(x)
    a = np.asarray(x, np.float32).reshape(-1)
    return (np.clip(a, -1.0, 1.0) * 32767.0).astype("<i2").tobytes()


class SendLog:
    """When each amount of audio had been sent (perf_counter), to time frames against."""

    def __init__(self):
        self.samples: list[int] = []
        self.times: list[float] = []

    def add(self, total_samples: int, at: float) -> None:
        self.samples.append(total_samples)
        self.times.append(at)

    def sent_at(self, seconds: float) -> float | None:
        need = int(round(seconds * SAMPLE_RATE))
        i = bisect.bisect_left(self.samples, need)
        if not self.times:
            return None
        return self.times[min(i, len(self.times) - 1)]


async def _chunks(audio: AudioSource, chunk_ms: int, speed: float) -> AsyncIterator[bytes]:
    """PCM s16le pieces of at most 1 s. An array or bytes is cut into `chunk_ms` pieces, each released when its
    audio would have been spoken at `speed` x real time (0: at once); an iterable's chunks go as they come."""
    if isinstance(audio, (np.ndarray, bytes, bytearray, memoryview)):
        pcm = to_pcm16(audio)
        step = 2 * max(1, min(MAX_CHUNK, int(SAMPLE_RATE * chunk_ms / 1000)))
        t0 = time.perf_counter()
        for i in range(0, len(pcm), step):
            if speed > 0:
                due = t0 + (i + step) / 2 / SAMPLE_RATE / speed
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
            yield pcm[i : i + step]
        return
    if hasattr(audio, "__aiter__"):
        async for c in audio:  # type: ignore[union-attr]
            for i in range(0, len(p := to_pcm16(c)), 2 * MAX_CHUNK):
                yield p[i : i + 2 * MAX_CHUNK]
        return
    for c in audio:  # type: ignore[union-attr]
        p = to_pcm16(c)
        for i in range(0, len(p), 2 * MAX_CHUNK):
            yield p[i : i + 2 * MAX_CHUNK]
        await asyncio.sleep(0)


class Stream:
    """One `/v1/stream` session: an async context manager and an async iterator of `Frame`s.

    `header` is set once connected, `end` once the server has sent its last frame. Iterating without
    `async with` opens and closes the connection itself."""

    def __init__(
        self,
        url: str,
        api_key: str | None,
        audio: AudioSource,
        *,
        profile_id: str | None = None,
        outputs: Sequence[str] = ("arkit",),
        lookahead_ms: int = 300,
        block_ms: int = 100,
        chunk_ms: int = 100,
        speed: float = 1.0,
        open_timeout: float = 30.0,
        start_options: dict | None = None,
    ):
        self.url, self._key, self._audio = url, api_key, audio
        self._start = {
            "type": "start",
            "profile_id": profile_id,
            "sample_rate": SAMPLE_RATE,
            "encoding": "pcm_s16le",
            "outputs": list(outputs),
            "lookahead_ms": int(lookahead_ms),
            "block_ms": int(block_ms),
            **start_fields(start_options),
        }
        self._chunk_ms, self._speed, self._open_timeout = chunk_ms, speed, open_timeout
        self.header: StreamHeader | None = None
        self.end: StreamEnd | None = None
        self.log = SendLog()
        self._ws = None
        self._sender: asyncio.Task | None = None

    async def __aenter__(self) -> Stream:
        import websockets

        headers = {"Authorization": f"Bearer {self._key}"} if self._key else {}
        try:
            self._ws = await websockets.connect(
                self.url, additional_headers=headers, max_size=None, open_timeout=self._open_timeout
            )
        except websockets.InvalidStatus as e:
            status = e.response.status_code
            if status == 403 and self._key:  # the server answers a bad bearer key with 403, before any WebSocket
                raise StreamError(
                    "unauthorized",
                    "the server refused the key (HTTP 403): the Authorization header's API key is not one of its keys",
                ) from None
            raise StreamError("connect-failed", f"the server refused the WebSocket upgrade: HTTP {status}") from None
        from websockets.exceptions import ConnectionClosed

        try:
            await self._ws.send(json.dumps(self._start))
        except ConnectionClosed:  # closed before the start went out: its error frame, if any, follows
            pass
        first = await self._recv()
        if first.get("type") != "header":
            raise StreamError("bad-header", f"expected the header, got {first.get('type')!r}")
        self.header = StreamHeader.from_message(first)
        self._sender = asyncio.create_task(self._send())
        return self

    async def __aexit__(self, *exc) -> None:
        if self._sender is not None and not self._sender.done():
            self._sender.cancel()
        if self._ws is not None:
            await self._ws.close()

    async def send_text(self, text: str) -> None:
        """More of the transcript (whole words; docs/streaming.md, "The transcript"): send it before its audio.
        The first words can go in `start_options={"text": ...}`; the end's `extra["text_alignment"]` says
        whether the text was used."""
        if self._ws is None:
            raise RuntimeError("send_text needs an open stream (async with client.stream(...) as s)")
        await self._ws.send(json.dumps({"type": "text", "text": text}))

    async def _recv(self) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            raw = await self._ws.recv()
        except ConnectionClosed as e:
            code = e.rcvd.code if e.rcvd is not None else None
            raise StreamError("closed", f"the server closed the stream ({code})", code) from None
        m = json.loads(raw)
        if m.get("type") == "error":
            code = None
            try:  # the close that follows names the class of error
                await asyncio.wait_for(self._ws.wait_closed(), 5)
                code = self._ws.close_code
            except TimeoutError:
                pass
            raise StreamError(str(m.get("code")), str(m.get("detail")), code)
        return m

    async def _send(self) -> None:
        total = 0
        async for pcm in _chunks(self._audio, self._chunk_ms, self._speed):
            if not pcm:
                continue
            await self._ws.send(pcm)
            total += len(pcm) // 2
            self.log.add(total, time.perf_counter())
        await self._ws.send(json.dumps({"type": "end"}))

    async def _recv_or_sender_failure(self) -> dict:
        """The next message; or the sender's exception if the audio source fails first (never a hang)."""
        recv = asyncio.ensure_future(self._recv())
        while True:
            waiting = {recv} if self._sender.done() else {recv, self._sender}
            done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
            if self._sender in done and self._sender.exception() is not None:
                recv.cancel()
                raise self._sender.exception()
            if recv in done:
                return recv.result()

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames() if self._ws is not None else self._own_connection()

    async def _own_connection(self) -> AsyncIterator[Frame]:
        async with self:
            async for f in self._frames():
                yield f

    async def _frames(self) -> AsyncIterator[Frame]:
        while self.end is None:
            m = await self._recv_or_sender_failure()
            kind = m.get("type")
            if kind == "frames":
                for f in frames_from_message(m, time.perf_counter(), self.log.sent_at):
                    yield f
            elif kind == "end":
                self.end = StreamEnd(
                    int(m.get("frames", 0)),
                    dict(m.get("stats", {})),
                    {k: v for k, v in m.items() if k not in ("type", "frames", "stats")},
                )
        await self._sender
