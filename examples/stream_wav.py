"""Stream a WAV file to a running Imitator server at real-time pace and print when each frame arrives.

    python examples/stream_wav.py speech.wav --key "$(cat ~/.local/share/imitator/api_key)"
    python examples/stream_wav.py speech.wav --url ws://127.0.0.1:8000/v1/stream --chunk-ms 20 --outputs arkit basis
    python examples/stream_wav.py speech.wav --key KEY --lookahead-ms 700 --block-ms 500   # closest to offline

The file is decoded with soundfile and must be mono or stereo at 16 kHz (resample it first otherwise,
e.g. `ffmpeg -i in.mp3 -ac 1 -ar 16000 out.wav`). Each audio chunk is sent when its audio would have been
spoken (`--speed 0` sends as fast as possible). For every frames message the script prints the frame
range and its latency: how long after the audio that made the frames final was sent. Uses
`imitator.client` (`AsyncClient.stream`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from dataclasses import asdict

import numpy as np

from imitator.client import AsyncClient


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
) -> dict:
    """Send `samples` (float32 16 kHz) in chunks, paced at `speed` x real time; returns the frames messages
    (regrouped as the server sent them), the header, the end and each message's latency in ms."""
    messages, lat_ms = [], []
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
                if messages and messages[-1]["start"] == f.batch_start:
                    m = messages[-1]
                else:
                    m = {"type": "frames", "start": f.batch_start, "t": [], "audio_s": f.audio_s}
                    messages.append(m)
                    lat_ms.append((f.latency_s or 0.0) * 1e3)
                m["t"].append(f.t)
                for k, v in f.values.items():
                    m.setdefault(k, []).append(v.tolist())
                if not quiet and f.index == f.batch_start:
                    print(f"frames from {f.index:5d}  t={f.t:7.3f} s  latency {lat_ms[-1]:7.1f} ms")
    header = {k: v for k, v in asdict(s.header).items() if k != "extra"} | s.header.extra
    return {
        "header": header,
        "frames": messages,
        "end": {"type": "end", "frames": s.end.frames, "stats": s.end.stats},
        "latency_ms": lat_ms,
    }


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
    a = ap.parse_args()
    import soundfile as sf

    x, sr = sf.read(a.wav, dtype="float32", always_2d=True)
    if sr != 16000:
        print(f"{a.wav} is {sr} Hz; resample it to 16000 Hz first", file=sys.stderr)
        return 2
    r = asyncio.run(
        stream_file(
            a.url, a.key, x.mean(axis=1), a.chunk_ms, a.speed, a.outputs, a.profile, a.lookahead_ms, block_ms=a.block_ms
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
