"""`imitator livelink`: speech in (a file, the microphone, or 16 kHz s16le PCM on stdin), through `/v1/stream`
(or the model in this process when no URL is given), out to Unreal as Live Link Face UDP packets, one per
frame, paced at the frame rate. Unreal's "Apple ARKit / Live Link Face" source receives them (docs/livelink.md).
With gestures (the default) the stream's head pose and eye layer fill the packet's head and eye rotations.
"""

from __future__ import annotations

import asyncio
import datetime
import importlib
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import livelink_packet as llp

DEFAULT_PORT = 11111  # Live Link Face's default UDP port


@dataclass(frozen=True)
class LiveLinkTarget:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    subject: str = "Imitator"
    fps: int | None = None  # packets per second; None: the stream's frame rate
    device_id: str = field(default_factory=llp.new_device_id)

    def __post_init__(self):
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be within 1..65535, got {self.port}")
        if self.fps is not None and not 1 <= self.fps <= 240:
            raise ValueError(f"fps must be within 1..240, got {self.fps}")
        if not self.subject:
            raise ValueError("the subject name must not be empty")


def parse_target(text: str) -> tuple[str, int]:
    """'host:port', '[v6]:port' or 'host' (port 11111)."""
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        return host, int(rest[1:]) if rest.startswith(":") else DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    return (host, int(port)) if sep else (text, DEFAULT_PORT)


@dataclass
class BridgeStats:
    packets: int = 0
    first_frame_number: int | None = None
    fps: int = 0
    latency_ms: list = field(default_factory=list)  # per packet: sent minus when its audio had been sent

    def summary(self) -> dict:
        lat = np.asarray(self.latency_ms or [np.nan])
        return {
            "packets": self.packets,
            "fps": self.fps,
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 1),
            "latency_ms_p99": round(float(np.percentile(lat, 99)), 1),
        }


def frames_since_midnight(fps: int, now: datetime.datetime | None = None) -> int:
    """The wall clock as a frame number at `fps` (Live Link Face stamps frames with the device's time of day)."""
    now = now or datetime.datetime.now()
    s = now.hour * 3600 + now.minute * 60 + now.second + now.microsecond / 1e6
    return int(s * fps)


def gaze_from_eye_looks(arkit: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(T,4) gaze in degrees, [left yaw, left pitch, right yaw, right pitch] in docs/gestures.md's convention (yaw
    positive towards the subject's left, pitch positive up), back from the ARKit eyeLook channels: the inverse of
    face/gestures.py's eyeLookOut/In = yaw / 30 deg and eyeLookUp/Down = pitch / 25 deg. The left eye looks out
    towards the subject's left, the right eye in. Missing channels count as 0."""
    from imitator.face.gestures import GAZE_FULL_PITCH_DEG, GAZE_FULL_YAW_DEG

    a = np.atleast_2d(np.asarray(arkit, np.float64))
    index = {n.lower(): i for i, n in enumerate(names)}

    def channel(name: str) -> np.ndarray:
        i = index.get(name.lower())
        return a[:, i] if i is not None else np.zeros(a.shape[0])

    out = np.zeros((a.shape[0], 4))
    for k, side, towards_left in ((0, "Left", 1.0), (2, "Right", -1.0)):
        out[:, k] = towards_left * (channel("eyeLookOut" + side) - channel("eyeLookIn" + side)) * GAZE_FULL_YAW_DEG
        out[:, k + 1] = (channel("eyeLookUp" + side) - channel("eyeLookDown" + side)) * GAZE_FULL_PITCH_DEG
    return out


def frame_rotations(frame, arkit_names: Sequence[str], livelink_rotations: Callable) -> np.ndarray:
    """The packet's 9 rotation slots (llp.ROTATIONS) of one frame: its `head` [yaw, pitch, roll] degrees and the
    gaze read back from its eyeLook channels, through `livelink_rotations` (runtime/formats.py), the function the
    Live Link CSV is written with, so the packets and `format=livelink` share units (radians) and signs."""
    head = frame.values.get("head")
    head = None if head is None else np.asarray(head, np.float64).reshape(1, 3)
    gaze = gaze_from_eye_looks(frame.arkit, arkit_names)
    return livelink_rotations(head, gaze, 1)[0]


async def send_stream(
    stream, target: LiveLinkTarget, sock: socket.socket | None = None, clock: Callable[[], float] = time.perf_counter
) -> BridgeStats:
    """Send an opened stream's frames (`stream.Stream` or `local.LocalStream`, entered) as packets. Output frame k
    (time k/fps) is the stream's ARKit weights at that time, linearly interpolated when the rates differ, sent
    when it is final but not before the playout clock (started at the first packet) reaches it. A stream with
    gestures (its header names `head`) also fills the head and eye rotations; without, they stay 0."""
    header = stream.header
    if "arkit" not in header.names:
        raise ValueError("the stream must include the arkit output")
    fps_in = int(header.fps)
    fps_out = int(target.fps or fps_in)
    arkit_names = list(header.names["arkit"])
    slots = llp.slot_map(arkit_names)
    rotations = None
    if "head" in header.names:
        # imported off the event loop: the runtime's imports take a few hundred ms and would hold up the audio sender
        rotations = (await asyncio.to_thread(importlib.import_module, "imitator.runtime.formats")).livelink_rotations
    first_rotation = len(llp.ARKIT_ORDER)
    own = sock is None
    sock = sock or socket.socket(socket.AF_INET6 if ":" in target.host else socket.AF_INET, socket.SOCK_DGRAM)
    stats = BridgeStats(fps=fps_out)
    buf: list[tuple[float, np.ndarray]] = []
    k, t0, frame0 = 0, None, None
    try:
        async for f in stream:
            row = llp.to_slots(f.arkit, slots)
            if rotations is not None:
                row[first_rotation:] = frame_rotations(f, arkit_names, rotations)
            buf.append((f.index / fps_in, row))
            while buf[-1][0] >= k / fps_out - 1e-9:
                tau = k / fps_out
                values = _at(buf, tau)
                if t0 is None:
                    t0, frame0 = clock(), frames_since_midnight(fps_out)
                    stats.first_frame_number = frame0
                await asyncio.sleep(max(0.0, t0 + tau - clock()))
                sock.sendto(
                    llp.encode(target.device_id, target.subject, llp.FrameTime(frame0 + k, fps_out), values),
                    (target.host, target.port),
                )
                sent = clock()
                heard = stream.log.sent_at(tau)
                if heard is not None:
                    stats.latency_ms.append((sent - heard) * 1e3)
                stats.packets += 1
                k += 1
            del buf[:-2]  # interpolation needs the frames either side of the next time only
    finally:
        if own:
            sock.close()
    return stats


def _at(buf: list[tuple[float, np.ndarray]], tau: float) -> np.ndarray:
    for (ta, va), (tb, vb) in zip(buf, buf[1:], strict=False):  # neighbours: buf[1:] is one shorter
        if ta <= tau <= tb:
            w = 0.0 if tb == ta else (tau - ta) / (tb - ta)
            return (1 - w) * va + w * vb
    return buf[-1][1]


async def stdin_chunks(chunk_ms: int = 20, stream=None) -> AsyncIterator[bytes]:
    """16 kHz mono s16le PCM from stdin (or `stream`), `chunk_ms` at a time, until EOF."""
    src = stream or sys.stdin.buffer
    n = 2 * int(16000 * chunk_ms / 1000)
    pending = b""
    while True:
        data = await asyncio.to_thread(src.read, n)
        if not data:
            break
        pending += data
        cut = len(pending) - len(pending) % 2  # whole samples only
        if cut:
            yield pending[:cut]
            pending = pending[cut:]


async def microphone_chunks(chunk_ms: int = 20, device=None) -> AsyncIterator[bytes]:
    """The default (or `device`) microphone at 16 kHz mono, until cancelled (needs the sounddevice package)."""
    try:
        import sounddevice as sd
    except (ImportError, OSError) as e:  # OSError: sounddevice without the PortAudio library
        raise RuntimeError(
            "microphone input needs the sounddevice package and PortAudio: "
            "pip install sounddevice (and apt-get install libportaudio2); "
            f"or pass an audio file or '-' for PCM on stdin ({e})"
        ) from None
    loop = asyncio.get_running_loop()
    q: asyncio.Queue[bytes] = asyncio.Queue()

    def callback(indata, frames, time_info, status):
        loop.call_soon_threadsafe(q.put_nowait, bytes(indata))

    with sd.RawInputStream(
        samplerate=16000,
        channels=1,
        dtype="int16",
        blocksize=int(16000 * chunk_ms / 1000),
        device=device,
        callback=callback,
    ):
        while True:
            yield await q.get()


def open_stream(
    audio,
    url: str | None,
    api_key: str | None,
    *,
    profile_id: str | None = None,
    lookahead_ms: int = 300,
    block_ms: int = 100,
    chunk_ms: int = 20,
    speed: float = 1.0,
    model_dir: Path | None = None,
    gestures: bool = True,
    seed: int = 0,
    emotion: str | None = None,
):
    """A stream over the service at `url`, or in this process when `url` is None. With `gestures` (the default) it
    asks for the living face (docs/gestures.md: blinks, gaze, brows, head), seeded by `seed`; `emotion` is the
    REST API's value ("joy", "joy:0.6", JSON). Without either the stream is speech only."""
    options = living_face_options(gestures, seed, emotion)
    if url:
        from .stream import Stream

        ws = url.replace("https://", "wss://", 1).replace("http://", "ws://", 1).rstrip("/")
        ws = ws if ws.endswith("/v1/stream") else ws + "/v1/stream"
        return Stream(
            ws,
            api_key,
            audio,
            profile_id=profile_id,
            outputs=["arkit"],
            lookahead_ms=lookahead_ms,
            block_ms=block_ms,
            chunk_ms=chunk_ms,
            speed=speed,
            start_options=options,
        )
    if profile_id:
        raise ValueError("a profile needs the service (--url): the in-process stream uses the generic style")
    from .local import LocalStream

    return LocalStream(
        audio,
        model_dir=model_dir,
        outputs=["arkit"],
        lookahead_ms=lookahead_ms,
        block_ms=block_ms,
        chunk_ms=chunk_ms,
        speed=speed,
        start_options=options,
    )


def living_face_options(gestures: bool, seed: int = 0, emotion: str | None = None) -> dict:
    """The start message's `gestures` / `emotion` fields (service/stream_face.py). Gestures off sends no field, so
    the stream is today's speech-only one (and a server without the fields still takes it)."""
    options: dict = {}
    if gestures:
        options["gestures"] = {"enabled": True, "seed": int(seed)}
    if emotion:
        options["emotion"] = emotion
    return options


def check_living_face(gestures: bool, seed: int, emotion: str | None) -> None:
    """The CLI's --seed / --emotion checked here, by the parsers the server uses (runtime/living.py), so a bad value
    is a usage error naming the field before anything is opened."""
    import typer

    from imitator.face.emotion import EmotionError
    from imitator.face.gestures import GestureConfigError
    from imitator.runtime.living import emotion_from_field, gestures_from_field

    try:
        if gestures:
            gestures_from_field(living_face_options(gestures, seed)["gestures"])
        if emotion:
            emotion_from_field(emotion)
    except (GestureConfigError, EmotionError) as e:
        raise typer.BadParameter(str(e)) from None


async def bridge(
    audio, target: LiveLinkTarget, url: str | None = None, api_key: str | None = None, **stream_options
) -> tuple[BridgeStats, object]:
    """Stream `audio` and send its frames to `target`; returns the packet stats and the stream (header, end)."""
    async with open_stream(audio, url, api_key, **stream_options) as s:
        stats = await send_stream(s, target)
    return stats, s


def register(app) -> None:
    """Add `livelink` to a typer app: `register(app)` in imitator/cli.py."""
    import typer

    @app.command("livelink")
    def livelink(
        audio: str | None = typer.Argument(
            None,
            help="Audio file (any format; decoded to 16 kHz), or '-' for "
            "16 kHz mono s16le PCM on stdin. Omit with --mic.",
        ),
        mic: bool = typer.Option(False, "--mic", help="Stream the default microphone (needs sounddevice)."),
        url: str | None = typer.Option(
            None, "--url", help="The service, e.g. http://127.0.0.1:8000 (default: the model in this process)."
        ),
        key: str | None = typer.Option(None, "--key", envvar="IMITATOR_API_KEY", help="API key (with --url)."),
        profile: str | None = typer.Option(None, "--profile", help="Profile id (with --url)."),
        subject: str = typer.Option("Imitator", "--subject", help="Live Link subject name shown in Unreal."),
        target: str = typer.Option(f"127.0.0.1:{DEFAULT_PORT}", "--target", help="Unreal's host:port (UDP)."),
        fps: int | None = typer.Option(None, "--fps", help="Packets per second (default: the stream's 30)."),
        lookahead_ms: int = typer.Option(300, "--lookahead-ms", help="Audio past a frame heard before it is final."),
        block_ms: int = typer.Option(100, "--block-ms", help="Frames are finalised in blocks this long."),
        speed: float = typer.Option(1.0, "--speed", help="A file's pace: 1 = real time."),
        model_dir: Path | None = typer.Option(None, "--model-dir", help="Exported model (in-process only)."),
        gestures: bool = typer.Option(
            True, "--gestures/--no-gestures", help="Blinks, gaze, brows and head motion (head and eye rotations)."
        ),
        seed: int = typer.Option(0, "--seed", help="The gestures' random seed (the same seed, the same gestures)."),
        emotion: str | None = typer.Option(
            None, "--emotion", help="An emotion, e.g. joy or joy:0.6 (the API's emotion field; default neutral)."
        ),
    ) -> None:
        """Drive an Unreal character live over Live Link Face (UDP) from speech."""
        if mic == (audio is not None):
            raise typer.BadParameter("give an audio file, '-' for stdin, or --mic (one of them)")
        host, port = parse_target(target)
        t = LiveLinkTarget(host, port, subject, fps)
        check_living_face(gestures, seed, emotion)
        if mic:
            source = microphone_chunks()
        elif audio == "-":
            source = stdin_chunks()
        else:
            from imitator.runtime.audio import decode_audio

            source = decode_audio(Path(audio))
        stats, s = asyncio.run(
            bridge(
                source,
                t,
                url,
                key,
                profile_id=profile,
                lookahead_ms=lookahead_ms,
                block_ms=block_ms,
                speed=speed,
                model_dir=model_dir,
                gestures=gestures,
                seed=seed,
                emotion=emotion,
            )
        )
        typer.echo(f"sent {stats.packets} packets to {host}:{port} as subject {subject!r}: {stats.summary()}")


def main() -> None:
    import typer

    app = typer.Typer(add_completion=False)
    register(app)
    app()


if __name__ == "__main__":
    main()
