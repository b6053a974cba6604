"""`python -m benchmarks stream`: live streaming (`GET /v1/stream`) on this machine.

* quality: on the real-speech dev set, the stream's frames against the offline animation of the same
  audio (mean lip-vertex difference, mm) and both animations' closure recall / open-vowel rate /
  contrast (benchmarks/real_speech.py's definitions), for each lookahead measured;
* latency: one stream, audio paced at 1x over loopback, chunks of 20, 100 and 500 ms: from the moment
  the chunk that made frames final was sent to the moment those frames arrived (p50/p99). The
  algorithmic part (the lookahead, and the wait for a block of frames to fill) comes on top and is
  reported on its own; the server's compute per audio message is reported from its end-of-stream stats;
* concurrency: N simultaneous streams, each its own client task at 1x pace (100 ms chunks, ARKit and
  basis outputs), against the real server (`python -m imitator serve`, a separate process); the most
  streams whose frames all stay on time (p99 lateness under 100 ms). The clients run on the same two
  cores as the server, so the figure is a floor for a server with the machine to itself;
* per-stream memory: the server's RSS with N streams running, less its RSS idle, over N.

Writes benchmarks/results/stream.json and stream.md.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.real_speech import _git_commit, load_speech_dir
from benchmarks.service import free_port, pct, proc_status_mb, stop_server, wait_ready

ROOT = Path(__file__).resolve().parent.parent
TARGETS = {
    "lip_vertex_diff_mm_max": 0.3,
    "closure_recall_within": 0.03,
    "concurrent_streams_min": 50,
    "lateness_p99_ms_max": 100.0,
}
KEY = "bench-stream-key"


# ----------------------------------------------------------------------------- quality (in process)

# (encoder, lookahead_ms, block_frames): the default, 500 ms blocks, the setting that meets the quality
# targets, and the sliding window (the encoder before the cache) at the first two as the baseline
QUALITY_VARIANTS = (
    ("cached", 300, 3),
    ("cached", 300, 15),
    ("cached", 700, 15),
    ("cached", 1000, 15),
    ("window", 300, 3),
    ("window", 300, 15),
)


def quality(model_dir: Path, clips, variants=QUALITY_VARIANTS, log: Callable[[str], None] = print) -> dict:
    """variants: (encoder, lookahead_ms, block_frames)."""
    from imitator.face.lip_phones import score_clip, summarise
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.streaming import AnimationStream, StreamConfig

    an = Animator(model_dir, threads=1)
    lips, pair = an.topology.lip_vertices, an.topology.inner_lip_pair
    offline = [an.animate(c.audio).vertices for c in clips]
    out = {
        "offline": summarise(
            [score_clip(c.name, lip_distance(v, pair) * 1000, c.phones) for c, v in zip(clips, offline)]
        )
    }
    for encoder, la, block in variants:
        cfg = StreamConfig(lookahead_ms=la, block_frames=block, encoder=encoder)
        scores, diffs, t_compute, seconds = [], [], 0.0, 0.0
        for c, off in zip(clips, offline):
            st = AnimationStream(an, None, cfg)
            t0 = time.perf_counter()
            blocks = []
            for i in range(0, c.audio.size, 1600):
                blocks += st.push(c.audio[i : i + 1600])
            blocks += st.finish()
            t_compute += time.perf_counter() - t0
            seconds += c.audio.size / 16000
            v = np.concatenate([b.vertices for b in blocks])
            diffs.append(float(np.linalg.norm(v - off, axis=-1)[:, lips].mean()) * 1000)
            scores.append(score_clip(c.name, lip_distance(v, pair) * 1000, c.phones))
        s = summarise(scores)
        out[f"stream_{encoder}_{la}ms_{block}f"] = {
            **s,
            "encoder": encoder,
            "lookahead_ms": la,
            "block_frames": cfg.block_frames,
            "left_context_ms": cfg.cache_ms if encoder == "cached" else cfg.left_context_ms,
            "lip_vertex_diff_mm_mean": round(float(np.mean(diffs)), 3),
            "lip_vertex_diff_mm_max_clip": round(float(np.max(diffs)), 3),
            "compute_rtf_1_thread": round(t_compute / seconds, 4),
        }
        log(
            f"{encoder}, lookahead {la} ms, blocks of {block}: closure {s['closure_recall']:.3f} (offline {out['offline']['closure_recall']:.3f}), "
            f"lip diff {np.mean(diffs):.3f} mm, {t_compute / seconds:.3f} s compute per s of audio"
        )
    return out


# ----------------------------------------------------------------------------- the real server


class Server:
    def __init__(self, model_dir: Path, tmp: Path, threads: int, encoder: str = "cached"):
        tmp.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ)
        env.update(
            {
                "IMITATOR_DATA_DIR": str(tmp / "data"),
                "IMITATOR_API_KEYS": KEY,
                "IMITATOR_PORT": str(self.port),
                "IMITATOR_MODEL_DIR": str(model_dir),
                "IMITATOR_WORKERS": "0",
                "IMITATOR_LOG_LEVEL": "warning",
                "IMITATOR_MAX_STREAMS": "256",
                "IMITATOR_STREAM_THREADS": str(threads),
                "IMITATOR_STREAM_SLOW_TIMEOUT_S": "60",
                "IMITATOR_STREAM_ENCODER": encoder,
            }
        )
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self.log_path = tmp / "server.log"
        with open(self.log_path, "wb") as logf:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "imitator", "serve"],
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=str(ROOT),
            )
        self.startup_s = wait_ready(self.base, self.proc, self.log_path)

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    def stop(self):
        stop_server(self.proc)


async def one_stream(
    url: str, audio: np.ndarray, chunk_ms: int, outputs, delay_s: float = 0.0, block_ms: int = 100
) -> dict:
    """A client at 1x pace; per frames message, the time from sending the chunk that completed it to receipt."""
    import websockets

    await asyncio.sleep(delay_s)
    chunk = int(16000 * chunk_ms / 1000)
    data = (np.clip(audio, -1, 1) * 32767).astype("<i2").tobytes()
    sent: list[float] = []
    lateness, n_frames = [], 0
    async with websockets.connect(url, additional_headers={"Authorization": f"Bearer {KEY}"}, max_size=None) as ws:
        await ws.send(
            json.dumps(
                {
                    "type": "start",
                    "sample_rate": 16000,
                    "encoding": "pcm_s16le",
                    "outputs": list(outputs),
                    "lookahead_ms": 300,
                    "block_ms": block_ms,
                }
            )
        )
        header = json.loads(await ws.recv())
        assert header["type"] == "header", header

        async def send():
            t0 = time.perf_counter()
            for k, s in enumerate(range(0, audio.size, chunk)):
                await asyncio.sleep(max(0.0, t0 + (s + chunk) / 16000 - time.perf_counter()))
                await ws.send(data[2 * s : 2 * (s + chunk)])
                sent.append(time.perf_counter())
            await ws.send(json.dumps({"type": "end"}))

        task = asyncio.create_task(send())
        end = None
        async for raw in ws:
            m = json.loads(raw)
            if m["type"] == "frames":
                k = int(np.ceil(m["audio_s"] * 16000 / chunk - 1e-6)) - 1
                if k < len(sent) and not task.done():  # frames made at the end are not paced
                    lateness.append((time.perf_counter() - sent[k]) * 1e3)
                n_frames += len(m["t"])
            elif m["type"] == "end":
                end = m
            elif m["type"] == "error":
                raise RuntimeError(f"stream error: {m}")
        await task
    return {"lateness_ms": lateness, "frames": n_frames, "stats": end["stats"] if end else None}


def latency(server: Server, audio: np.ndarray, chunks=(20, 100, 500), log=print) -> dict:
    out = {}
    for c in chunks:
        r = asyncio.run(one_stream(server.ws, audio, c, ("arkit", "basis")))
        out[f"{c}ms"] = {
            "chunk_ms": c,
            "latency_ms": pct(r["lateness_ms"]),
            "server_compute_ms_p50": r["stats"]["compute_ms_p50"],
            "server_compute_ms_p99": r["stats"]["compute_ms_p99"],
            "frames": r["frames"],
        }
        log(
            f"chunks of {c} ms: latency p50 {out[f'{c}ms']['latency_ms']['p50']} ms, "
            f"p99 {out[f'{c}ms']['latency_ms']['p99']} ms"
        )
    return out


def concurrency(
    server: Server,
    clips,
    seconds: float = 8.0,
    levels=(1, 2, 4, 6, 8, 10, 12, 16, 20, 24, 32, 40, 50),
    block_ms: int = 100,
    log=print,
) -> dict:
    rng = np.random.default_rng(0)
    audios = []
    for i in range(max(levels)):
        a = clips[i % len(clips)].audio
        reps = int(np.ceil(seconds * 16000 / a.size))
        audios.append(np.tile(a, reps)[: int(seconds * 16000)])
    rss_idle = proc_status_mb(server.proc.pid)["rss_mb"]
    rows, best = [], 0
    for n in levels:

        async def trial():
            tasks = [
                one_stream(server.ws, audios[i], 100, ("arkit", "basis"), float(rng.uniform(0, 1.0)), block_ms)
                for i in range(n)
            ]

            async def sample_rss():
                await asyncio.sleep(1.0 + seconds / 2)
                return proc_status_mb(server.proc.pid)["rss_mb"]

            *res, rss = await asyncio.gather(*tasks, sample_rss(), return_exceptions=True)
            return res, rss

        t0 = time.perf_counter()
        res, rss = asyncio.run(trial())
        errors = [repr(r) for r in res if isinstance(r, BaseException)]
        late = [x for r in res if not isinstance(r, BaseException) for x in r["lateness_ms"]]
        p = pct(late)
        ok = not errors and p.get("p99", 1e9) < TARGETS["lateness_p99_ms_max"]
        row = {
            "streams": n,
            "lateness_ms": p,
            "errors": errors[:3],
            "on_time": ok,
            "rss_mb": rss if not isinstance(rss, BaseException) else None,
            "rss_per_stream_mb": round((rss - rss_idle) / n, 2) if not isinstance(rss, BaseException) else None,
            "wall_s": round(time.perf_counter() - t0, 1),
            "loadavg": list(os.getloadavg()),
        }
        rows.append(row)
        log(
            f"blocks of {block_ms} ms, {n} streams: lateness p50 {p.get('p50')} p99 {p.get('p99')} ms, errors {len(errors)}, "
            f"rss {row['rss_mb']} MB -> {'on time' if ok else 'LATE'}"
        )
        if ok:
            best = n
        else:
            break
    return {
        "rss_idle_mb": rss_idle,
        "levels": rows,
        "max_on_time_streams": best,
        "chunk_ms": 100,
        "block_ms": block_ms,
        "audio_s_per_stream": seconds,
    }


# ----------------------------------------------------------------------------- the whole benchmark


def run(
    model_dir: Path,
    speech_dir: Path,
    out_dir: Path = ROOT / "benchmarks" / "results",
    threads: int = 2,
    log: Callable[[str], None] = print,
) -> dict:
    clips = load_speech_dir(speech_dir)
    res = {
        "benchmark": "stream",
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_commit": _git_commit(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "model_dir": str(model_dir),
        "speech_dir": str(speech_dir),
        "targets": TARGETS,
        "stream_threads": threads,
    }
    res["quality"] = quality(model_dir, clips, log=log)
    with tempfile.TemporaryDirectory(prefix="imitator-bench-stream-") as tmp:
        server = Server(model_dir, Path(tmp) / "cached", threads)
        try:
            res["startup_s"] = round(server.startup_s, 2)
            ten = np.concatenate([c.audio for c in clips[:3]])
            res["latency"] = latency(server, ten, log=log)
            # the default blocks (100 ms: lowest latency) and 500 ms blocks (fewer encoder runs per second)
            res["concurrency"] = concurrency(server, clips, log=log)
            res["concurrency_500ms_blocks"] = concurrency(server, clips, block_ms=500, log=log)
        finally:
            server.stop()
        # the baseline in the same run: the sliding-window encoder (IMITATOR_STREAM_ENCODER=window)
        server = Server(model_dir, Path(tmp) / "window", threads, encoder="window")
        try:
            res["concurrency_500ms_blocks_window"] = concurrency(server, clips, block_ms=500, log=log)
        finally:
            server.stop()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "stream.json").write_text(json.dumps(res, indent=2))
    (out_dir / "stream.md").write_text(markdown(res))
    return res


def markdown(r: dict) -> str:
    q, lat, con, t = r["quality"], r["latency"], r["concurrency"], r["targets"]
    off = q["offline"]
    lines = [
        f"# Live streaming (`python -m benchmarks stream`, {r['started_utc']}, commit {r['git_commit']})",
        "",
        f"{r['machine']['cpus']} CPUs, no GPU; the shipped model; real speech: the {off['clips']} dev clips "
        f"({off['closures']} m/b/p). Server: `python -m imitator serve`, {r['stream_threads']} stream threads.",
        "",
        "## Quality: stream vs offline animation of the same audio",
        "",
        "| animation | closure recall | open-vowel rate | contrast | lip-vertex diff to offline, mm (mean / worst clip) | compute per s of audio (1 thread) |",
        "|---|---|---|---|---|---|",
        f"| offline | {off['closure_recall']:.3f} | {off['open_vowel_rate']:.3f} | {off['contrast']:.3f} | - | - |",
    ]
    for k, s in q.items():
        if k == "offline":
            continue
        reach = "kept keys/values" if s.get("encoder", "window") == "cached" else "sliding window"
        lines.append(
            f"| stream, {s.get('encoder', 'window')} encoder, lookahead {s['lookahead_ms']} ms ({reach} "
            f"{s['left_context_ms']} ms back, blocks of {s['block_frames']} frames) | {s['closure_recall']:.3f} | {s['open_vowel_rate']:.3f} | "
            f"{s['contrast']:.3f} | {s['lip_vertex_diff_mm_mean']:.3f} / {s['lip_vertex_diff_mm_max_clip']:.3f} | "
            f"{s['compute_rtf_1_thread'] * 1000:.0f} ms |"
        )
    lines += [
        "",
        f"Targets: lip-vertex difference <= {t['lip_vertex_diff_mm_max']} mm, closure recall within "
        f"{t['closure_recall_within']} of offline.",
        "",
        "## Latency (one stream, 1x pace, loopback)",
        "",
        "From sending the chunk that made frames final to receiving them. The algorithmic latency comes on "
        "top: the 300 ms lookahead, plus up to one block (100 ms) for the first frame of a block.",
        "",
        "| chunk | latency p50 | latency p99 | server compute per message p50 / p99 |",
        "|---|---|---|---|",
    ]
    for k, s in lat.items():
        lines.append(
            f"| {s['chunk_ms']} ms | {s['latency_ms']['p50']} ms | {s['latency_ms']['p99']} ms | "
            f"{s['server_compute_ms_p50']} / {s['server_compute_ms_p99']} ms |"
        )
    for con, encoder in (
        (r["concurrency"], "cached"),
        (r.get("concurrency_500ms_blocks"), "cached"),
        (r.get("concurrency_500ms_blocks_window"), "window (the baseline)"),
    ):
        if con is None:
            continue
        lines += [
            "",
            f"## Concurrency: {encoder} encoder, blocks of {con.get('block_ms', 100)} ms (streams at 1x, {con['chunk_ms']} ms chunks, "
            f"ARKit + basis outputs, {con['audio_s_per_stream']:.0f} s each)",
            "",
            f"Most streams with every stream's frames on time (p99 lateness < {t['lateness_p99_ms_max']:.0f} ms): "
            f"**{con['max_on_time_streams']}** (target {t['concurrent_streams_min']}). The clients share the 2 cores.",
            "",
            "| streams | lateness p50 | p99 | errors | server RSS | RSS per stream |",
            "|---|---|---|---|---|---|",
        ]
        for row in con["levels"]:
            p = row["lateness_ms"]
            lines.append(
                f"| {row['streams']} | {p.get('p50')} ms | {p.get('p99')} ms | {len(row['errors'])} | "
                f"{row['rss_mb']} MB | {row['rss_per_stream_mb']} MB |"
            )
        lines += ["", f"Server RSS idle: {con['rss_idle_mb']} MB.", ""]
    return "\n".join(lines)
