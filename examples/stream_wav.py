"""Stream a WAV file to a running Imitator server at real-time pace and print when each frame arrives.

    python examples/stream_wav.py speech.wav --key "$(cat ~/.local/share/imitator/api_key)"
    python examples/stream_wav.py speech.wav --url ws://127.0.0.1:8000/v1/stream --chunk-ms 20 --outputs arkit basis
    python examples/stream_wav.py speech.wav --key KEY --lookahead-ms 700 --block-ms 500   # closest to offline

The file is decoded with soundfile and must be mono or stereo at 16 kHz (resample it first otherwise,
e.g. `ffmpeg -i in.mp3 -ac 1 -ar 16000 out.wav`). Each audio chunk is sent when its audio would have been
spoken (`--speed 0` sends as fast as possible). For every frames message the script prints the frame
range and its latency: how long after the audio that made the frames final was sent. Uses the
`websockets` client (installed with the service).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

import numpy as np


async def stream_file(url: str, key: str, samples: np.ndarray, chunk_ms: int = 100, speed: float = 1.0,
                      outputs=("basis",), profile_id=None, lookahead_ms: int = 300, quiet: bool = False,
                      block_ms: int = 100) -> dict:
    """Send `samples` (float32 16 kHz) in chunks, paced at `speed` x real time; returns the frames and timings."""
    import websockets
    sr = 16000
    chunk = max(1, int(sr * chunk_ms / 1000))
    pcm = (np.clip(samples, -1.0, 1.0) * 32767.0).astype("<i2").tobytes()
    sent_at: list[float] = []            # when the audio up to sample (i+1)*chunk was sent
    frames, lat_ms = [], []
    async with websockets.connect(url, additional_headers={"Authorization": f"Bearer {key}"},
                                  max_size=None) as ws:
        await ws.send(json.dumps({"type": "start", "profile_id": profile_id, "sample_rate": sr,
                                  "encoding": "pcm_s16le", "outputs": list(outputs), "lookahead_ms": lookahead_ms,
                                  "block_ms": block_ms}))
        header = json.loads(await ws.recv())
        if header.get("type") != "header":
            raise RuntimeError(f"server refused the stream: {header}")

        async def send():
            t0 = time.perf_counter()
            for i, s in enumerate(range(0, len(samples), chunk)):
                if speed > 0:
                    await asyncio.sleep(max(0.0, t0 + (s + chunk) / sr / speed - time.perf_counter()))
                await ws.send(pcm[2 * s:2 * (s + chunk)])
                sent_at.append(time.perf_counter())
            await ws.send(json.dumps({"type": "end"}))

        sender = asyncio.create_task(send())
        end = None
        async for raw in ws:
            msg = json.loads(raw)
            now = time.perf_counter()
            if msg["type"] == "frames":
                last = msg["start"] + len(msg["t"]) - 1
                # the chunk whose arrival made these frames final (the server says how much audio they needed)
                need = int(np.ceil(msg["audio_s"] * sr / chunk - 1e-6))
                ref = sent_at[min(need, len(sent_at)) - 1] if sent_at else now
                lat_ms.append((now - ref) * 1e3)
                frames.append(msg)
                if not quiet:
                    print(f"frames {msg['start']:5d}..{last:5d}  t={msg['t'][-1]:7.3f} s  latency {lat_ms[-1]:7.1f} ms")
            elif msg["type"] == "end":
                end = msg
            elif msg["type"] == "error":
                raise RuntimeError(f"stream error {msg['code']}: {msg['detail']}")
        await sender
    return {"header": header, "frames": frames, "end": end, "latency_ms": lat_ms}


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
    r = asyncio.run(stream_file(a.url, a.key, x.mean(axis=1), a.chunk_ms, a.speed, a.outputs, a.profile,
                                a.lookahead_ms, block_ms=a.block_ms))
    lat = np.asarray(r["latency_ms"] or [0.0])
    print(f"{r['end']['frames']} frames; latency after the audio that completed them: p50 {np.percentile(lat, 50):.1f} ms, "
          f"p99 {np.percentile(lat, 99):.1f} ms (plus the {r['header']['lookahead_ms']} ms lookahead itself)")
    print("server stats:", json.dumps(r["end"]["stats"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
