"""Speed benchmark (`python -m benchmarks speed`): writes benchmarks/results/speed.json and speed.md.

* e2e_ms_10s: decode a 10 s audio file (16-bit WAV, 44.1 kHz stereo, as a recorder writes it), run the
  ONNX models (runtime.Animator) and write the GLB; median over repeats, with the per-stage split.
  Measured in a child process that never imports torch (what the API process does), which also
  gives the runtime's peak RSS.
* naive_ms_10s: the same weights in torch eager, inference as the reference code does it: the
  decoder re-runs over the whole prefix at every frame (O(T^2)), then the motion decoder; the same
  decode and GLB write around it. Measured in the same benchmark run, same thread count.
* speedup_vs_naive = naive_ms_10s / e2e_ms_10s.
* wav2vec2_base_ms_10s: a wav2vec2-base-sized encoder (transformers Wav2Vec2Config defaults, random
  init) in torch eager on the same 10 s, for context (the paper's encoder; the shipped model uses the
  small log-mel encoder).
* e2e for 60 s and 300 s (should grow linearly: ms per audio second is reported).

Model: the shipped default model (assets/default_model/: an exported model dir, and/or a run dir with
config.json + best.pt) when present, else a random-init model of the default config (same shapes,
same cost); the JSON says which.
"""

from __future__ import annotations

import io
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL = ROOT / "assets" / "default_model"


def speechlike(seconds: float, sr: int = 44100, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    t = np.arange(n) / sr
    f0 = 130 + 25 * np.sin(2 * np.pi * 0.4 * t)
    ph = 2 * np.pi * np.cumsum(f0) / sr
    voiced = sum(np.sin(k * ph) / k for k in range(1, 10))
    rate = 4 + np.sin(2 * np.pi * 0.13 * t)
    env = np.clip(np.sin(2 * np.pi * np.cumsum(rate) / sr), 0, None) ** 1.5
    return (0.3 * voiced * env + 0.01 * rng.standard_normal(n)).astype(np.float32)


def wav_bytes(seconds: float, sr: int = 44100, channels: int = 2) -> bytes:
    import wave

    x = speechlike(seconds, sr)
    pcm = (np.clip(np.stack([x] * channels, 1), -1, 1) * 32767).astype("<i2")
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())
    return buf.getvalue()


def mp3_bytes(seconds: float, sr: int = 44100) -> bytes:
    import av

    x = speechlike(seconds, sr)
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp3") as c:
        s = c.add_stream("libmp3lame", rate=sr)
        s.layout = "mono"
        for i in range(0, x.shape[0], 1152):
            fr = av.AudioFrame.from_ndarray(x[None, i : i + 1152], format="fltp", layout="mono")
            fr.rate, fr.pts = sr, i
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    return buf.getvalue()


def _median(xs):
    return float(np.median(np.asarray(xs, np.float64)))


# ------------------------------------------------------------------------------------------------
# child: runtime only (no torch)
# ------------------------------------------------------------------------------------------------
def child_e2e(model_dir: Path, threads: int, seconds_list: list[float], repeats: int, audio_dir: Path) -> dict:
    from imitator.runtime.animator import Animator
    from imitator.runtime.audio import decode_audio
    from imitator.runtime.gltf import write_glb

    assert "torch" not in sys.modules
    t0 = time.perf_counter()
    animator = Animator(model_dir, threads=threads)
    load_ms = (time.perf_counter() - t0) * 1e3
    out: dict = {"load_ms": load_ms, "decoder_mode": animator.decoder_mode, "runs": {}}
    for seconds in seconds_list:
        data = (audio_dir / f"{seconds:g}.wav").read_bytes()
        reps = repeats if seconds <= 10 else max(1, repeats // 3 if seconds <= 60 else 1)
        rows = []
        for _ in range(reps + 1):  # first run is a warm-up
            c0 = time.process_time()
            t0 = time.perf_counter()
            audio = decode_audio(data)
            t1 = time.perf_counter()
            anim = animator.animate(audio)
            t2 = time.perf_counter()
            glb = write_glb(anim)
            t3 = time.perf_counter()
            cpu = (time.process_time() - c0) * 1e3
            st = anim.info["timings"]
            rows.append(
                {
                    "decode_ms": (t1 - t0) * 1e3,
                    "frontend_ms": st["frontend_ms"],
                    "encoder_ms": st["encoder_ms"],
                    "decoder_ms": st["decoder_ms"],
                    "motion_ms": st["motion_ms"],
                    "glb_ms": (t3 - t2) * 1e3,
                    "total_ms": (t3 - t0) * 1e3,
                    "cpu_ms": cpu,
                }
            )
            del anim
        rows = rows[1:] if len(rows) > 1 else rows
        med = {k: _median([r[k] for r in rows]) for k in rows[0]}
        med.update(
            frames=int(round(seconds * 30)),
            glb_bytes=len(glb),
            repeats=len(rows),
            ms_per_audio_second=med["total_ms"] / seconds,
        )
        out["runs"][f"{seconds:g}"] = med
    mp3 = (audio_dir / "10.mp3").read_bytes()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        decode_audio(mp3)
        ts.append((time.perf_counter() - t0) * 1e3)
    out["decode_mp3_ms_10s"] = _median(ts)
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM: belongs to the current image, unlike ru_maxrss, which a child started
    with fork+exec inherits from its parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ------------------------------------------------------------------------------------------------
# parent: torch baselines
# ------------------------------------------------------------------------------------------------
def reference_decoder_layer(dec):
    """An nn.TransformerDecoder(1 layer) carrying our viseme decoder's weights, as the reference code
    builds it (d 64, 4 heads, ff 128, post-norm, ReLU, batch_first). Our decoder omits the cross-attention
    q/k projections (with the diagonal memory mask each query sees one key, so softmax = 1 and they have no
    effect); here they get arbitrary values, and the output is the same."""
    import torch
    import torch.nn as nn

    d = dec.d
    layer = nn.TransformerDecoderLayer(
        d_model=d, nhead=dec.h, dim_feedforward=dec.ff1.out_features, dropout=0.1, batch_first=True
    )
    ref = nn.TransformerDecoder(layer, num_layers=1).eval()
    L = ref.layers[0]
    with torch.no_grad():
        L.self_attn.in_proj_weight.copy_(torch.cat([dec.q_proj.weight, dec.k_proj.weight, dec.v_proj.weight], 0))
        L.self_attn.in_proj_bias.copy_(torch.cat([dec.q_proj.bias, dec.k_proj.bias, dec.v_proj.bias], 0))
        L.self_attn.out_proj.weight.copy_(dec.out_proj.weight)
        L.self_attn.out_proj.bias.copy_(dec.out_proj.bias)
        L.multihead_attn.in_proj_weight[2 * d :].copy_(dec.cross_v.weight)
        L.multihead_attn.in_proj_bias[2 * d :].copy_(dec.cross_v.bias)
        L.multihead_attn.out_proj.weight.copy_(dec.cross_out.weight)
        L.multihead_attn.out_proj.bias.copy_(dec.cross_out.bias)
        for a, b in (
            (L.linear1, dec.ff1),
            (L.linear2, dec.ff2),
            (L.norm1, dec.norm1),
            (L.norm2, dec.norm2),
            (L.norm3, dec.norm3),
        ):
            a.weight.copy_(b.weight)
            a.bias.copy_(b.bias)
    return ref


def reference_inference(ref, feats, d: int, heads: int = 4, max_seq_len: int = 600):
    """The reference implementation's `predict` loop: at every frame the whole prefix goes through
    nn.TransformerDecoder again, with the causal mask sliced from a precomputed one and the diagonal
    memory mask rebuilt by a Python loop (enc_dec_mask); sinusoidal PE indexed by time (the reference's
    batch-first PE defect is not reproduced)."""
    import math

    import torch

    T = feats.shape[1]
    n = max(max_seq_len, T)
    causal = (torch.triu(torch.ones(n, n)) == 1).transpose(0, 1)
    causal = causal.float().masked_fill(causal == 0, float("-inf")).masked_fill(causal == 1, 0.0)
    causal = causal.unsqueeze(0).repeat(heads, 1, 1)
    pos = torch.arange(n).unsqueeze(1)
    div = torch.exp(torch.arange(0, d, 2) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
    emb = torch.zeros(1, 1, d)  # start token
    for _ in range(T):
        L = emb.shape[1]
        x = emb + pe[:L].unsqueeze(0)
        tgt_mask = causal[:, :L, :L].clone()
        mem = torch.ones(L, T)
        for j in range(L):  # enc_dec_mask, as in the reference
            mem[j, j] = 0
        out = ref(x, feats, tgt_mask=tgt_mask, memory_mask=(mem == 1))
        emb = torch.cat([emb, out[:, -1:]], 1)
    return out


def naive_torch(run_dir: Path, threads: int, seconds: float = 10.0, repeats: int = 2) -> dict:
    """Reference-style inference in torch eager with our weights: full-prefix recompute at every frame."""
    import torch

    from imitator.constants import num_frames_for
    from imitator.model.imitator import load_run
    from imitator.runtime.animation import Animation
    from imitator.runtime.audio import decode_audio
    from imitator.runtime.gltf import write_glb

    torch.set_num_threads(threads)
    model, meta = load_run(run_dir)
    model.eval()
    from imitator.face.topology import Topology

    topo = Topology.load(run_dir / "topology.npz")
    md, dec = model.motion_decoder, model.viseme_decoder
    ref = reference_decoder_layer(dec)
    sv = md.style.weight.mean(1).detach()
    W = md.basis.weight.detach().numpy()
    V = W.shape[0] // 3
    basis = np.ascontiguousarray(W.T.reshape(-1, V, 3))
    base = topo.template + md.basis.bias.detach().numpy().reshape(V, 3)
    data = wav_bytes(seconds)
    rows, light = [], []
    with torch.no_grad():
        decode_audio(data)  # warm-up
        for r in range(repeats):
            c0 = time.process_time()
            t0 = time.perf_counter()
            audio = torch.from_numpy(decode_audio(data))[None]
            T = num_frames_for(audio.shape[1])
            t1 = time.perf_counter()
            feats = model.audio_encoder(audio, T)
            t2 = time.perf_counter()
            vis = reference_inference(ref, feats, dec.d, dec.h)
            t3 = time.perf_counter()
            coef = md.coefficients(vis, sv)
            verts = torch.from_numpy(topo.template)[None, None] + md.displacement(coef)
            t4 = time.perf_counter()
            anim = Animation(
                vertices=verts[0].numpy(),
                weights=coef[0].numpy(),
                basis=basis,
                base=base,
                template=topo.template,
                faces=topo.faces,
                inner_lip_pair=topo.inner_lip_pair,
            )
            write_glb(anim)
            t5 = time.perf_counter()
            rows.append(
                {
                    "decode_ms": (t1 - t0) * 1e3,
                    "encoder_ms": (t2 - t1) * 1e3,
                    "decoder_ms": (t3 - t2) * 1e3,
                    "motion_ms": (t4 - t3) * 1e3,
                    "glb_ms": (t5 - t4) * 1e3,
                    "total_ms": (t5 - t0) * 1e3,
                    "cpu_ms": (time.process_time() - c0) * 1e3,
                }
            )
            if r == 0:  # same weights: the reference procedure reproduces the model's output
                own = dec.generate(feats)
                same = float((own - vis).abs().max())
            # the lighter O(T^2) variant: our decoder's own teacher-forced forward over the prefix
            t6 = time.perf_counter()
            outs = torch.zeros(1, 0, dec.d)
            start = torch.zeros(1, 1, dec.d)
            for t in range(T):
                outs = torch.cat([outs, dec(torch.cat([start, outs], 1), feats[:, : t + 1])[:, -1:]], 1)
            light.append((time.perf_counter() - t6) * 1e3)
    res = {k: _median([r[k] for r in rows]) for k in rows[0]}
    res.update(repeats=repeats, max_abs_diff_vs_model=same, light_decoder_ms=_median(light))
    return res


def kv_torch(run_dir: Path, threads: int, seconds: float = 10.0, repeats: int = 3) -> dict:
    """The torch model's own cached inference (Imitator.generate), for reference."""
    import torch

    from imitator.face.topology import Topology
    from imitator.model.imitator import load_run

    torch.set_num_threads(threads)
    model, _ = load_run(run_dir)
    topo = Topology.load(run_dir / "topology.npz")
    audio = speechlike(seconds, 16000)
    sv = model.motion_decoder.style.weight.mean(1).detach().numpy()
    model.generate(audio[:16000], topo.template, style_vec=sv)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.generate(audio, topo.template, style_vec=sv)
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"total_ms": _median(ts), "repeats": repeats}


def wav2vec2_cost(threads: int, seconds: float = 10.0, repeats: int = 2) -> dict:
    import torch

    try:
        from transformers import Wav2Vec2Config, Wav2Vec2Model
    except Exception as e:  # pragma: no cover
        return {"error": f"transformers unavailable: {e}"}
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = Wav2Vec2Config()
    m = Wav2Vec2Model(cfg).eval()
    x = torch.from_numpy(speechlike(seconds, 16000))[None]
    ts = []
    with torch.no_grad():
        m(x[:, :16000])
        for _ in range(repeats):
            t0 = time.perf_counter()
            m(x)
            ts.append((time.perf_counter() - t0) * 1e3)
    return {
        "torch_eager_ms": _median(ts),
        "parameters_m": sum(p.numel() for p in m.parameters()) / 1e6,
        "hidden_size": cfg.hidden_size,
        "layers": cfg.num_hidden_layers,
        "repeats": repeats,
    }


def baseline_costs(runs: dict[str, Path], threads: int, seconds: float = 10.0, repeats: int = 3) -> dict:
    """Torch inference time of the peer baselines on the same 10 s (issue 7): FaceFormer both as published
    (whole prefix recomputed per frame) and with its exact KV cache; VOCA is a single feed-forward pass."""
    import torch

    from imitator.model.baselines import load_baseline

    torch.set_num_threads(threads)
    audio = speechlike(seconds, 16000)
    out = {}
    for kind, run in runs.items():
        if not (Path(run) / "best.pt").exists():
            out[kind] = {"skipped": f"no trained run at {run}"}
            continue
        b = load_baseline(run)
        with np.load(Path(run) / "topology.npz") as z:
            tpl = z["template"].astype(np.float32)

        def timed(fn):
            fn()
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                ts.append((time.perf_counter() - t0) * 1e3)
            return _median(ts)

        row = {"torch_ms_10s": timed(lambda b=b, tpl=tpl: b.predict(audio, tpl, 0))}
        if kind == "faceformer":
            row["torch_naive_ms_10s"] = timed(lambda b=b, tpl=tpl: b.predict_naive(audio, tpl, 0))
            row["note"] = (
                "torch_ms_10s uses the KV cache, which is exact for FaceFormer (causal mask, ALiBi bias "
                "depends only on i-j, one layer); torch_naive_ms_10s recomputes the prefix as published"
            )
        out[kind] = row
    return out


def resolve_model(model_dir: Path | None, work: Path, log=print) -> dict:
    """-> {"model_dir": exported dir, "run_dir": torch run for the baselines, "source": description}."""
    from imitator.export.model import export_model

    if model_dir is not None:
        model_dir = Path(model_dir)
        meta = json.loads((model_dir / "metadata.json").read_text())
        run = Path(meta.get("source_run", ""))
        if not (run / "config.json").exists():
            raise FileNotFoundError(f"{model_dir}: source run {run} not found (needed for the torch baseline)")
        return {"model_dir": model_dir, "run_dir": run, "source": f"exported model {model_dir}"}
    d = DEFAULT_MODEL
    if d.exists():
        run = None
        for cand in (d, d / "run"):
            if (cand / "config.json").exists() and (cand / "best.pt").exists():
                run = cand
        if (d / "metadata.json").exists():
            meta = json.loads((d / "metadata.json").read_text())
            if run is None and (Path(meta.get("source_run", "")) / "best.pt").exists():
                run = Path(meta["source_run"])
            if run is not None:
                return {"model_dir": d, "run_dir": run, "source": "shipped default model (assets/default_model)"}
        if run is not None:
            log(f"exporting the shipped run {run} ...")
            return {
                "model_dir": export_model(run, work / "model", progress=lambda *_: None),
                "run_dir": run,
                "source": "shipped default model (assets/default_model), exported for the benchmark",
            }
        log("assets/default_model has no torch weights; using a random-init model of the same config")
    from harness.random_run import make_random_run

    run = make_random_run(work / "run", seed=0)
    return {
        "model_dir": export_model(run, work / "model", progress=lambda *_: None),
        "run_dir": run,
        "source": "random-init model, default ModelConfig (no shipped default model found)",
    }


def run_benchmark(
    model_dir: Path | None = None,
    out_dir: Path = ROOT / "benchmarks" / "results",
    threads: int = 1,
    long: bool = True,
    wav2vec2: bool = True,
    repeats: int = 5,
    log=print,
) -> dict:
    import onnxruntime
    import torch

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        m = resolve_model(model_dir, Path(tmp), log)
        seconds = [10.0] + ([60.0, 300.0] if long else [])
        audio_dir = Path(tmp) / "audio"
        audio_dir.mkdir()
        for sec in seconds:
            (audio_dir / f"{sec:g}.wav").write_bytes(wav_bytes(sec))
        (audio_dir / "10.mp3").write_bytes(mp3_bytes(10.0))
        log(f"runtime e2e ({', '.join(f'{s:g}' for s in seconds)} s) in a torch-free child process ...")
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "benchmarks.speed",
                "--child",
                str(m["model_dir"]),
                "--threads",
                str(threads),
                "--repeats",
                str(repeats),
                "--seconds",
                ",".join(f"{s:g}" for s in seconds),
                "--audio-dir",
                str(audio_dir),
            ],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=1800,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"benchmark child failed:\n{proc.stderr[-4000:]}")
        child = json.loads(proc.stdout.strip().splitlines()[-1])
        log("torch naive baseline (full-prefix recompute per frame) ...")
        naive = naive_torch(m["run_dir"], threads)
        log("torch cached inference (Imitator.generate) ...")
        kv = kv_torch(m["run_dir"], threads)
        w2v = wav2vec2_cost(threads) if wav2vec2 else None
        log("peer baselines (torch) ...")
        peers = baseline_costs({"faceformer": ROOT / "runs" / "faceformer", "voca": ROOT / "runs" / "voca"}, threads)
        meta = json.loads((Path(m["model_dir"]) / "metadata.json").read_text())
    e2e = child["runs"]["10"]
    res = {
        "e2e_ms_10s": e2e["total_ms"],
        "e2e_stages_10s": {
            k: e2e[k] for k in ("decode_ms", "frontend_ms", "encoder_ms", "decoder_ms", "motion_ms", "glb_ms")
        },
        "naive_ms_10s": naive["total_ms"],
        "naive_stages_10s": {k: naive[k] for k in ("decode_ms", "encoder_ms", "decoder_ms", "motion_ms", "glb_ms")},
        "naive_note": (
            "torch eager, same weights, the reference code's predict loop: nn.TransformerDecoder over the "
            "whole prefix at every frame, full cross-attention with the diagonal memory mask rebuilt by a "
            "Python loop each frame; then the motion decoder; same WAV decode and GLB write"
        ),
        "naive_reproduces_model_max_abs_diff": naive["max_abs_diff_vs_model"],
        "naive_light_decoder_ms_10s": naive["light_decoder_ms"],
        "naive_light_note": (
            "decoder only: our decoder's teacher-forced forward over the prefix at every frame (O(T^2), no mask loops)"
        ),
        "speedup_vs_naive": naive["total_ms"] / e2e["total_ms"],
        "e2e_cpu_ms_10s": e2e["cpu_ms"],
        "naive_cpu_ms_10s": naive["cpu_ms"],
        "speedup_vs_naive_cpu": naive["cpu_ms"] / e2e["cpu_ms"],
        "cpu_note": (
            "process CPU time of the same runs; with 1 thread it is what the wall clock shows on an idle "
            "core, so it is the stable number when other jobs share the cores (see load_average)"
        ),
        "torch_kv_cache_ms_10s": kv["total_ms"],
        "wav2vec2_base_10s": w2v,
        "baselines_10s": peers,
        "e2e_ms_60s": child["runs"].get("60", {}).get("total_ms"),
        "e2e_ms_300s": child["runs"].get("300", {}).get("total_ms"),
        "ms_per_audio_second": {k: v["ms_per_audio_second"] for k, v in child["runs"].items()},
        "runs": child["runs"],
        "decode_mp3_ms_10s": child["decode_mp3_ms_10s"],
        "peak_rss_mb": child["peak_rss_mb"],
        "peak_rss_note": "runtime child process (onnxruntime + numpy + PyAV, no torch), after the longest clip",
        "session_load_ms": child["load_ms"],
        # The 100 ms / 20x targets date from the mel-encoder model; issue 12 (the frozen Whisper encoder)
        # set 150 ms for 10 s with 2 threads, which is only judged on a 2-thread run.
        "targets": {"speedup_vs_naive": ">= 20", "e2e_ms_10s": "<= 100", "e2e_ms_10s_2_threads": "<= 150"},
        "targets_met": {
            "speedup_vs_naive": naive["total_ms"] / e2e["total_ms"] >= 20,
            "e2e_ms_10s": e2e["total_ms"] <= 100,
            "e2e_ms_10s_2_threads": (e2e["total_ms"] <= 150) if threads == 2 else None,
        },
        "model": m["source"],
        "model_version": meta.get("model_version"),
        "decoder_mode": child["decoder_mode"],
        "threads": threads,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "onnxruntime": onnxruntime.__version__,
            "torch": torch.__version__,
            "load_average_at_start": load_start,
            "load_average_at_end": os.getloadavg(),
        },
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out_dir / "speed.json").write_text(json.dumps(res, indent=2))
    (out_dir / "speed.md").write_text(render_md(res))
    return res


def render_md(r: dict) -> str:
    s = r["e2e_stages_10s"]
    n = r["naive_stages_10s"]
    lines = [
        "# Speed benchmark",
        "",
        f"Model: {r['model']} ({r['model_version']}); decoder mode `{r['decoder_mode']}`; {r['threads']} thread(s); "
        f"{r['machine']['cpus']} CPUs; load average {r['machine']['load_average_at_start'][0]:.1f} at the start, "
        f"{r['machine']['load_average_at_end'][0]:.1f} at the end (other jobs share the cores); {r['date_utc']}.",
        "",
        "| | ms (10 s of audio) |",
        "|---|---|",
        f"| **end to end (decode WAV + ONNX models + GLB)** | **{r['e2e_ms_10s']:.1f}** |",
        f"| naive torch, full prefix recomputed per frame (same weights) | {r['naive_ms_10s']:.1f} |",
        f"| speedup vs naive | **{r['speedup_vs_naive']:.1f}x** |",
        f"| CPU time: end to end / naive / speedup | {r['e2e_cpu_ms_10s']:.1f} / {r['naive_cpu_ms_10s']:.1f} / "
        f"{r['speedup_vs_naive_cpu']:.1f}x |",
        f"| torch with KV cache (`Imitator.generate`, models only) | {r['torch_kv_cache_ms_10s']:.1f} |",
        "| decoder only, lighter O(T^2) variant (own forward over the prefix per frame) | "
        f"{r['naive_light_decoder_ms_10s']:.1f} |",
    ]
    if r.get("wav2vec2_base_10s") and "torch_eager_ms" in r["wav2vec2_base_10s"]:
        w = r["wav2vec2_base_10s"]
        lines.append(
            f"| wav2vec2-base-sized encoder alone (torch eager, {w['parameters_m']:.0f} M params), for context "
            f"| {w['torch_eager_ms']:.1f} |"
        )
    for kind, row in (r.get("baselines_10s") or {}).items():
        if "torch_ms_10s" in row:
            lines.append(
                f"| peer baseline {kind} (torch{', KV cache' if kind == 'faceformer' else ''}) | "
                f"{row['torch_ms_10s']:.1f} |"
            )
        if "torch_naive_ms_10s" in row:
            lines.append(
                f"| peer baseline {kind}, whole prefix recomputed per frame (as published) | "
                f"{row['torch_naive_ms_10s']:.1f} |"
            )
    lines += [
        "",
        "Naive = "
        + r["naive_note"]
        + f" (its output equals the model's to {r['naive_reproduces_model_max_abs_diff']:.1e}).",
        "",
        "Per stage, 10 s:",
        "",
        "| stage | runtime ms | naive ms |",
        "|---|---|---|",
        f"| decode audio | {s['decode_ms']:.1f} | {n['decode_ms']:.1f} |",
        f"| log-mel front end | {s['frontend_ms']:.1f} | (in encoder) |",
        f"| audio encoder | {s['encoder_ms']:.1f} | {n['encoder_ms']:.1f} |",
        f"| viseme decoder | {s['decoder_ms']:.1f} | {n['decoder_ms']:.1f} |",
        f"| motion decoder | {s['motion_ms']:.1f} | {n['motion_ms']:.1f} |",
        f"| GLB write | {s['glb_ms']:.1f} | {n['glb_ms']:.1f} |",
        "",
        "Length scaling (runtime end to end):",
        "",
        "| audio | wall ms | CPU ms | wall ms per audio second |",
        "|---|---|---|---|",
    ]
    for k, v in r["runs"].items():
        lines.append(f"| {k} s | {v['total_ms']:.1f} | {v['cpu_ms']:.1f} | {v['ms_per_audio_second']:.2f} |")
    lines += [
        "",
        f"MP3 decode of 10 s: {r['decode_mp3_ms_10s']:.1f} ms. Peak RSS of the runtime process: "
        f"{r['peak_rss_mb']:.0f} MB. Session load: {r['session_load_ms']:.0f} ms.",
        "",
        f"Targets: speedup >= 20 ({'met' if r['targets_met']['speedup_vs_naive'] else 'NOT met'}), "
        f"e2e <= 100 ms ({'met' if r['targets_met']['e2e_ms_10s'] else 'NOT met'}) (both from the mel-encoder era); "
        f"issue 12, e2e <= 150 ms with 2 threads: "
        + {True: "met", False: "NOT met", None: "not judged (run with --threads 2)"}[
            r["targets_met"].get("e2e_ms_10s_2_threads")
        ]
        + ".",
        "",
    ]
    return "\n".join(lines)


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--child", type=Path)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", default="10,60,300")
    ap.add_argument("--model", type=Path)
    ap.add_argument("--audio-dir", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    a = ap.parse_args(argv)
    if a.child:
        res = child_e2e(a.child, a.threads, [float(x) for x in a.seconds.split(",")], a.repeats, a.audio_dir)
        print(json.dumps(res))
        return
    r = run_benchmark(a.model, a.out, a.threads)
    print(json.dumps({k: r[k] for k in ("e2e_ms_10s", "naive_ms_10s", "speedup_vs_naive", "peak_rss_mb")}))


if __name__ == "__main__":
    main()
