"""`GET /v1/stream`, upgraded to a WebSocket: speech in as it is spoken, animation frames out as soon as
they are final (docs/streaming.md has the protocol).

    client: {"type": "start", ...}  then binary PCM frames (10 ms .. 1 s)  then {"type": "end"}
    server: {"type": "header", ...} then {"type": "frames", ...} ...       then {"type": "end", ...}

A bad `Authorization` header is refused before the upgrade: HTTP 403, no WebSocket is opened. Other errors
are an `{"type": "error", "code", "detail"}` frame, then a close: 4401 for a missing key or a bad start-message
`token`, 4404 for a profile the key does not own, 1008 for a protocol error, 1009 for a stream over the audio
limit, 1013 when the server is full.

What a client without a key can cost is bounded: a bearer header is checked before the upgrade is accepted;
without one (browsers cannot set it on a WebSocket), the first message (which carries the `token`) must come
within IMITATOR_STREAM_IDLE_TIMEOUT_S, the transport reads no message over limits.WS_MAX_MESSAGE_BYTES (1009),
and a text message over limits.WS_MAX_TEXT_BYTES, or nested deeper than the JSON parser goes, is a 1008.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from imitator.constants import SAMPLE_RATE
from imitator.runtime.animator import ModelFileMissing

from ..engine import Busy
from ..limits import WS_MAX_TEXT_BYTES
from ..streams import (
    ENCODINGS,
    LiveStream,
    Outgoing,
    StartMessage,
    StreamError,
    StreamHub,
    StreamStats,
    block_frames_for,
    decode_pcm,
    parse_start,
)

if TYPE_CHECKING:
    from ..metrics import Metrics
    from ..settings import Settings

router = APIRouter(tags=["streaming"])
log = logging.getLogger("imitator.service")

MAX_CHUNK_S = 1.0


async def _fail(websocket: WebSocket, err: StreamError) -> None:
    try:
        await websocket.send_text(json.dumps({"type": "error", "code": err.code, "detail": err.detail}))
        await websocket.close(code=err.close_code, reason=err.code[:120])
    except (WebSocketDisconnect, RuntimeError):  # the client is already gone
        pass


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    svc = websocket.app.state.services
    settings, hub, metrics = svc.settings, svc.streams, svc.metrics
    keyring = websocket.app.state.keyring
    header = websocket.headers.get("authorization")
    owner = keyring.owner_for_header(header) if header is not None else None
    if header is not None and owner is None:
        # a close before accept() is uvicorn's HTTP 403 to the upgrade request: no WebSocket, nothing read
        await websocket.close(code=1008)
        return
    await websocket.accept()
    slot = None  # the Engine's admission slot for this stream, held until it ends
    try:
        try:
            raw = await asyncio.wait_for(websocket.receive(), settings.stream_idle_timeout_s)
        except TimeoutError:
            raise StreamError("timeout", f"no start message within {settings.stream_idle_timeout_s:g} s") from None
        if raw["type"] == "websocket.disconnect":
            return
        if raw.get("text") is None:
            raise StreamError("bad-message", "the first message must be the JSON start message, not audio")
        start = _parse_start(raw["text"])
        if owner is None:  # no header: the browser way, a token in the start message
            if not start.token:
                raise StreamError(
                    "unauthorized",
                    "missing API key: send the Authorization: Bearer header with the "
                    'upgrade request, or a "token" field in the start message',
                    close_code=4401,
                )
            owner = keyring.owner_for(start.token)
            if owner is None:
                raise StreamError("unauthorized", "unknown API key", close_code=4401)
        profile_dir, version = None, 0
        if start.profile_id:
            found = svc.serving_profile(owner, start.profile_id)
            if found is None:
                raise StreamError("unknown-profile", f"unknown profile {start.profile_id!r}", close_code=4404)
            p, profile_dir = found
            version = p.version
        if not svc.engine.ready:
            raise StreamError(
                "model-not-loaded", f"the animation model is not loaded: {svc.engine.error}", close_code=1013
            )
        try:
            slot = svc.engine.admission.stream()
        except Busy as e:
            raise StreamError("busy", e.detail, close_code=1013) from None
        fps = svc.engine.fps
        phase = hub.claim_phase(websocket, block_frames_for(start, fps), fps, start.lookahead_ms)
        try:
            live = await hub.run(
                functools.partial(LiveStream, lexicon=hub.lexicon),
                svc.engine,
                svc.engine.arkit_solver,
                profile_dir,
                start,
                settings.max_audio_seconds,
                settings.stream_encoder,
                phase,
            )
        except ModelFileMissing as e:  # the model directory lacks the streaming encoder
            raise StreamError("model-not-loaded", str(e), close_code=1013) from None
        except FileNotFoundError:  # deleted between the lookup and the load
            raise StreamError("unknown-profile", f"unknown profile {start.profile_id!r}", close_code=4404) from None
        await websocket.send_text(
            json.dumps(
                {
                    "type": "header",
                    "fps": live.fps,
                    "names": live.names(),
                    "lookahead_ms": start.lookahead_ms,
                    "block_frames": live.options.block_frames,
                    "block_phase_frames": live.options.phase_frames,
                    "frame_format": start.frame_format,
                    "sample_rate": start.sample_rate,
                    "model_version": svc.engine.model_version,
                    "profile_id": start.profile_id,
                    "profile_version": version if start.profile_id else None,
                }
            )
        )
        await _run_stream(websocket, live, start, settings, hub, metrics)
    except StreamError as e:
        await _fail(websocket, e)
    except WebSocketDisconnect:
        pass
    except Exception:  # a bug, not the client's fault: say so, never hang
        log.exception("stream failed")
        await _fail(websocket, StreamError("internal-error", "the stream failed on the server (logged)", 1011))
    finally:
        hub.release_phase(websocket)
        if slot is not None:
            slot.release()


async def _run_stream(
    websocket: WebSocket, live: LiveStream, start: StartMessage, settings: Settings, hub: StreamHub, metrics: Metrics
) -> None:
    stats = StreamStats()
    width = ENCODINGS[start.encoding]
    max_bytes = int(MAX_CHUNK_S * start.sample_rate * width)
    while True:
        try:
            msg = await asyncio.wait_for(websocket.receive(), settings.stream_idle_timeout_s)
        except TimeoutError:
            raise StreamError(
                "timeout",
                f'no audio for {settings.stream_idle_timeout_s:g} s; send {{"type": "end"}} to finish a stream',
            ) from None
        if msg["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(msg.get("code", 1000))
        arrived = time.perf_counter()
        if msg.get("bytes") is not None:
            data = msg["bytes"]
            if len(data) > max_bytes:
                raise StreamError(
                    "chunk-too-large",
                    f"an audio frame of {len(data)} bytes is over {MAX_CHUNK_S:g} s "
                    f"({max_bytes} bytes); send smaller frames",
                )
            samples = decode_pcm(data, start.encoding)
            if stats.first_audio is None:
                stats.first_audio = arrived
                stats.audio_origin = arrived - samples.size / start.sample_rate
            stats.audio_samples += samples.size
            # the client must keep up with real time (after a grace period): a stalled sender is dropped
            behind = (arrived - stats.first_audio) - stats.audio_samples / start.sample_rate
            if behind > settings.stream_slow_timeout_s:
                raise StreamError(
                    "too-slow",
                    f"audio is arriving {behind:.1f} s behind real time (limit {settings.stream_slow_timeout_s:g} s)",
                )
            frames, share = await hub.push(live, samples)
            stats.add(share, bool(frames))
            await _send_frames(websocket, frames, arrived, stats, metrics)
            continue
        body = _json_text(msg.get("text") or "")
        if isinstance(body, dict) and body.get("type") == "text" and set(body) <= {"type", "text"}:
            # more of the transcript: in order with the audio, so it applies to the blocks not yet final
            await hub.run(live.add_text, body.get("text"))
            continue
        if not isinstance(body, dict) or body.get("type") != "end":
            raise StreamError(
                "bad-message", 'expected binary audio frames, {"type": "text", "text": "..."} or {"type": "end"}'
            )
        frames, share = await hub.finish(live)
        stats.add(share, bool(frames))
        await _send_frames(websocket, frames, arrived, stats, metrics)
        end = {"type": "end", "frames": stats.frames_sent, "stats": stats.summary()}
        if (text := live.text_summary()) is not None:
            end["text_alignment"] = text
        await websocket.send_text(json.dumps(end))
        await websocket.close(code=1000)
        return


def _parse_start(text: str) -> StartMessage:
    if len(text) > WS_MAX_TEXT_BYTES:
        raise StreamError(
            "bad-message", f"the start message is {len(text)} characters; at most {WS_MAX_TEXT_BYTES} are read"
        )
    try:
        return parse_start(text)
    except RecursionError:  # nested deeper than json's parser goes: the client's error, not the server's
        raise StreamError("bad-message", "the start message is nested too deeply to be a start message") from None


def _json_text(text: str) -> Any:
    """A later text message as JSON, or None when it is too long, not JSON, or nested too deeply."""
    if len(text) > WS_MAX_TEXT_BYTES:
        return None
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        return None


async def _send_frames(
    websocket: WebSocket, frames: list[Outgoing], arrived: float, stats: StreamStats, metrics: Metrics
) -> None:
    for f in frames:
        if isinstance(f.payload, bytes):
            await websocket.send_bytes(f.payload)
        else:
            await websocket.send_text(f.payload)
        stats.frames_sent += f.frames
        metrics.stream_frames.inc(f.frames)
    now = time.perf_counter()
    stats.compute_ms.append((now - arrived) * 1e3)
    # late against real time too: a server whose loop stalled (the GIL held elsewhere) reads a real-time client's
    # messages late, and measured from that read its frames looked on time
    due = arrived
    if stats.audio_origin is not None:
        due = min(arrived, stats.audio_origin + stats.audio_samples / SAMPLE_RATE)
    if frames and (now - due) * 1e3 > 100.0:  # final frames that left more than 100 ms after their audio came
        late = sum(f.frames for f in frames)
        stats.late_frames += late
        metrics.stream_late_frames.inc(late)
