"""`Client` (sync) and `AsyncClient` (asyncio) over httpx: the same methods, typed results, retries on 429/503."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import httpx

from . import calls
from .calls import Call, Emotion, FileLike, Gestures
from .errors import ApiError, JobFailed
from .retry import RetryPolicy
from .stream import AudioSource, Stream
from .types import Animation, AnimationResult, Character, Job, Profile, parse_output

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_RETRY = RetryPolicy()  # frozen: one shared default is safe
Progress = Callable[[Job], None]


def _headers(api_key: str | None) -> dict:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _check(call: Call, r: httpx.Response):
    if r.status_code not in call.expect:
        raise ApiError.from_response(r.status_code, r.content, r.headers)
    return call.parse(r)


def _job_state(job: Job, last: tuple | None, progress: Progress | None) -> tuple:
    state = (job.status, job.stage, job.progress)
    if progress is not None and state != last:
        progress(job)
    return state


class Client:
    """The service over HTTP, blocking. `Client(url, api_key)`; use as a context manager or call `close()`."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        *,
        timeout: float = 300.0,
        retry: RetryPolicy = DEFAULT_RETRY,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.base_url, self.retry, self._sleep = base_url.rstrip("/"), retry, sleep
        self._http = httpx.Client(
            base_url=self.base_url, headers=_headers(api_key), timeout=timeout, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _run(self, call: Call):
        attempt = 0
        while True:
            r = self._http.request(call.method, call.path, **call.kwargs)
            if not self.retry.should_retry(r.status_code, attempt):
                return _check(call, r)
            self._sleep(self.retry.delay(attempt, r.headers.get("retry-after")))
            attempt += 1

    def ready(self) -> dict:
        return self._run(calls.ready())

    def create_profile(self, name: str) -> Profile:
        return self._run(calls.create_profile(name))

    def list_profiles(self) -> list[Profile]:
        return self._run(calls.list_profiles())

    def get_profile(self, profile_id: str) -> Profile:
        return self._run(calls.get_profile(profile_id))

    def delete_profile(self, profile_id: str) -> None:
        self._run(calls.delete_profile(profile_id))

    def get_job(self, job_id: str) -> Job:
        return self._run(calls.get_job(job_id))

    def wait_job(
        self, job_id: str, progress: Progress | None = None, poll_s: float = 0.5, timeout_s: float = 3600.0
    ) -> Job:
        """Poll until the job ends; `progress(job)` on every change of status, stage or progress. A failed job
        raises JobFailed; one still running after `timeout_s` raises TimeoutError."""
        deadline, last = time.monotonic() + timeout_s, None
        while True:
            job = self.get_job(job_id)
            last = _job_state(job, last, progress)
            if job.status == "failed":
                raise JobFailed(job)
            if job.done:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s:g} s")
            self._sleep(poll_s)

    def enrol(
        self,
        profile_id: str,
        clips: Sequence[FileLike],
        audio: Sequence[FileLike] | None = None,
        *,
        neutral_seconds: float = 0.0,
        wait: bool = True,
        progress: Progress | None = None,
        poll_s: float = 0.5,
        timeout_s: float = 3600.0,
    ) -> Job:
        """Post reference clips (NPZ with their `audio`, or videos) and, with `wait`, return the finished job."""
        accepted = self._run(calls.start_enrolment(profile_id, clips, audio, neutral_seconds))
        if not wait:
            return self.get_job(accepted["job_id"])
        return self.wait_job(accepted["job_id"], progress, poll_s, timeout_s)

    def animate(
        self,
        audio: FileLike,
        *,
        profile_id: str | None = None,
        format: str = "arkit",
        targets: str = "basis",
        text: str | None = None,
        gestures: Gestures = None,
        emotion: Emotion = None,
        compress: bool = False,
        character_id: str | None = None,
    ) -> AnimationResult:
        """Animate speech (a path, file bytes, or float samples at 16 kHz) and return the parsed output.

        `gestures`: None (the server's default, on), True/False, or a dict of enabled, seed, blink_rate, head,
        brows, gaze. `emotion`: None (neutral), "joy" / "joy:0.6", {"emotion", "intensity"} or {"valence",
        "arousal"}, or a keyframe list [{"t", "emotion", "intensity"}, ...]. `compress`: glb with
        KHR_mesh_quantization. `character_id`: one of your characters, returned animated (format glb)."""
        a = self._run(
            calls.create_animation(audio, profile_id, format, targets, text, gestures, emotion, compress, character_id)
        )
        data = self._run(calls.download(a))
        return AnimationResult(a, data, parse_output(a.format, data))

    def get_animation(self, animation_id: str) -> Animation:
        return self._run(calls.get_animation(animation_id))

    def download(self, animation: Animation) -> bytes:
        return self._run(calls.download(animation))

    def delete_animation(self, animation_id: str) -> None:
        self._run(calls.delete_animation(animation_id))

    def create_character(self, glb: str | Path | bytes, name: str | None = None) -> Character:
        """Upload a GLB whose morph targets have ARKit (or CC4, MetaHuman, VRoid, RPM) names; a 422 says why not."""
        return self._run(calls.create_character(glb, name))

    def list_characters(self) -> list[Character]:
        return self._run(calls.list_characters())

    def get_character(self, character_id: str) -> Character:
        return self._run(calls.get_character(character_id))

    def delete_character(self, character_id: str) -> None:
        self._run(calls.delete_character(character_id))


class AsyncClient:
    """The service over HTTP and WebSocket, on asyncio. The same methods as `Client`, awaited, plus `stream`."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        *,
        timeout: float = 300.0,
        retry: RetryPolicy = DEFAULT_RETRY,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable = asyncio.sleep,
    ):
        self.base_url, self.retry, self._sleep, self._key = base_url.rstrip("/"), retry, sleep, api_key
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=_headers(api_key), timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _run(self, call: Call):
        attempt = 0
        while True:
            r = await self._http.request(call.method, call.path, **call.kwargs)
            if not self.retry.should_retry(r.status_code, attempt):
                return _check(call, r)
            await self._sleep(self.retry.delay(attempt, r.headers.get("retry-after")))
            attempt += 1

    async def ready(self) -> dict:
        return await self._run(calls.ready())

    async def create_profile(self, name: str) -> Profile:
        return await self._run(calls.create_profile(name))

    async def list_profiles(self) -> list[Profile]:
        return await self._run(calls.list_profiles())

    async def get_profile(self, profile_id: str) -> Profile:
        return await self._run(calls.get_profile(profile_id))

    async def delete_profile(self, profile_id: str) -> None:
        await self._run(calls.delete_profile(profile_id))

    async def get_job(self, job_id: str) -> Job:
        return await self._run(calls.get_job(job_id))

    async def wait_job(
        self, job_id: str, progress: Progress | None = None, poll_s: float = 0.5, timeout_s: float = 3600.0
    ) -> Job:
        deadline, last = time.monotonic() + timeout_s, None
        while True:
            job = await self.get_job(job_id)
            last = _job_state(job, last, progress)
            if job.status == "failed":
                raise JobFailed(job)
            if job.done:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s:g} s")
            await self._sleep(poll_s)

    async def enrol(
        self,
        profile_id: str,
        clips: Sequence[FileLike],
        audio: Sequence[FileLike] | None = None,
        *,
        neutral_seconds: float = 0.0,
        wait: bool = True,
        progress: Progress | None = None,
        poll_s: float = 0.5,
        timeout_s: float = 3600.0,
    ) -> Job:
        accepted = await self._run(calls.start_enrolment(profile_id, clips, audio, neutral_seconds))
        if not wait:
            return await self.get_job(accepted["job_id"])
        return await self.wait_job(accepted["job_id"], progress, poll_s, timeout_s)

    async def animate(
        self,
        audio: FileLike,
        *,
        profile_id: str | None = None,
        format: str = "arkit",
        targets: str = "basis",
        text: str | None = None,
        gestures: Gestures = None,
        emotion: Emotion = None,
        compress: bool = False,
        character_id: str | None = None,
    ) -> AnimationResult:
        a = await self._run(
            calls.create_animation(audio, profile_id, format, targets, text, gestures, emotion, compress, character_id)
        )
        data = await self._run(calls.download(a))
        return AnimationResult(a, data, parse_output(a.format, data))

    async def get_animation(self, animation_id: str) -> Animation:
        return await self._run(calls.get_animation(animation_id))

    async def download(self, animation: Animation) -> bytes:
        return await self._run(calls.download(animation))

    async def delete_animation(self, animation_id: str) -> None:
        await self._run(calls.delete_animation(animation_id))

    async def create_character(self, glb: str | Path | bytes, name: str | None = None) -> Character:
        return await self._run(calls.create_character(glb, name))

    async def list_characters(self) -> list[Character]:
        return await self._run(calls.list_characters())

    async def get_character(self, character_id: str) -> Character:
        return await self._run(calls.get_character(character_id))

    async def delete_character(self, character_id: str) -> None:
        await self._run(calls.delete_character(character_id))

    @property
    def stream_url(self) -> str:
        return self.base_url.replace("https://", "wss://", 1).replace("http://", "ws://", 1) + "/v1/stream"

    def stream(
        self,
        audio: AudioSource,
        *,
        profile_id: str | None = None,
        outputs: Sequence[str] = ("arkit",),
        lookahead_ms: int = 300,
        block_ms: int = 100,
        chunk_ms: int = 100,
        speed: float = 1.0,
        start_options: dict | None = None,
    ) -> Stream:
        """A live stream: `async for frame in client.stream(samples)` (or `async with ... as s` for its header
        and end). `audio`: float samples at 16 kHz or s16le bytes, sent in `chunk_ms` pieces at `speed` x real
        time (0: at once), or any (async) iterable of such chunks, sent as they come. `start_options`: more
        fields of the start message, sent as given (docs/streaming.md: block_phase, and what a newer server
        takes); the server refuses one it does not know (StreamError bad-start)."""
        return Stream(
            self.stream_url,
            self._key,
            audio,
            profile_id=profile_id,
            outputs=outputs,
            lookahead_ms=lookahead_ms,
            block_ms=block_ms,
            chunk_ms=chunk_ms,
            speed=speed,
            start_options=start_options,
        )
