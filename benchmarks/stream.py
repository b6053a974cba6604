"""`python -m benchmarks stream`: live streaming (`GET /v1/stream`) on this machine (issue 32).

* quality (in process): on the real-speech dev set (split.json's tune / confirm halves and the whole), the
  stream's frames against the offline animation of the same audio (mean lip-vertex difference, mm) and
  closure recall (benchmarks/real_speech.py's definitions), at the quick (300/100) and offline-match
  (700/500) settings, on the default block grid and on the phases a server gives its streams; batched
  frames against one stream alone; the state one stream holds (bytes);
* per-stream compute (in process): N streams stepped in lockstep, their blocks batched (run_blocks), CPU
  ms per second of audio per stream at N = 1, 8, 30, with and without batching, and the batch sizes;
* latency: one stream, audio paced at 1x over loopback, chunks of 20, 100 and 500 ms;
* capacity: N paced streams (100 ms chunks, ARKit + basis outputs) against the real server
  (`python -m imitator serve`, a separate process), with the clients in this process on the *same* cores:
  both pinned with sched_setaffinity (taskset) to 1 core and to 2 cores. Arrivals: all streams starting
  together (the worst case) and starting at random over the first 2 s. Each level runs `repeats` (3) times;
  a level holds when every run has every stream's frames on time (p99 lateness < 100 ms) and no errors,
  and the verdict is the highest level reached with every lower level holding. Per run: lateness p50 /
  p99, server and client CPU (cores, from /proc), server RSS, per-stream compute (the server's end-of-stream
  cpu_ms_per_audio_s) and the batch sizes that formed (streams per batch, from the end-of-stream stats).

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
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from benchmarks.real_speech import _git_commit, load_speech_dir
from benchmarks.service import free_port, pct, proc_status_mb, stop_server, wait_ready
from imitator.service.streams import phase_step

ROOT = Path(__file__).resolve().parent.parent
SHARED_DEV = ROOT.parent / "shared" / "real-speech-dev"  # the dev set with split.json (tune / confirm halves)
TARGETS = {
    "lip_vertex_diff_mm_max": 0.3,
    "closure_recall_within": 0.03,
    "streams_random_min": 30,  # offline-match setting, random arrivals
    "streams_simultaneous_min": 20,  # offline-match setting, simultaneous starts
    "streams_quick_random_min": 16,
    "lateness_p99_ms_max": 100.0,
    "state_mb_per_stream_max": 5.0,
}
KEY = "bench-stream-key"
# the two settings the issue measures: (lookahead ms, block ms)
SETTINGS = {"quick": (300, 100), "match": (700, 500)}
LEVELS = {
    "quick": (1, 2, 4, 8, 12, 16, 20, 24, 30),
    "match": (1, 2, 4, 8, 12, 16, 20, 24, 30, 36, 40, 48),
}
GPU_NOTE = (
    "No GPU was lent to the session that built this benchmark (the device tool's status: not drawn), so "
    "there is no CUDA execution-provider run and no streams-per-GPU figure beside NVIDIA's table."
)


# ----------------------------------------------------------------------------- quality (in process)


def split_of(speech_dir: Path) -> dict[str, list[str]]:
    """The split.json halves (clip stems), from the directory or the shared dev set; {} when there is none."""
    for d in (Path(speech_dir), SHARED_DEV):
        f = d / "split.json"
        if f.exists():
            data = json.loads(f.read_text())
            return {k: [Path(x).stem for x in data[k]] for k in ("tune", "confirm") if k in data}
    return {}


def _stream_clip(an, audio, config, chunk: int = 1600):
    from imitator.runtime.streaming import AnimationStream

    st = AnimationStream(an, None, config)
    blocks = []
    for i in range(0, audio.size, chunk):
        blocks += st.push(audio[i : i + chunk])
    return blocks + st.finish(), st


def quality(
    model_dir: Path,
    clips,
    split: dict[str, list[str]],
    settings: Sequence[str] = ("quick", "match"),
    log: Callable[[str], None] = print,
) -> dict:
    """Stream vs offline on every clip: per setting, on the default grid (phase 0) and on phases spread over the
    block (clip i gets phase i*step mod B, as a server's streams get different ones)."""
    from imitator.face.lip_phones import score_clip, summarise
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.streaming import StreamOptions

    an = Animator(model_dir, threads=1)
    lips, pair = an.topology.lip_vertices, an.topology.inner_lip_pair
    offline = [an.animate(c.audio).vertices for c in clips]
    loaded = {c.name for c in clips}
    halves = {"whole": sorted(loaded), **{h: [n for n in names if n in loaded] for h, names in split.items()}}

    def summary(scores, names) -> dict:
        chosen = [s for s, c in zip(scores, clips, strict=True) if c.name in set(names)]
        return summarise(chosen) if chosen else {}

    off_scores = [
        score_clip(c.name, lip_distance(v, pair) * 1000, c.phones) for c, v in zip(clips, offline, strict=True)
    ]
    out: dict = {
        "offline": {h: summary(off_scores, n) for h, n in halves.items()},
        "halves": {h: len(n) for h, n in halves.items()},
    }
    for name in settings:
        la, block_ms = SETTINGS[name]
        B = max(1, round(block_ms * an.fps / 1000))
        for grid in ("default", "phases"):
            scores, diffs, t_compute, seconds = [], [], 0.0, 0.0
            for i, (c, off) in enumerate(zip(clips, offline, strict=True)):
                phase = 0 if grid == "default" else (i * phase_step(B)) % B
                cfg = StreamOptions(lookahead_ms=la, block_frames=B, phase_frames=phase)
                t0 = time.process_time()
                blocks, st = _stream_clip(an, c.audio, cfg)
                t_compute += time.process_time() - t0
                seconds += c.audio.size / 16000
                v = np.concatenate([b.vertices for b in blocks])
                diffs.append(float(np.linalg.norm(v - off, axis=-1)[:, lips].mean()) * 1000)
                scores.append(score_clip(c.name, lip_distance(v, pair) * 1000, c.phones))
            row = {
                "lookahead_ms": la,
                "block_ms": block_ms,
                "block_frames": B,
                "grid": grid,
                "recall": {h: summary(scores, n).get("closure_recall") for h, n in halves.items()},
                "open_vowel_rate": summarise(scores)["open_vowel_rate"],
                "lip_vertex_diff_mm_mean": round(float(np.mean(diffs)), 3),
                "lip_vertex_diff_mm_max_clip": round(float(np.max(diffs)), 3),
                "compute_ms_per_audio_s_1_thread": round(1000 * t_compute / seconds, 1),
            }
            out[f"{name}_{grid}"] = row
            log(
                f"quality {name} ({la}/{block_ms}) {grid}: lip diff {row['lip_vertex_diff_mm_mean']} mm, "
                "closure recall "
                + ", ".join(
                    f"{h} {v:.3f} (offline {out['offline'][h]['closure_recall']:.3f})" for h, v in row["recall"].items()
                )
            )
    return out


def text_quality(
    model_dir: Path,
    clips,
    split: dict[str, list[str]],
    wrong_offsets: tuple[int, ...] = (7, 3, 13, 20, 29),
    log: Callable[[str], None] = print,
) -> dict:
    """The transcript in a stream (runtime/stream_text.py) at 700/500 beside offline (runtime/text_alignment.py):
    closure recall, open-vowel rate and false closures with and without the clip's own text; near misses of it
    (benchmarks/real_speech.py near_miss_transcripts: used or not); other clips' texts (they must change no
    frame of the stream). benchmarks/real_speech.py's scoring (score / summary), per split.json half."""
    from benchmarks.real_speech import near_miss_transcripts, score
    from benchmarks.real_speech import summary as speech_summary
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.stream_text import Lexicon
    from imitator.runtime.streaming import AnimationStream, StreamOptions
    from imitator.runtime.text_alignment import TranscriptAligner, animate_with_text

    an = Animator(model_dir, threads=1)
    pair = an.topology.inner_lip_pair
    aligner, lexicon = TranscriptAligner(), Lexicon()
    la, block_ms = SETTINGS["match"]
    cfg = StreamOptions(lookahead_ms=la, block_frames=max(1, round(block_ms * an.fps / 1000)))
    loaded = {c.name for c in clips}
    halves = {"whole": sorted(loaded), **{h: [n for n in names if n in loaded] for h, names in split.items()}}

    def stream(audio, text=None):
        st = AnimationStream(an, None, cfg)
        if text is not None:
            st.add_text(text, lexicon)
        blocks = []
        for i in range(0, audio.size, 1600):
            blocks += st.push(audio[i : i + 1600])
        blocks += st.finish()
        return np.concatenate([b.vertices for b in blocks]), st

    rows: dict[str, list] = {"offline": [], "offline_text": [], "stream": [], "stream_text": []}
    used = {"correct": {h: [0, 0] for h in halves}, "near_miss": {h: [0, 0] for h in halves}}
    wrong = {h: {"pairs": 0, "changed_a_frame": 0, "used": 0} for h in halves}
    text_ms, seconds = 0.0, 0.0
    for i, c in enumerate(clips):
        hs = [h for h, names in halves.items() if c.name in names]
        gap = lambda v: lip_distance(v, pair) * 1000  # noqa: E731
        rows["offline"].append(score(c, gap(an.animate(c.audio).vertices)))
        rows["offline_text"].append(score(c, gap(animate_with_text(an, aligner, c.audio, c.meta["text"])[0].vertices)))
        t0 = time.process_time()
        alone, _ = stream(c.audio)
        t1 = time.process_time()
        v, st = stream(c.audio, c.meta["text"])
        text_ms += (time.process_time() - t1 - (t1 - t0)) * 1000
        seconds += c.audio.size / 16000
        rows["stream"].append(score(c, gap(alone)))
        rows["stream_text"].append(score(c, gap(v)))
        for h in hs:
            used["correct"][h][0] += st.text.summary()["used"]
            used["correct"][h][1] += 1
        for text in near_miss_transcripts(c.name, c.meta["text"]).values():
            _, nst = stream(c.audio, text)
            for h in hs:
                used["near_miss"][h][0] += nst.text.summary()["used"]
                used["near_miss"][h][1] += 1
        for off in wrong_offsets:
            w, wst = stream(c.audio, clips[(i + off) % len(clips)].meta["text"])
            for h in hs:
                wrong[h]["pairs"] += 1
                wrong[h]["changed_a_frame"] += not np.array_equal(w, alone)
                wrong[h]["used"] += wst.text.summary()["used"]
    out: dict = {"lookahead_ms": la, "block_ms": block_ms, "halves": {h: len(n) for h, n in halves.items()}}
    for name, scored in rows.items():
        out[name] = {}
        for h, names in halves.items():
            sm = speech_summary([s for s, c in zip(scored, clips, strict=True) if c.name in set(names)])
            out[name][h] = {
                k: sm.get(k) for k in ("closure_recall", "open_vowel_rate", "false_closure_frames", "away_frames")
            }
    out["used"] = {k: {h: {"used": u, "clips": n} for h, (u, n) in v.items()} for k, v in used.items()}
    out["wrong_transcript"] = wrong | {
        "rule": "clip i gets clip i+k's text, k in " + ", ".join(map(str, wrong_offsets))
    }
    out["text_ms_per_audio_s_1_thread"] = round(text_ms / seconds, 1)
    log(
        "text at 700/500: closure recall "
        + ", ".join(
            f"{h} {out['stream'][h]['closure_recall']:.3f} -> {out['stream_text'][h]['closure_recall']:.3f}"
            for h in halves
        )
        + f"; wrong pairs that changed a frame: {wrong['whole']['changed_a_frame']} of {wrong['whole']['pairs']}"
    )
    return out


def state_per_stream(model_dir: Path, clips, log: Callable[[str], None] = print) -> dict:
    """Bytes one stream holds at the offline-match setting, after 10 s and after 25 s of speech (the kept
    keys/values are full from 5 s on)."""
    from imitator.runtime.animator import Animator
    from imitator.runtime.streaming import AnimationStream, StreamOptions

    an = Animator(model_dir, threads=1)
    audio = np.concatenate([c.audio for c in clips])
    out = {}
    for name, (la, block_ms) in SETTINGS.items():
        st = AnimationStream(an, None, StreamOptions(lookahead_ms=la, block_frames=max(1, round(block_ms * 30 / 1000))))
        marks = {}
        for i in range(0, min(audio.size, 25 * 16000), 1600):
            st.push(audio[i : i + 1600])
            sec = (i + 1600) // 16000
            if (i + 1600) % 16000 == 0 and sec in (1, 5, 10, 25):
                marks[f"{sec}s"] = round(st.state_bytes / 1e6, 3)
        out[name] = {"state_mb": marks, "max_mb": max(marks.values())}
        log(f"state per stream, {name}: {marks} MB")
    return out


def batched_compute(
    model_dir: Path, clips, counts: Sequence[int] = (1, 8, 30), seconds: float = 8.0, log: Callable[[str], None] = print
) -> dict:
    """CPU ms per second of audio per stream when N streams are stepped together (100 ms chunks, lockstep:
    every round's due blocks in one run_blocks) at both settings, batched and per stream, with ARKit solved
    for every block (batched: WeightFit.solve_batch); and the batch sizes formed. One thread, in process."""
    from imitator.runtime.animator import Animator
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.stream_batch import BatchStats, run_blocks
    from imitator.runtime.streaming import AnimationStream, StreamOptions

    an = Animator(model_dir, threads=1)
    fit = ArkitSolver().fit(an.generic.template)
    n_s = int(seconds * 16000)
    pool = np.concatenate([c.audio for c in clips])
    out: dict = {}
    for name, (la, block_ms) in SETTINGS.items():
        B = max(1, round(block_ms * 30 / 1000))
        for n in counts:
            for batch in (True, False):
                # each stream its own audio and its own phase, as on a server
                audios = [np.resize(np.roll(pool, -k * 7919), n_s) for k in range(n)]
                streams = [
                    AnimationStream(
                        an, None, StreamOptions(lookahead_ms=la, block_frames=B, phase_frames=(k * phase_step(B)) % B)
                    )
                    for k in range(n)
                ]
                stats = BatchStats()
                t0 = time.thread_time()
                for i in range(0, n_s, 1600):
                    for st, a in zip(streams, audios, strict=True):
                        st.feed(a[i : i + 1600])
                    blocks = run_blocks(streams, batch=batch, stats=stats)
                    flat = [b.vertices - an.generic.template[None] for bl in blocks for b in bl]
                    if batch:
                        fit.solve_batch(flat)
                    else:
                        for d in flat:
                            fit.solve(d)
                cpu = time.thread_time() - t0
                row = {
                    "streams": n,
                    "batched": batch,
                    "cpu_ms_per_audio_s_per_stream": round(1000 * cpu / (n * seconds), 1),
                    "whisper_batch_sizes": {str(k): int(v) for k, v in enumerate(np.bincount(stats.whisper)) if v},
                    "mean_whisper_batch": round(float(np.mean(stats.whisper)), 2) if stats.whisper else None,
                }
                out[f"{name}_{n}_{'batched' if batch else 'alone'}"] = row
                log(
                    f"compute {name} {n} streams {'batched' if batch else 'one by one'}: "
                    f"{row['cpu_ms_per_audio_s_per_stream']} ms per s of audio per stream, "
                    f"mean Whisper batch {row['mean_whisper_batch']}"
                )
    return out


def batching_exactness(model_dir: Path, clips, log: Callable[[str], None] = print) -> dict:
    """Largest difference between a stream's frames in a batch of 4 and alone (the single-stream graphs)."""
    from imitator.runtime.animator import Animator
    from imitator.runtime.stream_batch import run_blocks
    from imitator.runtime.streaming import AnimationStream, StreamOptions

    an = Animator(model_dir, threads=1)
    out = {}
    for name, (la, block_ms) in SETTINGS.items():
        cfg = StreamOptions(lookahead_ms=la, block_frames=max(1, round(block_ms * 30 / 1000)))
        pool = np.concatenate([c.audio for c in clips])
        audios = [np.resize(np.roll(pool, -k * 7919), 8 * 16000 + k * 4800) for k in range(4)]
        together = [AnimationStream(an, None, cfg) for _ in audios]
        alone = [AnimationStream(an, None, cfg) for _ in audios]
        got = [[] for _ in audios]
        ref = [[] for _ in audios]
        for i in range(0, max(a.size for a in audios) + 1600, 1600):
            live = []
            for k, a in enumerate(audios):
                if i < a.size:
                    together[k].feed(a[i : i + 1600])
                    alone[k].feed(a[i : i + 1600])
                elif not together[k].finished:
                    together[k].end()
                    alone[k].end()
                else:
                    continue
                live.append(k)
                ref[k] += run_blocks([alone[k]], batch=False)[0]
            for k, bl in zip(live, run_blocks([together[k] for k in live]), strict=True):
                got[k] += bl
        dv = max(
            float(np.abs(np.concatenate([b.vertices for b in g]) - np.concatenate([b.vertices for b in r])).max())
            for g, r in zip(got, ref, strict=True)
        )
        dw = max(
            float(np.abs(np.concatenate([b.weights for b in g]) - np.concatenate([b.weights for b in r])).max())
            for g, r in zip(got, ref, strict=True)
        )
        out[name] = {"max_vertex_diff_m": dv, "max_weight_diff": dw}
        log(f"batched vs alone, {name}: vertices {dv:.2e} m, weights {dw:.2e}")
    return out


# ----------------------------------------------------------------------------- the real server


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (and its threads) from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Server:
    def __init__(
        self,
        model_dir: Path,
        tmp: Path,
        threads: int,
        cores: Sequence[int] | None = None,
        encoder: str = "cached",
        batch: bool = True,
    ):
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
                "IMITATOR_STREAM_BATCH": "1" if batch else "0",
            }
        )
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self.log_path = tmp / "server.log"
        cmd = [sys.executable, "-m", "imitator", "serve"]
        if cores is not None:  # the server on the same cores as the clients
            cmd = ["taskset", "-c", ",".join(map(str, cores))] + cmd
        with open(self.log_path, "wb") as logf:
            self.proc = subprocess.Popen(
                cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=str(ROOT)
            )
        self.startup_s = wait_ready(self.base, self.proc, self.log_path)

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    def cpu_s(self) -> float:
        return _cpu_s(self.proc.pid)

    def stop(self):
        stop_server(self.proc)


async def one_stream(
    url: str,
    audio: np.ndarray,
    chunk_ms: int,
    outputs,
    delay_s: float = 0.0,
    block_ms: int = 100,
    lookahead_ms: int = 300,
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
                    "lookahead_ms": lookahead_ms,
                    "block_ms": block_ms,
                }
            )
        )
        header = json.loads(await ws.recv())
        assert header["type"] == "header", header

        async def send():
            t0 = time.perf_counter()
            for s in range(0, audio.size, chunk):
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
    return {
        "lateness_ms": lateness,
        "frames": n_frames,
        "stats": end["stats"] if end else None,
        "phase": header.get("block_phase_frames"),
    }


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


def trial(server: Server, audios, n: int, setting: str, arrivals: str, rng, seconds: float) -> dict:
    """One run of n streams; -> lateness, errors, CPU of server and clients, RSS, per-stream compute, batch sizes."""
    la, block_ms = SETTINGS[setting]
    delays = np.zeros(n) if arrivals == "simultaneous" else rng.uniform(0, 2.0, n)

    async def go():
        tasks = [
            one_stream(server.ws, audios[i], 100, ("arkit", "basis"), float(delays[i]), block_ms, la) for i in range(n)
        ]

        async def sample_rss():
            await asyncio.sleep(2.0 + seconds / 2)
            return proc_status_mb(server.proc.pid)["rss_mb"]

        return await asyncio.gather(*tasks, sample_rss(), return_exceptions=True)

    s0, c0, w0 = server.cpu_s(), time.process_time(), time.perf_counter()
    *res, rss = asyncio.run(go())
    wall = time.perf_counter() - w0
    s1, c1 = server.cpu_s(), time.process_time()
    ok = [r for r in res if not isinstance(r, BaseException)]
    errors = [repr(r) for r in res if isinstance(r, BaseException)]
    late = [x for r in ok for x in r["lateness_ms"]]
    per_stream_p99 = [float(np.percentile(r["lateness_ms"], 99)) for r in ok if r["lateness_ms"]]
    sizes: dict[str, int] = {}
    for r in ok:
        for k, v in (r["stats"] or {}).get("batch_streams", {}).items():
            sizes[k] = sizes.get(k, 0) + v
    cpu = [r["stats"]["cpu_ms_per_audio_s"] for r in ok if r["stats"] and r["stats"].get("cpu_ms_per_audio_s")]
    p = pct(late)
    return {
        "lateness_ms": p,
        "worst_stream_p99_ms": round(max(per_stream_p99), 1) if per_stream_p99 else None,
        "errors": errors[:3],
        "n_errors": len(errors),
        # the bar is every stream's p99, not the pooled one (one slow stream hides in a pooled p99)
        "on_time": not errors and bool(per_stream_p99) and max(per_stream_p99) < TARGETS["lateness_p99_ms_max"],
        "server_cpu_cores": round((s1 - s0) / wall, 2),
        "client_cpu_cores": round((c1 - c0) / wall, 2),
        "rss_mb": rss if not isinstance(rss, BaseException) else None,
        "server_cpu_ms_per_audio_s_per_stream": round(float(np.mean(cpu)), 1) if cpu else None,
        "batch_streams": dict(sorted(sizes.items(), key=lambda kv: int(kv[0]))),
        "phases": sorted({r["phase"] for r in ok if r.get("phase") is not None}),
        "wall_s": round(wall, 1),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def capacity(
    server: Server,
    clips,
    setting: str,
    arrivals: str,
    levels: Sequence[int],
    repeats: int = 3,
    seconds: float = 8.0,
    log=print,
) -> dict:
    """Levels in order, each `repeats` times; a level holds when every run is on time; stops at the first level that
    does not (its failing run is kept)."""
    rng = np.random.default_rng(0)
    pool = np.concatenate([c.audio for c in clips])
    n_s = int(seconds * 16000)
    audios = [np.resize(np.roll(pool, -k * 7919), n_s) for k in range(max(levels))]
    # one stream first, so that the graphs every stream shares are loaded before the idle RSS is read
    asyncio.run(
        one_stream(
            server.ws, audios[0][:32000], 100, ("arkit", "basis"), 0.0, SETTINGS[setting][1], SETTINGS[setting][0]
        )
    )
    rss_idle = proc_status_mb(server.proc.pid)["rss_mb"]
    rows, verdict = [], 0
    for n in levels:
        runs = []
        for _ in range(repeats):
            r = trial(server, audios, n, setting, arrivals, rng, seconds)
            r["rss_per_stream_mb"] = round((r["rss_mb"] - rss_idle) / n, 2) if r["rss_mb"] is not None else None
            runs.append(r)
            log(
                f"{setting} {arrivals} {n} streams: lateness p50 {r['lateness_ms'].get('p50')} "
                f"p99 {r['lateness_ms'].get('p99')} ms, "
                f"errors {r['n_errors']}, server {r['server_cpu_cores']} cores, clients {r['client_cpu_cores']}, "
                f"{r['server_cpu_ms_per_audio_s_per_stream']} ms/s per stream, batches {r['batch_streams']} -> "
                f"{'on time' if r['on_time'] else 'LATE'}"
            )
            if not r["on_time"]:
                break
        holds = len(runs) == repeats and all(r["on_time"] for r in runs)
        rows.append({"streams": n, "holds": holds, "runs": runs})
        if not holds:
            break
        verdict = n
    return {
        "setting": setting,
        "arrivals": arrivals,
        "repeats": repeats,
        "levels": rows,
        "verdict": verdict,
        "rss_idle_mb": rss_idle,
        "audio_s_per_stream": seconds,
    }


# ----------------------------------------------------------------------------- the whole benchmark


def run(
    model_dir: Path,
    speech_dir: Path,
    out_dir: Path = ROOT / "benchmarks" / "results",
    threads: int = 2,
    parts: Sequence[str] = ("quality", "compute", "latency", "capacity"),
    cores: Sequence[int] = (1, 2),
    settings: Sequence[str] = ("quick", "match"),
    arrivals: Sequence[str] = ("random", "simultaneous"),
    levels: Sequence[int] | None = None,
    repeats: int = 3,
    seconds: float = 8.0,
    clips_limit: int | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    clips = load_speech_dir(speech_dir)
    if clips_limit:
        clips = clips[:clips_limit]
    split = split_of(speech_dir)
    available = sorted(os.sched_getaffinity(0))
    res: dict = {
        "benchmark": "stream",
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_commit": _git_commit(),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_at_start": [round(x, 2) for x in os.getloadavg()],
        },
        "gpu": GPU_NOTE,
        "model_dir": str(model_dir),
        "speech_dir": str(speech_dir),
        "clips": len(clips),
        "targets": TARGETS,
        "stream_threads": threads,
        "repeats": repeats,
    }
    if "quality" in parts:
        res["quality"] = quality(model_dir, clips, split, settings, log=log)
        res["state"] = state_per_stream(model_dir, clips, log=log)
        res["exactness"] = batching_exactness(model_dir, clips, log=log)
    if "compute" in parts:
        res["compute"] = batched_compute(model_dir, clips, log=log)
    if "text" in parts:
        res["text"] = text_quality(model_dir, clips, split, log=log)
    own = os.sched_getaffinity(0)
    with tempfile.TemporaryDirectory(prefix="imitator-bench-stream-") as tmp:
        if "latency" in parts:
            server = Server(model_dir, Path(tmp) / "latency", threads)
            try:
                res["latency"] = latency(server, np.concatenate([c.audio for c in clips[:3]]), log=log)
            finally:
                server.stop()
        if "capacity" in parts:
            res["capacity"] = {}
            for n_cores in cores:
                pinned = available[:n_cores]
                os.sched_setaffinity(0, pinned)  # the clients on the server's cores
                server = Server(model_dir, Path(tmp) / f"cores{n_cores}", min(threads, n_cores), cores=pinned)
                try:
                    for setting in settings:
                        for arr in arrivals:
                            lv = levels or LEVELS[setting]
                            res["capacity"][f"{n_cores}core_{setting}_{arr}"] = {
                                "cores": n_cores,
                                **capacity(server, clips, setting, arr, lv, repeats, seconds, log=log),
                            }
                finally:
                    server.stop()
                    os.sched_setaffinity(0, own)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = _merged_with_earlier(out_dir / "stream.json", res)
    (out_dir / "stream.json").write_text(json.dumps(res, indent=2))
    (out_dir / "stream.md").write_text(markdown(res))
    return res


def _merged_with_earlier(path: Path, res: dict) -> dict:
    """The parts this run did not measure are kept from the earlier results file, each with the commit and time
    it was measured at (a capacity rerun on a quiet machine must not drop the quality rows)."""
    if not path.exists():
        return res
    try:
        earlier = json.loads(path.read_text())
    except ValueError:
        return res
    kept = {}
    if "capacity" in res and "capacity" in earlier:  # a slice of the capacity grid keeps the other slices
        res["capacity"] = {**earlier["capacity"], **res["capacity"]}
    for key in ("quality", "state", "exactness", "compute", "latency", "capacity", "text"):
        if key not in res and key in earlier:
            res[key] = earlier[key]
            kept[key] = earlier.get("parts_measured_at", {}).get(key) or {
                "git_commit": earlier.get("git_commit"),
                "started_utc": earlier.get("started_utc"),
            }
    now = {"git_commit": res.get("git_commit"), "started_utc": res.get("started_utc")}
    res["parts_measured_at"] = {
        **kept,
        **{
            k: now
            for k in res
            if k in ("quality", "state", "exactness", "compute", "latency", "capacity", "text") and k not in kept
        },
    }
    return res


def _f(x, fmt="{:.3f}"):
    return "-" if x is None else fmt.format(x)


def markdown(r: dict) -> str:
    t = r["targets"]
    lines = [
        f"# Live streaming (`python -m benchmarks stream`, {r['started_utc']}, commit {r['git_commit']})",
        "",
        f"{r['machine']['cpus']} CPUs (load average at the start {r['machine'].get('loadavg_at_start')}); "
        f"the shipped model; real speech: {r['clips']} dev clips. Server: `python -m imitator serve`, "
        f"{r['stream_threads']} stream threads (fewer when pinned to fewer cores). {r.get('gpu', '')}",
        "",
    ]
    q = r.get("quality")
    if q:
        halves = list(q["halves"])
        lines += [
            "## Quality: stream vs offline animation of the same audio",
            "",
            "Closure recall on split.json's halves and the whole set ("
            + ", ".join(f"{h}: {n} clips" for h, n in q["halves"].items())
            + "). *phases*: clip i streamed on phase i*step mod B (step 3 frames for 500 ms blocks, 1 for 100 ms), "
            "as a server's concurrent streams are.",
            "",
            "| animation | "
            + " | ".join(f"closure recall, {h}" for h in halves)
            + " | lip-vertex diff to offline, mm (mean / worst clip) | compute per s of audio (1 thread) |",
            "|---|" + "---|" * len(halves) + "---|---|",
            "| offline | " + " | ".join(_f(q["offline"][h].get("closure_recall")) for h in halves) + " | - | - |",
        ]
        for k, s in q.items():
            if k in ("offline", "halves"):
                continue
            lines.append(
                f"| stream {s['lookahead_ms']}/{s['block_ms']} ms, {s['grid']} grid | "
                + " | ".join(_f(s["recall"].get(h)) for h in halves)
                + f" | {s['lip_vertex_diff_mm_mean']:.3f} / {s['lip_vertex_diff_mm_max_clip']:.3f} "
                f"| {s['compute_ms_per_audio_s_1_thread']:.0f} ms |"
            )
        lines += [
            "",
            f"Targets: lip-vertex difference <= {t['lip_vertex_diff_mm_max']} mm at 700/500, "
            f"closure recall within {t['closure_recall_within']} of offline.",
            "",
        ]
    if r.get("exactness"):
        lines += [
            "Batched (4 streams) against alone: "
            + "; ".join(
                f"{k}: vertices {v['max_vertex_diff_m']:.1e} m, weights {v['max_weight_diff']:.1e}"
                for k, v in r["exactness"].items()
            )
            + " (target <= 1e-4).",
            "",
        ]
    if r.get("state"):
        lines += [
            "State one stream holds (bytes of its arrays): "
            + "; ".join(f"{k}: {v['state_mb']} MB" for k, v in r["state"].items())
            + f" (target < {t['state_mb_per_stream_max']} MB).",
            "",
        ]
    c = r.get("compute")
    if c:
        lines += [
            "## Per-stream compute (in process, 1 thread, ARKit solved for every block)",
            "",
            "| setting | streams | batched: ms per s of audio per stream | one by one | mean Whisper batch |",
            "|---|---|---|---|---|",
        ]
        for k, row in c.items():
            if not row["batched"]:
                continue
            alone = c.get(k.replace("_batched", "_alone"), {})
            lines.append(
                f"| {k.split('_')[0]} | {row['streams']} | {row['cpu_ms_per_audio_s_per_stream']} "
                f"| {alone.get('cpu_ms_per_audio_s_per_stream')} | {row['mean_whisper_batch']} |"
            )
        lines.append("")
    tx = r.get("text")
    if tx:
        lines += text_markdown(tx)
    lat = r.get("latency")
    if lat:
        lines += [
            "## Latency (one stream, 1x pace, loopback, 300/100)",
            "",
            "| chunk | latency p50 | latency p99 | server compute per message p50 / p99 |",
            "|---|---|---|---|",
        ]
        for s in lat.values():
            lines.append(
                f"| {s['chunk_ms']} ms | {s['latency_ms']['p50']} ms | {s['latency_ms']['p99']} ms "
                f"| {s['server_compute_ms_p50']} / {s['server_compute_ms_p99']} ms |"
            )
        lines.append("")
    cap = r.get("capacity")
    if cap:
        lines += [
            "## Capacity (paced streams, 100 ms chunks, ARKit + basis, clients pinned to the server's cores)",
            "",
            f"A level holds when in all {r['repeats']} runs every stream's p99 lateness is < "
            f"{t['lateness_p99_ms_max']:.0f} ms and no stream failed; the verdict is the highest level that holds.",
            "",
            "| cores | setting | arrivals | verdict | at the verdict: lateness p50 / p99 | server / client CPU (cores) "
            "| server ms per s of audio per stream | batches (streams: messages) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for v in cap.values():
            held = [lv for lv in v["levels"] if lv["holds"]]
            last = held[-1]["runs"][-1] if held else (v["levels"][0]["runs"][-1] if v["levels"] else None)
            if last is None:
                continue
            p = last["lateness_ms"]
            lines.append(
                f"| {v['cores']} | {v['setting']} {SETTINGS[v['setting']][0]}/{SETTINGS[v['setting']][1]} "
                f"| {v['arrivals']} | **{v['verdict']}** | "
                f"{p.get('p50')} / {p.get('p99')} ms | {last['server_cpu_cores']} / {last['client_cpu_cores']} "
                f"| {last['server_cpu_ms_per_audio_s_per_stream']} | {last['batch_streams']} |"
            )
        lines += [
            "",
            "Every run:",
            "",
            "| cores | setting | arrivals | streams | run | p50 | p99 | worst stream p99 | errors "
            "| server / client cores | ms/s per stream | RSS per stream | batches |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for v in cap.values():
            for lv in v["levels"]:
                for i, run_ in enumerate(lv["runs"]):
                    p = run_["lateness_ms"]
                    lines.append(
                        f"| {v['cores']} | {v['setting']} | {v['arrivals']} | {lv['streams']} | {i + 1} "
                        f"| {p.get('p50')} | {p.get('p99')} | {run_['worst_stream_p99_ms']} | {run_['n_errors']} | "
                        f"{run_['server_cpu_cores']} / {run_['client_cpu_cores']} "
                        f"| {run_['server_cpu_ms_per_audio_s_per_stream']} | {run_['rss_per_stream_mb']} MB "
                        f"| {run_['batch_streams']} |"
                    )
        lines += ["", scaling_note(cap), ""]
    return "\n".join(lines)


def text_markdown(tx: dict) -> list[str]:
    """The transcript part's table (`--parts text`)."""
    halves = list(tx["halves"])
    lines = [
        f"## The transcript in a stream ({tx['lookahead_ms']}/{tx['block_ms']} ms, runtime/stream_text.py)",
        "",
        "Closure recall / open-vowel rate / false-closure frames (closed away from any m/b/p), per half ("
        + ", ".join(f"{h}: {n} clips" for h, n in tx["halves"].items())
        + "). Offline with text: pocketsphinx forced alignment (runtime/text_alignment.py).",
        "",
        "| animation | " + " | ".join(halves) + " |",
        "|---|" + "---|" * len(halves),
    ]
    names = {
        "offline": "offline, audio only",
        "offline_text": "offline, with the text",
        "stream": "stream, audio only",
        "stream_text": "stream, with the text",
    }
    for k, label in names.items():
        cells = [
            f"{_f(v['closure_recall'])} / {_f(v['open_vowel_rate'])} / {v['false_closure_frames']}"
            for v in (tx[k][h] for h in halves)
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    u, w = tx["used"], tx["wrong_transcript"]
    lines += [
        "| stream: correct texts used | "
        + " | ".join(f"{u['correct'][h]['used']} of {u['correct'][h]['clips']}" for h in halves)
        + " |",
        "| stream: near misses used | "
        + " | ".join(f"{u['near_miss'][h]['used']} of {u['near_miss'][h]['clips']}" for h in halves)
        + " |",
        "| stream: wrong texts that changed a frame | "
        + " | ".join(f"{w[h]['changed_a_frame']} of {w[h]['pairs']}" for h in halves)
        + " |",
        "",
        f"Wrong texts: {w['rule']}. The text's added compute: {tx['text_ms_per_audio_s_1_thread']} ms per s of "
        "audio (1 thread).",
        "",
    ]
    return lines


def scaling_note(cap: dict) -> str:
    """What N cores should give, from the 1- and 2-core verdicts and the per-stream compute."""
    parts = []
    for setting in SETTINGS:
        for arr in ("random", "simultaneous"):
            one, two = cap.get(f"1core_{setting}_{arr}"), cap.get(f"2core_{setting}_{arr}")
            if not one or not two:
                continue
            held = [lv for lv in two["levels"] if lv["holds"]]
            ms = held[-1]["runs"][-1]["server_cpu_ms_per_audio_s_per_stream"] if held else None
            per_core = two["verdict"] / 2
            parts.append(
                f"{setting}/{arr}: 1 core {one['verdict']}, 2 cores {two['verdict']} streams"
                + (f" (x{two['verdict'] / one['verdict']:.2f})" if one["verdict"] else "")
                + f"; N cores should give about {per_core:.0f} x N"
                + (
                    f" (the arithmetic bound at {ms} ms per s of audio per stream, "
                    f"clients elsewhere: {1000 / ms:.0f} x N)"
                    if ms
                    else ""
                )
            )
    return (
        "Scaling: "
        + "; ".join(parts)
        + ". The clients share the cores here; with clients elsewhere a core carries more."
        if parts
        else ""
    )
