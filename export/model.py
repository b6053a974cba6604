"""`imitator export RUN --out DIR`: a trained run -> the ONNX model directory the runtime loads.

Files written to DIR (the runtime contract, docs/contracts.md "Runtime"):

    audio_frontend.onnx   audio (1,S) float32 16 kHz -> log-mel (1,n_mels,N), N = S//hop + 1 (un-normalised;
                          a fixed-DFT Conv, local, so the runtime can run it in exact chunks)
    whisper_*.onnx        instead of audio_frontend.onnx for a Whisper run: the frozen encoder's three graphs and
    whisper_tiny_en.weights.bin  their one shared weights file (export/whisper.py)
    audio_encoder.onnx    normalised log-mel (1,n_mels,N), positions (T,) float32 -> features (1,T,64).
                          `positions` are the fractional mel-frame indices the motion frames sample
                          (metadata mel_grid: t*ratio+offset, or (t+0.5)*N/T-0.5; clamped), so a window of
                          a long clip uses the same sampling grid as the whole clip; the graph is the
                          encoder's own forward after the normalisation (traced with two hooks).
    viseme_step.onnx      one KV-cache step: prev (1,64), audio_t (1,64), t () float32, k_cache, v_cache
                          (1,H,L,dh) with dynamic L -> out (1,64), k_cache_out, v_cache_out (1,H,L+1,dh)
    viseme_loop.onnx      the whole autoregressive loop as one ONNX Loop around the step graph (export/loop_graph.py)
    motion_decoder.onnx   visemes (1,T,64) -> coefficients (1,T,64), vertices (1,T,V,3); style + template baked in
    basis.npz             runtime.profile.Profile's basis file (generic style)
    topology.npz          face.topology.Topology of the run
    metadata.json         model_version, fps, sample_rate, topology, num_basis, heads, head_dim, decoder_mode
                          ("loop" unless per-frame step calls measured clearly faster), mel_grid,
                          files {name: sha256}, ...

A user's profile gets its own motion_decoder.onnx + basis.npz from export/profile.py.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from imitator.corpus.phones import PHONES
from imitator.export.loop_graph import build_loop_model, loop_feeds
from imitator.export.whisper import WHISPER_FILES
from imitator.export.wrappers import (
    OPSET,
    EncoderBody,
    Frontend,
    PositionalEncoding,
    Step,
    WhisperAdapterBody,
    check_mel_grid,
    export_motion,
    export_onnx,
    mel_grid,
    model_version,
    sha256_file,
)
from imitator.runtime.animator import mel_positions
from imitator.runtime.profile import Profile

MODEL_FILES = (
    "audio_encoder.onnx",
    "viseme_step.onnx",
    "viseme_loop.onnx",
    "motion_decoder.onnx",
    "basis.npz",
    "topology.npz",
)
# the mel encoder has its ONNX front end; the Whisper encoder its frozen encoder graphs (offline, the streaming
# step, the step for a batch of streams) and their one shared weights file (then audio_encoder.onnx is the
# adapter; Whisper's front end is numpy in the runtime)
FRONTEND_FILES = {
    "logmel": ("audio_frontend.onnx",),
    "whisper_mel": WHISPER_FILES,
}


def model_files(frontend: str) -> tuple[str, ...]:
    return FRONTEND_FILES[frontend] + MODEL_FILES


def load_run_for_export(run_dir: Path, which: str = "best"):
    """-> (model in eval mode, config.json dict, Topology)."""
    from imitator.face.topology import Topology, default_topology
    from imitator.model.imitator import load_run

    run_dir = Path(run_dir)
    model, meta = load_run(run_dir, which)
    model.eval()
    topo = Topology.load(run_dir / "topology.npz") if (run_dir / "topology.npz").exists() else default_topology()
    return model, meta, topo


def generic_style(model, meta: dict, style: int | str | None = None) -> torch.Tensor:
    """The style baked into the generic motion decoder: the mean of the training styles (as in
    training's "mean-style" validation score), or one training style by index or name."""
    md = model.motion_decoder
    if style is None:
        return md.style.weight.mean(1).detach()
    if isinstance(style, str):
        style = list(meta.get("styles", [])).index(style)
    return md.style.weight[:, int(style)].detach()


def _session(path: Path, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def time_decoder_modes(out: Path, heads: int, head_dim: int, d: int, frames: int = 300, repeats: int = 3) -> dict:
    """Median ms to decode `frames` frames with the Loop graph vs the step graph called per frame (ORT, 1 thread)."""
    rng = np.random.default_rng(0)
    feats = rng.standard_normal((1, frames, d)).astype(np.float32)
    loop = _session(out / "viseme_loop.onnx")
    step = _session(out / "viseme_step.onnx")
    loop.run(None, loop_feeds(feats[:, :8], heads, head_dim, d))

    def run_step():
        k = np.zeros((1, heads, 0, head_dim), np.float32)
        v = k.copy()
        p = np.zeros((1, d), np.float32)
        for i in range(frames):
            p, k, v = step.run(
                None, {"prev": p, "audio_t": feats[:, i], "t": np.array(i, np.float32), "k_cache": k, "v_cache": v}
            )

    def med(fn):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(ts))

    return {
        "frames": frames,
        "loop_ms": med(lambda: loop.run(None, loop_feeds(feats, heads, head_dim, d))),
        "step_ms": med(run_step),
    }


def export_model(
    run_dir: Path,
    out: Path,
    which: str = "best",
    style: int | str | None = None,
    decoder_mode: str | None = None,
    progress=print,
) -> Path:
    """Export a run directory to an ONNX model directory `out`. Returns `out`."""
    with torch.no_grad():
        return _export_model(run_dir, out, which, style, decoder_mode, progress)


def _export_model(run_dir, out, which, style, decoder_mode, progress) -> Path:
    run_dir, out = Path(run_dir), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model, meta, topo = load_run_for_export(run_dir, which)
    cfg = model.cfg
    if cfg.encoder not in ("mel", "whisper"):
        raise NotImplementedError(
            f"ONNX export supports the 'mel' and 'whisper' audio encoders (this run uses {cfg.encoder!r})"
        )
    enc, dec, md = model.audio_encoder, model.viseme_decoder, model.motion_decoder
    H, dh, d = dec.h, dec.dh, dec.d
    t0 = time.perf_counter()

    audio = torch.randn(1, 16000) * 0.1
    grid = mel_grid(enc)
    check_mel_grid(grid)
    if cfg.encoder == "mel":
        frontend = "logmel"
        for name in WHISPER_FILES:  # stale files must not look current
            (out / name).unlink(missing_ok=True)
        export_onnx(
            Frontend(enc),
            (audio,),
            out / "audio_frontend.onnx",
            ["audio"],
            ["logmel"],
            {"audio": {1: "S"}, "logmel": {2: "N"}},
        )
        mel = enc.features(audio)
        pos = torch.from_numpy(mel_positions(mel.shape[-1], 30, grid))
        export_onnx(
            EncoderBody(enc),
            (mel, pos),
            out / "audio_encoder.onnx",
            ["mel", "positions"],
            ["features", "phone_probs"],
            {"mel": {2: "N"}, "positions": {0: "T"}, "features": {1: "T"}, "phone_probs": {1: "T"}},
        )
    else:  # Whisper's log-mel is computed by the runtime in numpy (runtime/whisper_mel.py)
        from imitator.export.whisper import export_whisper_encoder
        from imitator.model.whisper import log_mel_torch

        frontend = "whisper_mel"
        (out / "audio_frontend.onnx").unlink(missing_ok=True)  # a stale mel front end must not look current
        mel = log_mel_torch(audio)
        export_whisper_encoder(out, enc.whisper)
        feats = enc.whisper(mel)
        pos = torch.from_numpy(mel_positions(feats.shape[1], 30, grid))
        export_onnx(
            WhisperAdapterBody(enc),
            (feats, pos),
            out / "audio_encoder.onnx",
            ["whisper", "positions"],
            ["features", "phone_probs"],
            {"whisper": {1: "N"}, "positions": {0: "T"}, "features": {1: "T"}, "phone_probs": {1: "T"}},
        )
    progress(f"audio encoder exported ({time.perf_counter() - t0:.1f} s)")

    k = torch.randn(1, H, 3, dh)
    export_onnx(
        Step(dec),
        (torch.randn(1, d), torch.randn(1, d), torch.tensor(3.0), k, torch.randn(1, H, 3, dh)),
        out / "viseme_step.onnx",
        ["prev", "audio_t", "t", "k_cache", "v_cache"],
        ["out", "k_cache_out", "v_cache_out"],
        {"k_cache": {2: "L"}, "v_cache": {2: "L"}, "k_cache_out": {2: "L1"}, "v_cache_out": {2: "L1"}},
    )
    with tempfile.TemporaryDirectory() as tmp:
        pe_path = Path(tmp) / "pe.onnx"
        export_onnx(
            PositionalEncoding(d),
            (torch.arange(5, dtype=torch.float32),),
            pe_path,
            ["positions"],
            ["pe"],
            {"positions": {0: "T"}, "pe": {0: "T"}},
        )
        build_loop_model(out / "viseme_step.onnx", out / "viseme_loop.onnx", H, dh, d, pe_path=pe_path)
    progress(f"viseme decoder exported (step + loop) ({time.perf_counter() - t0:.1f} s)")

    style_vec = generic_style(model, meta, style)
    export_motion(md, style_vec, topo.template, out / "motion_decoder.onnx")
    motion_profile(md, style_vec, topo.template).save_basis(out)
    topo.save(out / "topology.npz")
    progress(f"motion decoder exported ({time.perf_counter() - t0:.1f} s)")

    timing = time_decoder_modes(out, H, dh, d)
    # the Loop graph unless per-frame step calls are clearly faster here (timings on a shared CPU are noisy)
    mode = decoder_mode or ("step" if timing["step_ms"] < 0.85 * timing["loop_ms"] else "loop")
    version = model_version(run_dir, which)
    metadata = {
        "model_version": version,
        "fps": int(meta.get("fps", cfg.fps)),
        "sample_rate": int(meta.get("sample_rate", cfg.sample_rate)),
        "topology": topo.name,
        "num_vertices": int(topo.num_vertices),
        "num_basis": int(md.basis.weight.shape[1]),
        "d_model": int(d),
        "heads": int(H),
        "head_dim": int(dh),
        "n_fft": int(cfg.n_fft),
        "hop": int(cfg.hop),
        "n_mels": int(cfg.n_mels) if frontend == "logmel" else 80,
        "encoder": cfg.encoder,
        "frontend": frontend,  # "logmel": audio_frontend.onnx; "whisper_mel": runtime/whisper_mel.py
        "phones": list(PHONES) if cfg.n_phones > 0 else [],  # audio_encoder.onnx's phone_probs columns
        "max_source_frames": 1500 if frontend == "whisper_mel" else None,  # Whisper's positional table: 30 s
        "mel_grid": grid,
        "decoder_mode": mode,
        "decoder_timing_ms": timing,
        "style": "mean of training styles" if style is None else f"training style {style}",
        "styles": meta.get("styles", []),
        "source_run": str(run_dir),
        "checkpoint": which,
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "opset": OPSET,
        "files": {name: sha256_file(out / name) for name in model_files(frontend)},
    }
    (out / "metadata.json").write_text(json.dumps(metadata, indent=2))
    progress(
        f"wrote {out} (decoder_mode={mode}: loop {timing['loop_ms']:.1f} ms vs step {timing['step_ms']:.1f} ms "
        f"for {timing['frames']} frames)"
    )
    return out


def motion_profile(md, style_vec: torch.Tensor, template: np.ndarray, info: dict | None = None) -> Profile:
    """The motion decoder's final Linear (the basis), a style and a template as a Profile."""
    return Profile(
        style=style_vec.detach().cpu().numpy().astype(np.float32).reshape(-1),
        weight=md.basis.weight.detach().cpu().numpy().astype(np.float32),
        bias=md.basis.bias.detach().cpu().numpy().astype(np.float32).reshape(-1, 3),
        template=np.asarray(template, np.float32),
        info=info or {},
    )
