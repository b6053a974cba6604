"""Stream a WAV file to a running Imitator server at real-time pace and print when each frame arrives.

    python examples/stream_wav.py speech.wav --key "$(cat ~/.local/share/imitator/api_key)"
    python examples/stream_wav.py speech.wav --url ws://127.0.0.1:8000/v1/stream --chunk-ms 20 --outputs arkit basis
    python examples/stream_wav.py speech.wav --key KEY --lookahead-ms 700 --block-ms 500   # closest to offline
    python examples/stream_wav.py speech.wav --key KEY --url ws://a:8000/v1/stream --reconnect ws://b:8000/v1/stream

The file is decoded with soundfile and must be mono or stereo at 16 kHz (resample it first otherwise,
e.g. `ffmpeg -i in.mp3 -ac 1 -ar 16000 out.wav`). Each audio chunk is sent when its audio would have been
spoken (`--speed 0` sends as fast as possible). For every frames message the script prints the frame
range and its latency: how long after the audio that made the frames final was sent. Uses
`imitator.client` (`AsyncClient.stream`).

`--reconnect URL ...`: when the server closes the stream mid-way without an error of the client's own
(1012 a replica shutting down, 1001, 1011, or a dropped connection), open a new stream on the next URL with
the audio from the first frame not yet received, and number its frames on from there (docs/streaming.md,
"Fleet mode": what the client loses at the seam).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from dataclasses import asdict

import numpy as np

from imitator.client import AsyncClient, StreamError

# closes after which the same audio may go to another replica: shutdown (1012), going away (1001), a server
# bug (1011) and a connection that dropped without a close (None)
RESUMABLE = (1012, 1001, 1011, 1006, None)


def base_url(url: str) -> str:
    """http(s)://host:port from a ws(s)://host:port/v1/stream URL (or an http one)."""
    url = url.replace("wss://", "https://", 1).replace("ws://", "http://", 1).rstrip("/")
    return url[: -len("/v1/stream")] if url.endswith("/v1/stream") else url


async def stream_file(
    url: str,
    key: str,
    samples: np.ndarray,
    chunk_ms: int = 100,
    speed: float = 1.0,
    outputs=("basis",),
    profile_id=None,
    lookahead_ms: int = 300,
    quiet: bool = False,
    block_ms: int = 100,
    reconnect: list[str] | None = None,
) -> dict:
    """Send `samples` (float32 16 kHz) in chunks, paced at `speed` x real time; returns the frames messages
    (regrouped as the server sent them), the header, the end and each message's latency in ms. With
    `reconnect` (more URLs), a stream the server closed mid-way resumes as a new stream on the next URL, with
    the audio from the first frame not received; `seams` lists where (frame index, close code, next URL)."""
    messages: list[dict] = []
    lat_ms: list[float] = []
    seams: list[dict] = []
    urls = [url, *(reconnect or [])]
    while True:
        first = sum(len(m["t"]) for m in messages)  # frames received so far, over every stream
        try:
            r = await _stream_once(
                urls[0],
                key,
                samples[int(round(first * 16000 / 30)) :],  # from the first sample of the first frame not received
                chunk_ms,
                speed,
                outputs,
                profile_id,
                lookahead_ms,
                quiet,
                block_ms,
                first,
                messages,
                lat_ms,
            )
        except StreamError as e:
            if len(urls) == 1 or e.close_code not in RESUMABLE:
                raise
            urls = urls[1:]
            seams.append({"frame": sum(len(m["t"]) for m in messages), "close_code": e.close_code, "next_url": urls[0]})
            if not quiet:
                print(f"stream closed ({e.close_code}) at frame {seams[-1]['frame']}: resuming on {urls[0]}")
            continue
        return {**r, "frames": messages, "latency_ms": lat_ms, "seams": seams}


async def _stream_once(
    url, key, samples, chunk_ms, speed, outputs, profile_id, lookahead_ms, quiet, block_ms, first, messages, lat_ms
) -> dict:
    """One stream of `samples`; its frames, numbered on from `first`, are appended to `messages`."""
    async with AsyncClient(base_url(url), key) as client:
        async with client.stream(
            samples,
            profile_id=profile_id,
            outputs=list(outputs),
            lookahead_ms=lookahead_ms,
            block_ms=block_ms,
            chunk_ms=chunk_ms,
            speed=speed,
        ) as s:
            async for f in s:
                start, t = first + f.batch_start, first / 30 + f.t  # a resumed stream's frames go on from `first`
                if messages and messages[-1]["start"] == start:
                    m = messages[-1]
                else:
                    m = {"type": "frames", "start": start, "t": [], "audio_s": first / 30 + f.audio_s}
                    messages.append(m)
                    lat_ms.append((f.latency_s or 0.0) * 1e3)
                m["t"].append(t)
                for k, v in f.values.items():
                    m.setdefault(k, []).append(v.tolist())
                if not quiet and f.index == f.batch_start:
                    print(f"frames from {first + f.index:5d}  t={t:7.3f} s  latency {lat_ms[-1]:7.1f} ms")
    header = {k: v for k, v in asdict(s.header).items() if k != "extra"} | s.header.extra
    return {"header": header, "end": {"type": "end", "frames": first + s.end.frames, "stats": s.end.stats}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("wav")
    ap.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream")
    ap.add_argument("--key", required=True, help="API key")
    ap.add_argument("--profile", default=None, help="profile id (default: the generic style)")
    ap.add_argument("--chunk-ms", type=int, default=100)
    ap.add_argument("--speed", type=float, default=1.0, help="pace: 1 = real time, 0 = as fast as possible")
    ap.add_argument("--lookahead-ms", type=int, default=300, help="how far past a frame the model listens")
    ap.add_argument("--block-ms", type=int, default=100, help="frames are finalised in blocks this long")
    ap.add_argument("--outputs", nargs="+", default=["basis"], choices=["arkit", "basis"])
    ap.add_argument("--reconnect", nargs="+", default=None, metavar="URL", help="resume on these when a server closes")
    a = ap.parse_args()
    import soundfile as sf

    x, sr = sf.read(a.wav, dtype="float32", always_2d=True)
    if sr != 16000:
        print(f"{a.wav} is {sr} Hz; resample it to 16000 Hz first", file=sys.stderr)
        return 2
    r = asyncio.run(
        stream_file(
            a.url,
            a.key,
            x.mean(axis=1),
            a.chunk_ms,
            a.speed,
            a.outputs,
            a.profile,
            a.lookahead_ms,
            block_ms=a.block_ms,
            reconnect=a.reconnect,
        )
    )
    lat = np.asarray(r["latency_ms"] or [0.0])
    print(
        f"{r['end']['frames']} frames; latency after the audio that completed them: "
        f"p50 {np.percentile(lat, 50):.1f} ms, "
        f"p99 {np.percentile(lat, 99):.1f} ms (plus the {r['header']['lookahead_ms']} ms lookahead itself)"
    )
    print("server stats:", json.dumps(r["end"]["stats"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
