"""Service benchmark (`python -m benchmarks service`): writes benchmarks/results/service.json and service.md.

Runs the REAL service (`python -m imitator serve`, one uvicorn process) as a subprocess on a
free loopback port, with a temporary IMITATOR_DATA_DIR and a generated IMITATOR_API_KEYS key, on the
shipped default model (assets/default_model/export), and measures over HTTP on loopback:

* rss: resident memory (VmRSS from /proc/PID/status; VmHWM = peak) of the API process after start-up,
  after a warm-up request, and after the load test; target <= 300 MB. Also whether torch is mapped into
  the API process (/proc/PID/maps: any libtorch*.so or a path under site-packages/torch/): must be false.
* sequential: N POST /v1/animations (multipart WAV of `seconds` s of speech -> GLB), one after another,
  p50/p90/p99 ms (target p50 <= 200 ms on 2 cores), plus GET of each GLB.
* concurrent: C requests at once from an httpx.AsyncClient (C connections); every one must get a 2xx.
  The service runs IMITATOR_MAX_CONCURRENT_ANIMATIONS animations at once (a semaphore in
  service/engine.py; the route is a sync endpoint, so waiting requests hold a thread of the AnyIO pool,
  40 by default) and the rest wait up to 120 s for a slot (then 503 `busy`). Latency under load
  therefore includes queueing: p50 ~ C/2 x one animation, p99 ~ C x one animation.

Bounded: each request has a timeout, the loop counts are fixed, the server is stopped (terminate, then
kill) in a `finally`, also on error. Percentiles use numpy's linear interpolation; with 20 samples p99
is close to the maximum.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from harness.audio import wav_bytes
from imitator.constants import SAMPLE_RATE

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL_DIR = ROOT / "assets" / "default_model" / "export"
RSS_TARGET_MB = 300.0
P50_TARGET_MS = 200.0
REQUEST_TIMEOUT_S = 300.0  # per request (a queued request may wait up to 120 s server-side)
READY_TIMEOUT_S = 120.0

SENTENCES = [
    "The quick brown fox jumps over the lazy dog near the river bank.",
    "Please call Stella and ask her to bring these things with her from the store.",
    "She sells sea shells by the sea shore, and the shells she sells are surely sea shells.",
    "We will meet again tomorrow morning at the old station before the train leaves.",
    "Bright lamps were placed along the path so that nobody would lose the way home.",
]


def _log_default(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- audio --------------------------------------------------------------------------------------


def speech_audio(seconds: float) -> tuple[np.ndarray, str]:
    """`seconds` s of 16 kHz speech from the project's TTS (espeak-ng), sentences concatenated with
    short pauses; a speech-like synthetic signal if no synthesiser is installed. Returns (audio, source)."""
    n = int(round(seconds * SAMPLE_RATE))
    try:
        from imitator.corpus.tts import Voice, synthesize

        voice = Voice("espeak", "en-us")
        pause = np.zeros(int(0.15 * SAMPLE_RATE), np.float32)
        parts, total, i = [], 0, 0
        while total < n and i < 200:
            a = synthesize(SENTENCES[i % len(SENTENCES)], voice).audio.astype(np.float32)
            parts += [a, pause]
            total += len(a) + len(pause)
            i += 1
        x = np.concatenate(parts)
        if len(x) >= n:
            return x[:n], f"corpus.tts espeak-ng voice {voice.id}, {i} sentences"
    except Exception as e:  # no synthesiser installed: fall back, and say so
        _log_default(f"TTS unavailable ({type(e).__name__}: {e}); using a speech-like signal")
    from benchmarks.speed import speechlike

    return speechlike(seconds, sr=SAMPLE_RATE), "benchmarks.speed.speechlike (no TTS available)"


# --- process introspection ----------------------------------------------------------------------


def proc_status_mb(pid: int) -> dict:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) / 1024.0  # kB -> MiB
    return {"rss_mb": round(out.get("VmRSS", float("nan")), 1), "peak_rss_mb": round(out.get("VmHWM", float("nan")), 1)}


def mapped_libraries(pid: int) -> list[str]:
    paths = set()
    with open(f"/proc/{pid}/maps") as f:
        for line in f:
            parts = line.split(None, 5)
            if len(parts) == 6 and parts[5].strip().startswith("/"):
                paths.add(parts[5].strip())
    return sorted(paths)


def torch_check(pid: int) -> dict:
    libs = mapped_libraries(pid)
    torch_libs = [p for p in libs if "libtorch" in Path(p).name or "/site-packages/torch/" in p]
    ort_libs = [p for p in libs if "onnxruntime" in p]
    return {
        "torch_loaded": bool(torch_libs),
        "torch_mapped_files": torch_libs[:10],
        "onnxruntime_loaded": bool(ort_libs),  # positive control: the check does see the runtime's libs
        "method": "/proc/PID/maps: any libtorch*.so or a file under site-packages/torch/",
    }


# --- helpers ------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs, np.float64)
    return {
        "n": int(a.size),
        "p50": round(float(np.percentile(a, 50)), 1),
        "p90": round(float(np.percentile(a, 90)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
        "mean": round(float(a.mean()), 1),
        "min": round(float(a.min()), 1),
        "max": round(float(a.max()), 1),
    }


def _loadavg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def stop_server(proc: subprocess.Popen, grace_s: float = 10.0) -> int | None:
    from imitator.service.processes import terminate

    terminate(proc, grace_s)
    return proc.returncode


def wait_ready(base: str, proc: subprocess.Popen, log_path: Path, timeout_s: float = READY_TIMEOUT_S) -> float:
    import httpx

    t0 = time.perf_counter()
    deadline = t0 + timeout_s
    last = None
    while time.perf_counter() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(
                f"the service exited with {proc.returncode} before it was ready:\n"
                + log_path.read_text(errors="replace")[-2000:]
            )
        try:
            r = httpx.get(f"{base}/readyz", timeout=2.0)
            if r.status_code == 200:
                return time.perf_counter() - t0
            last = f"{r.status_code} {r.text[:300]}"
        except httpx.HTTPError as e:
            last = f"{type(e).__name__}"
        time.sleep(0.1)
    raise RuntimeError(f"the service was not ready after {timeout_s:.0f} s (last /readyz: {last})")


# --- benchmark ----------------------------------------------------------------------------------


def run_benchmark(
    out_dir: Path = ROOT / "benchmarks" / "results",
    requests: int = 20,
    concurrency: int = 32,
    seconds: float = 10.0,
    model_dir: Path = DEFAULT_MODEL_DIR,
    threads: int = 1,
    max_concurrent: int = 1,
    log: Callable[[str], None] = _log_default,
) -> dict:
    import httpx

    if requests < 1 or concurrency < 1 or seconds <= 0:
        raise ValueError("requests and concurrency must be >= 1, seconds > 0")
    model_dir = Path(model_dir)
    if not model_dir.is_absolute() and not model_dir.exists():
        model_dir = ROOT / model_dir
    model_dir = model_dir.resolve()
    if not (model_dir / "metadata.json").exists():
        raise FileNotFoundError(f"no exported model at {model_dir} (metadata.json missing)")
    audio, audio_source = speech_audio(seconds)
    body = wav_bytes(audio)
    log(f"audio: {len(audio) / SAMPLE_RATE:.2f} s ({audio_source}), {len(body) / 1e6:.2f} MB WAV")

    key = "bench-" + secrets.token_hex(16)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {key}"}
    files = {"audio": ("speech.wav", body, "audio/wav")}
    settings = {
        "IMITATOR_THREADS": threads,
        "IMITATOR_MAX_CONCURRENT_ANIMATIONS": max_concurrent,
        "IMITATOR_WORKERS": 0,
        "uvicorn_workers": 1,
        "IMITATOR_LOG_LEVEL": "warning",
        "IMITATOR_MODEL_DIR": str(model_dir.relative_to(ROOT) if model_dir.is_relative_to(ROOT) else model_dir),
        "anyio_threadpool_tokens": 40,
    }

    res: dict = {
        "benchmark": "service",
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "loadavg_at_start": _loadavg(),
        },
        "settings": settings,
        "audio": {
            "seconds": round(len(audio) / SAMPLE_RATE, 3),
            "sample_rate": SAMPLE_RATE,
            "format": "WAV 16-bit mono",
            "bytes": len(body),
            "source": audio_source,
        },
        "targets": {"idle_rss_mb_max": RSS_TARGET_MB, "sequential_p50_ms_max": P50_TARGET_MS},
    }

    with tempfile.TemporaryDirectory(prefix="imitator-bench-service-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ)
        env.update(
            {
                "IMITATOR_DATA_DIR": str(tmp / "data"),
                "IMITATOR_API_KEYS": key,
                "IMITATOR_HOST": "127.0.0.1",
                "IMITATOR_PORT": str(port),
                "IMITATOR_MODEL_DIR": str(model_dir),
                "IMITATOR_THREADS": str(threads),
                "IMITATOR_MAX_CONCURRENT_ANIMATIONS": str(max_concurrent),
                "IMITATOR_WORKERS": "0",
                "IMITATOR_LOG_LEVEL": "warning",
            }
        )
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        log_path = tmp / "server.log"
        cmd = [sys.executable, "-m", "imitator", "serve"]
        with open(log_path, "wb") as logf:
            proc = subprocess.Popen(
                cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=str(ROOT)
            )
        try:
            res["startup_s"] = round(wait_ready(base, proc, log_path), 2)
            res["server"] = {"command": "python -m imitator serve", "pid_is_api_process": True}
            log(f"service ready on {base} after {res['startup_s']} s (pid {proc.pid})")
            time.sleep(1.0)
            rss = {"after_startup": proc_status_mb(proc.pid)}

            with httpx.Client(base_url=base, headers=headers, timeout=REQUEST_TIMEOUT_S) as c:

                def one(download: bool) -> tuple[float, float, int]:
                    t0 = time.perf_counter()
                    r = c.post("/v1/animations", files=files, data={"format": "glb"})
                    t_post = (time.perf_counter() - t0) * 1000
                    if r.status_code != 201:
                        raise RuntimeError(f"POST /v1/animations -> {r.status_code}: {r.text[:500]}")
                    t_get, size = float("nan"), 0
                    if download:
                        t1 = time.perf_counter()
                        g = c.get(r.json()["urls"]["glb"])
                        t_get = (time.perf_counter() - t1) * 1000
                        if g.status_code != 200 or g.content[:4] != b"glTF":
                            raise RuntimeError(f"GET glb -> {g.status_code}")
                        size = len(g.content)
                    return t_post, t_get, size

                _, _, glb_size = one(download=True)  # warm-up (not counted)
                meta = c.post("/v1/animations", files=files, data={"format": "glb"}).json()
                res["animation"] = {k: meta.get(k) for k in ("frames", "fps", "duration_s", "format")}
                res["animation"]["glb_bytes"] = glb_size
                time.sleep(0.5)
                rss["after_warmup"] = proc_status_mb(proc.pid)
                res["torch_check"] = torch_check(proc.pid)
                log(
                    f"RSS after start-up {rss['after_startup']['rss_mb']} MB, after warm-up "
                    f"{rss['after_warmup']['rss_mb']} MB; torch loaded: {res['torch_check']['torch_loaded']}"
                )

                posts, gets = [], []
                for _ in range(requests):
                    tp, tg, _ = one(download=True)
                    posts.append(tp)
                    gets.append(tg)
                seq = {
                    "requests": requests,
                    "post_ms": pct(posts),
                    "glb_get_ms": pct(gets),
                    "post_plus_get_ms": pct([a + b for a, b in zip(posts, gets, strict=True)]),
                }
                res["sequential"] = seq
                log(
                    f"sequential x{requests}: POST p50 {seq['post_ms']['p50']} p90 {seq['post_ms']['p90']} "
                    f"p99 {seq['post_ms']['p99']} ms; GET glb p50 {seq['glb_get_ms']['p50']} ms"
                )

            async def load() -> dict:
                limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
                async with httpx.AsyncClient(
                    base_url=base, headers=headers, timeout=REQUEST_TIMEOUT_S, limits=limits
                ) as ac:

                    async def req() -> tuple[int | None, float, str | None]:
                        t0 = time.perf_counter()
                        try:
                            r = await ac.post("/v1/animations", files=files, data={"format": "glb"})
                            return r.status_code, (time.perf_counter() - t0) * 1000, None
                        except httpx.HTTPError as e:
                            return None, (time.perf_counter() - t0) * 1000, f"{type(e).__name__}: {e}"

                    t0 = time.perf_counter()
                    out = await asyncio.gather(*[req() for _ in range(concurrency)])
                    wall = time.perf_counter() - t0
                codes = [s for s, _, _ in out]
                ok = [ms for s, ms, _ in out if s is not None and 200 <= s < 300]
                errors = sorted({e for _, _, e in out if e})
                return {
                    "requests": concurrency,
                    "ok": len(ok),
                    "non_2xx": sum(1 for s in codes if s is not None and not 200 <= s < 300),
                    "transport_errors": sum(1 for s in codes if s is None),
                    "status_counts": {str(k): codes.count(k) for k in sorted(set(codes), key=str)},
                    "error_messages": errors[:5],
                    "latency_ms": pct(ok),
                    "wall_s": round(wall, 3),
                    "throughput_rps": round(len(ok) / wall, 2) if wall > 0 else None,
                    "note": f"{max_concurrent} animation(s) run at once; the rest queue in the service",
                }

            conc = asyncio.run(load())
            res["concurrent"] = conc
            rss["after_load"] = proc_status_mb(proc.pid)
            res["rss"] = rss
            log(
                f"concurrent x{concurrency}: ok {conc['ok']} non-2xx {conc['non_2xx']} transport errors "
                f"{conc['transport_errors']}; p50 {conc['latency_ms'].get('p50')} p99 {conc['latency_ms'].get('p99')} "
                f"ms; wall {conc['wall_s']} s"
            )
        finally:
            res.setdefault("server", {})["exit_code"] = stop_server(proc)
            res["server"]["log_tail"] = log_path.read_text(errors="replace")[-1500:] if log_path.exists() else ""

    res["machine"]["loadavg_at_end"] = _loadavg()
    idle = res["rss"]["after_warmup"]["rss_mb"]
    res["checks"] = {
        "idle_rss_ok": bool(idle <= RSS_TARGET_MB),
        "torch_not_loaded": not res["torch_check"]["torch_loaded"],
        "sequential_p50_ok": bool(res["sequential"]["post_ms"]["p50"] <= P50_TARGET_MS),
        "concurrent_all_ok": res["concurrent"]["ok"] == concurrency,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "service.json").write_text(json.dumps(res, indent=2) + "\n")
    (out_dir / "service.md").write_text(render_md(res))
    return res


def render_md(r: dict) -> str:
    s, c, rss, st = r["sequential"], r["concurrent"], r["rss"], r["settings"]
    ok = lambda b: "yes" if b else "**no**"  # noqa: E731
    la = r["machine"].get("loadavg_at_start")
    lines = [
        "# Service benchmark",
        "",
        f"`python -m benchmarks service` on {r['started_utc']}: the real service (`python -m imitator serve`, "
        f"1 uvicorn process) on loopback, {r['machine']['cpus']} CPUs (load average at start: {la}).",
        f"Model `{st['IMITATOR_MODEL_DIR']}`; IMITATOR_THREADS={st['IMITATOR_THREADS']}, "
        f"IMITATOR_MAX_CONCURRENT_ANIMATIONS={st['IMITATOR_MAX_CONCURRENT_ANIMATIONS']}, IMITATOR_WORKERS=0 "
        f"(no enrolment), start-up to ready {r['startup_s']} s.",
        f"Audio: {r['audio']['seconds']} s, {r['audio']['format']} ({r['audio']['bytes'] / 1e6:.2f} MB), "
        f"{r['audio']['source']}.",
        "",
        "| measure | value | target | ok |",
        "|---|---|---|---|",
        f"| API RSS after start-up | {rss['after_startup']['rss_mb']} MB | | |",
        f"| API RSS after a warm-up request (idle) | {rss['after_warmup']['rss_mb']} MB | <= "
        f"{r['targets']['idle_rss_mb_max']:g} MB | {ok(r['checks']['idle_rss_ok'])} |",
        f"| API RSS after the load test (peak {rss['after_load']['peak_rss_mb']} MB) | "
        f"{rss['after_load']['rss_mb']} MB | | |",
        f"| torch mapped in the API process | {r['torch_check']['torch_loaded']} (onnxruntime: "
        f"{r['torch_check']['onnxruntime_loaded']}) | False | {ok(r['checks']['torch_not_loaded'])} |",
        f"| sequential POST /v1/animations -> GLB, p50 / p90 / p99 (n={s['requests']}) | {s['post_ms']['p50']} / "
        f"{s['post_ms']['p90']} / {s['post_ms']['p99']} ms | p50 <= {r['targets']['sequential_p50_ms_max']:g} ms | "
        f"{ok(r['checks']['sequential_p50_ok'])} |",
        f"| GET the GLB ({r['animation']['glb_bytes'] / 1e6:.2f} MB), p50 / p99 | {s['glb_get_ms']['p50']} / "
        f"{s['glb_get_ms']['p99']} ms | | |",
        f"| POST + GET, p50 / p99 | {s['post_plus_get_ms']['p50']} / {s['post_plus_get_ms']['p99']} ms | | |",
        f"| {c['requests']} concurrent POSTs: 2xx / non-2xx / transport errors | {c['ok']} / {c['non_2xx']} / "
        f"{c['transport_errors']} | all 2xx | {ok(r['checks']['concurrent_all_ok'])} |",
        f"| concurrent latency p50 / p99, wall time | {c['latency_ms'].get('p50')} / {c['latency_ms'].get('p99')} ms, "
        f"{c['wall_s']} s ({c['throughput_rps']} req/s) | | |",
        "",
        f"Under concurrency the service runs {st['IMITATOR_MAX_CONCURRENT_ANIMATIONS']} animation(s) at once and "
        "queues the rest (service/engine.py; a queued request waits up to 120 s for a slot, then 503), so "
        "concurrent latency is mostly queueing. RSS is VmRSS from /proc/PID/status of the API process; the torch "
        "check reads /proc/PID/maps. Percentiles: numpy linear interpolation.",
        "",
    ]
    return "\n".join(lines)
