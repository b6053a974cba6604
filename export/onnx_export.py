"""Torch -> ONNX export of a trained run (`imitator export RUN --out DIR`) and of an adapted profile.

Files written to DIR (the runtime contract, docs/contracts.md "Runtime"):

    audio_frontend.onnx   audio (1,S) float32 16 kHz -> log-mel (1,n_mels,N), N = S//hop + 1 (un-normalised;
                          a fixed-DFT Conv, local, so the runtime can run it in exact chunks)
    audio_encoder.onnx    normalised log-mel (1,n_mels,N), positions (T,) float32 -> features (1,T,64).
                          `positions` are the fractional mel-frame indices the motion frames sample
                          (metadata mel_grid: t*ratio+offset, or (t+0.5)*N/T-0.5; clamped), so a window of
                          a long clip uses the same sampling grid as the whole clip; the graph is the
                          encoder's own forward after the normalisation (traced with two hooks).
    viseme_step.onnx      one KV-cache step: prev (1,64), audio_t (1,64), t () float32, k_cache, v_cache
                          (1,H,L,dh) with dynamic L -> out (1,64), k_cache_out, v_cache_out (1,H,L+1,dh)
    viseme_loop.onnx      the whole autoregressive loop as one ONNX Loop around the step graph (the diagonal
                          cross-attention and the position encodings are computed for all frames before it):
                          audio (1,T,64), prev (1,64), k_cache, v_cache (1,H,L,dh), start () int64 ->
                          visemes (1,T,64), prev_out, k_cache_out, v_cache_out (to continue with the next chunk)
    motion_decoder.onnx   visemes (1,T,64) -> coefficients (1,T,64), vertices (1,T,V,3); style + template baked in
    basis.npz             basis (64,V,3) (final Linear weight reshaped), bias (V,3), template (V,3), style (64,),
                          weight (V*3,64)
    topology.npz          face.topology.Topology of the run
    metadata.json         model_version, fps, sample_rate, topology, num_basis, heads, head_dim, decoder_mode
                          ("loop" unless per-frame step calls measured clearly faster), mel_grid,
                          files {name: sha256}, ...

`export_profile(run_dir, profile_dir)` writes only motion_decoder.onnx + basis.npz (with the profile's
style, refined basis and template) into an adapted profile directory.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from runtime.animator import mel_positions  # the runtime's exact sampling grid (numpy only)

OPSET = 17
MODEL_FILES = ("audio_frontend.onnx", "audio_encoder.onnx", "viseme_step.onnx", "viseme_loop.onnx",
               "motion_decoder.onnx", "basis.npz", "topology.npz")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------
# wrappers (pure functions of tensors, eval mode)
# ------------------------------------------------------------------------------------------------
class Frontend(nn.Module):
    def __init__(self, encoder):
        super().__init__()
        self.logmel = encoder.logmel

    def forward(self, audio):
        return self.logmel(audio)


class EncoderBody(nn.Module):
    """MelEncoder.forward after the per-utterance normalisation, with explicit sampling positions.

    It runs the encoder's own `forward` with two hooks: `features` returns the given (already
    normalised) log-mel, and `model.audio_encoder.resample_linear` samples the given positions. So the
    convolutions, norms, positional conv, transformer layers and projection are the model's code."""

    def __init__(self, encoder):
        super().__init__()
        self.enc = encoder

    def forward(self, mel, positions):
        import model.audio_encoder as ae
        enc = self.enc

        def gather(x, num_frames, *args, **kwargs):                    # x (B,N,C) -> (B,T,C)
            xp = torch.cat([x, x[:, -1:]], dim=1)                       # so i0+1 is always valid (w=0 at the end)
            i0 = positions.floor().long()
            w = (positions - i0.to(x.dtype)).view(1, -1, 1)
            return xp[:, i0] * (1.0 - w) + xp[:, i0 + 1] * w

        orig_resample, had_features = ae.resample_linear, "features" in enc.__dict__
        enc.features = lambda audio, audio_lengths=None: audio
        ae.resample_linear = gather
        try:
            return enc.forward(mel, int(positions.shape[0]), None)
        finally:
            ae.resample_linear = orig_resample
            if not had_features:
                del enc.features


class Step(nn.Module):
    def __init__(self, dec):
        super().__init__()
        self.dec = dec

    def forward(self, prev, audio_t, t, k_cache, v_cache):
        return self.dec.step(prev, audio_t, t, k_cache, v_cache)


class PositionalEncoding(nn.Module):
    """The viseme decoder's sinusoidal encoding for a vector of positions (T,) -> (T,d)."""

    def __init__(self, d: int):
        super().__init__()
        self.d = d

    def forward(self, positions):
        from model.viseme_decoder import sinusoidal_pe
        return sinusoidal_pe(positions, self.d).to(torch.float32)


class BakedMotion(nn.Module):
    def __init__(self, md, style_vec: torch.Tensor, template: torch.Tensor):
        super().__init__()
        self.md = md
        self.register_buffer("style_vec", style_vec.reshape(1, -1).float())
        self.register_buffer("template", template.reshape(1, 1, -1, 3).float())

    def forward(self, visemes):
        coef = self.md.coefficients(visemes, self.style_vec)
        return coef, self.template + self.md.displacement(coef)


def mel_grid(encoder) -> dict:
    """How motion frame t samples the 100 Hz mel features: {"ratio": r, "offset": o} means position
    t*r + o (fixed rate; MelEncoder.frames_per_motion_frame), {"ratio": None} means stretch-to-fit
    (t+0.5)*N/T-0.5; positions are clamped to [0, N-1]. Stored in metadata.json for the runtime."""
    r = getattr(encoder, "frames_per_motion_frame", None)
    return {"ratio": None if r is None else float(r), "offset": 0.0}


def check_mel_grid(grid: dict) -> None:
    """The runtime's positions must be the ones model.audio_encoder.resample_linear uses."""
    from model.audio_encoder import resample_linear
    for N, T in ((101, 30), (1001, 300), (997, 301), (55, 17)):
        ramp = torch.arange(N, dtype=torch.float32).view(1, N, 1)
        ref = resample_linear(ramp, T, grid["ratio"]) if grid["ratio"] is not None else resample_linear(ramp, T)
        err = float(np.abs(ref[0, :, 0].numpy() - mel_positions(N, T, grid)).max())
        if err > 1e-3:
            raise RuntimeError(f"runtime mel sampling grid differs from the model's resample_linear by {err}")


def _export(module: nn.Module, args: tuple, path: Path, input_names, output_names, dynamic_axes):
    module.eval()
    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)   # the fused encoder-layer kernel has no ONNX symbolic
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET, input_names=input_names,
                              output_names=output_names, dynamic_axes=dynamic_axes, do_constant_folding=True)
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)
    module.eval()  # export restores the wrapper's (train) mode on the children; keep everything in eval


# ------------------------------------------------------------------------------------------------
# the Loop graph
# ------------------------------------------------------------------------------------------------
def build_loop_model(step_path: Path, out_path: Path, heads: int, head_dim: int, d: int,
                     pe_path: Path | None = None) -> None:
    """Wrap the exported step graph in an ONNX Loop: the whole autoregressive loop in one call.

    Inputs:  audio (1,T,d) features; prev (1,d) previous output (zeros at the start); k_cache, v_cache
             (1,H,L,dh) (L=0 at the start); start () int64 position of the first frame.
    Outputs: visemes (1,T,d), prev_out, k_cache_out, v_cache_out (L+T), to continue with the next chunk.
    The runtime calls it in chunks and trims the cache between chunks (rolling cache, see
    runtime/animator.py); inside a call the cache only grows, so the body is exactly the step graph.
    The step's weights become initializers of the outer graph (read from the body by outer scope).
    With `pe_path` (positions (T,) float32 -> encodings (T,d), exported from the model's sinusoidal_pe),
    the position-only part of the step is hoisted too: the encodings of all T positions are computed
    before the loop and gathered per iteration."""
    import onnx
    from onnx import TensorProto as TP
    from onnx import helper as oh

    step = onnx.load(str(step_path))
    g = step.graph
    P = "step/"
    inits = {i.name for i in g.initializer}
    rn = lambda x: x if (x == "" or x in inits) else P + x
    # Hoist the audio-only part of the step (the diagonal cross-attention, Gemms on audio_t) out of the
    # loop: it is computed for all frames at once and gathered per iteration.
    cone, known = [], {"audio_t"}
    for n in g.node:
        if n.input and any(x in known for x in n.input) and all(x in known or x in inits for x in n.input):
            cone.append(n)
            known.update(n.output)
    if not cone or any(n.op_type != "Gemm" for n in cone):
        cone = []
    cone_ids = {id(n) for n in cone}
    produced = {o for n in cone for o in n.output}
    used_outside = {x for n in g.node if id(n) not in cone_ids for x in n.input if x in produced}
    pre_nodes = []
    if cone:
        pre_nodes.append(oh.make_node("Reshape", ["audio", "c_rows_shape"], ["pre/audio_t"]))
        for n in cone:
            m = onnx.NodeProto()
            m.CopyFrom(n)
            m.name = "pre/" + (n.name or n.op_type)
            del m.input[:]
            m.input.extend([x if x in inits else "pre/" + x for x in n.input])
            del m.output[:]
            m.output.extend(["pre/" + x for x in n.output])
            pre_nodes.append(m)
    # position-only cone (the sinusoidal encoding of t), replaced by a precomputed table when pe_path is given
    const_outs = {o for n in g.node if n.op_type == "Constant" for o in n.output}
    t_cone, t_known = [], {"t"}
    for n in g.node:
        if n.op_type != "Constant" and n.input and any(x in t_known for x in n.input) \
                and all(x in t_known or x in inits or x in const_outs for x in n.input):
            t_cone.append(n)
            t_known.update(n.output)
    t_ids = {id(n) for n in t_cone}
    t_prod = {o for n in t_cone for o in n.output}
    t_out = {x for n in g.node if id(n) not in t_ids for x in n.input if x in t_prod} | \
        {o.name for o in g.output if o.name in t_prod}
    hoist_pe = pe_path is not None and len(t_out) == 1 and "t" not in {x for n in g.node if id(n) not in t_ids
                                                                       for x in n.input}
    pe_inits = []
    if hoist_pe:
        pe = onnx.load(str(pe_path)).graph
        pe_init_names = {i.name for i in pe.initializer}
        for i in pe.initializer:
            j = onnx.TensorProto()
            j.CopyFrom(i)
            j.name = "pe/" + i.name
            pe_inits.append(j)
        pre_nodes += [oh.make_node("Add", ["c_zero", "num_frames"], ["pe/T"]),
                      oh.make_node("Add", ["start", "pe/T"], ["pe/end"]),
                      oh.make_node("Range", ["start", "pe/end", "c_one"], ["pe/pos_i"]),
                      oh.make_node("Cast", ["pe/pos_i"], ["pe/" + pe.input[0].name], to=TP.FLOAT)]
        for n in pe.node:
            m = onnx.NodeProto()
            m.CopyFrom(n)
            m.name = "pe/" + (n.name or n.op_type)
            del m.input[:]
            m.input.extend(["" if x == "" else "pe/" + x for x in n.input])
            del m.output[:]
            m.output.extend(["pe/" + x for x in n.output])
            pre_nodes.append(m)
        pe_table = "pe/" + pe.output[0].name
    else:
        t_ids = set()
    nodes = [
        oh.make_node("Identity", ["prev_in"], [P + "prev"]),
        oh.make_node("Identity", ["k_in"], [P + "k_cache"]),
        oh.make_node("Identity", ["v_in"], [P + "v_cache"]),
    ]
    nodes.append(oh.make_node("Unsqueeze", ["iter", "c_axes0"], ["iter1"]))
    if cone:
        for x in sorted(used_outside):
            nodes.append(oh.make_node("Gather", ["pre/" + x, "iter1"], [P + x], axis=0))
    else:
        nodes.append(oh.make_node("Gather", ["audio", "iter"], [P + "audio_t"], axis=1))
    if hoist_pe:
        nodes.append(oh.make_node("Gather", [pe_table, "iter1"], [P + next(iter(t_out))], axis=0))
    else:
        nodes += [oh.make_node("Add", ["iter", "start"], ["pos_i"]),
                  oh.make_node("Cast", ["pos_i"], [P + "t"], to=TP.FLOAT)]
    for n in g.node:
        if id(n) in cone_ids or id(n) in t_ids:
            continue
        m = onnx.NodeProto()
        m.CopyFrom(n)
        m.name = P + (n.name or n.op_type)
        del m.input[:]
        m.input.extend([rn(x) for x in n.input])
        del m.output[:]
        m.output.extend([rn(x) for x in n.output])
        nodes.append(m)
    nodes += [oh.make_node("Identity", ["cond_in"], ["cond_out"]),
              oh.make_node("Identity", [P + "out"], ["scan_out"])]
    body_outputs = {"cond_out", P + "out", P + "k_cache_out", P + "v_cache_out", "scan_out"}
    while True:                                   # drop nodes left without consumers by the hoisting
        used = {x for n in nodes for x in n.input} | body_outputs
        keep = [n for n in nodes if any(o in used for o in n.output)]
        if len(keep) == len(nodes):
            break
        nodes = keep
    cache = [1, heads, None, head_dim]
    body = oh.make_graph(
        nodes, "viseme_step_body",
        [oh.make_tensor_value_info("iter", TP.INT64, []), oh.make_tensor_value_info("cond_in", TP.BOOL, []),
         oh.make_tensor_value_info("prev_in", TP.FLOAT, [1, d]), oh.make_tensor_value_info("k_in", TP.FLOAT, cache),
         oh.make_tensor_value_info("v_in", TP.FLOAT, cache)],
        [oh.make_tensor_value_info("cond_out", TP.BOOL, []), oh.make_tensor_value_info(P + "out", TP.FLOAT, [1, d]),
         oh.make_tensor_value_info(P + "k_cache_out", TP.FLOAT, cache),
         oh.make_tensor_value_info(P + "v_cache_out", TP.FLOAT, cache),
         oh.make_tensor_value_info("scan_out", TP.FLOAT, [1, d])])
    main_nodes = [
        oh.make_node("Shape", ["audio"], ["audio_shape"]),
        oh.make_node("Gather", ["audio_shape", "c_one"], ["num_frames"], axis=0)] + pre_nodes + [
        oh.make_node("Loop", ["num_frames", "c_true", "prev", "k_cache", "v_cache"],
                     ["prev_out", "k_cache_out", "v_cache_out", "scan"], body=body, name="viseme_loop"),
        oh.make_node("Transpose", ["scan"], ["visemes_tbd"], perm=[1, 0, 2]),
        oh.make_node("Reshape", ["visemes_tbd", "c_vis_shape"], ["visemes"]),
    ]
    consts = [oh.make_tensor("c_one", TP.INT64, [], [1]), oh.make_tensor("c_true", TP.BOOL, [], [True]),
              oh.make_tensor("c_vis_shape", TP.INT64, [3], [1, -1, d]),
              oh.make_tensor("c_rows_shape", TP.INT64, [2], [-1, d]), oh.make_tensor("c_axes0", TP.INT64, [1], [0]),
              oh.make_tensor("c_zero", TP.INT64, [], [0])]
    graph = oh.make_graph(main_nodes, "viseme_loop",
                          [oh.make_tensor_value_info("audio", TP.FLOAT, [1, "T", d]),
                           oh.make_tensor_value_info("prev", TP.FLOAT, [1, d]),
                           oh.make_tensor_value_info("k_cache", TP.FLOAT, [1, heads, "L", head_dim]),
                           oh.make_tensor_value_info("v_cache", TP.FLOAT, [1, heads, "L", head_dim]),
                           oh.make_tensor_value_info("start", TP.INT64, [])],
                          [oh.make_tensor_value_info("visemes", TP.FLOAT, [1, "T", d]),
                           oh.make_tensor_value_info("prev_out", TP.FLOAT, [1, d]),
                           oh.make_tensor_value_info("k_cache_out", TP.FLOAT, [1, heads, "L2", head_dim]),
                           oh.make_tensor_value_info("v_cache_out", TP.FLOAT, [1, heads, "L2", head_dim])],
                          initializer=list(g.initializer) + consts + pe_inits)
    model = oh.make_model(graph, opset_imports=list(step.opset_import), producer_name="imitator-export")
    model.ir_version = step.ir_version
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))


def loop_feeds(feats: np.ndarray, heads: int, head_dim: int, d: int) -> dict:
    """Inputs for viseme_loop.onnx decoding `feats` (1,T,d) from the start token."""
    z = np.zeros((1, heads, 0, head_dim), np.float32)
    return {"audio": feats, "prev": np.zeros((1, d), np.float32), "k_cache": z, "v_cache": z.copy(),
            "start": np.array(0, np.int64)}


# ------------------------------------------------------------------------------------------------
# loading
# ------------------------------------------------------------------------------------------------
def load_run_for_export(run_dir: Path, which: str = "best"):
    """-> (model in eval mode, config.json dict, Topology)."""
    from face.topology import Topology, default_topology
    from model.imitator import load_run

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


def _save_basis(path: Path, md, template: np.ndarray, style_vec: torch.Tensor) -> None:
    """basis (64,V,3), bias (V,3), template (V,3), style (64,), weight (V*3,64) (model/adapt.py's keys + style)."""
    W = md.basis.weight.detach().cpu().numpy().astype(np.float32)          # (V*3, 64)
    b = md.basis.bias.detach().cpu().numpy().astype(np.float32)            # (V*3,)
    V = W.shape[0] // 3
    basis = np.ascontiguousarray(W.T.reshape(W.shape[1], V, 3))
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, basis=basis, bias=b.reshape(V, 3), template=np.asarray(template, np.float32).reshape(V, 3),
             style=style_vec.detach().cpu().numpy().astype(np.float32).reshape(-1), weight=W)
    tmp.replace(path)


def _export_motion(md, style_vec: torch.Tensor, template: np.ndarray, out: Path) -> None:
    baked = BakedMotion(md, style_vec, torch.as_tensor(np.asarray(template, np.float32))).eval()
    _export(baked, (torch.zeros(1, 7, md.style.weight.shape[0]),), out, ["visemes"], ["coefficients", "vertices"],
            {"visemes": {1: "T"}, "coefficients": {1: "T"}, "vertices": {1: "T"}})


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
            p, k, v = step.run(None, {"prev": p, "audio_t": feats[:, i], "t": np.array(i, np.float32),
                                      "k_cache": k, "v_cache": v})

    def med(fn):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(ts))

    return {"frames": frames, "loop_ms": med(lambda: loop.run(None, loop_feeds(feats, heads, head_dim, d))),
            "step_ms": med(run_step)}


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------
def export_model(run_dir: Path, out: Path, which: str = "best", style: int | str | None = None,
                 decoder_mode: str | None = None, progress=print) -> Path:
    """Export a run directory to an ONNX model directory `out`. Returns `out`."""
    with torch.no_grad():
        return _export_model(run_dir, out, which, style, decoder_mode, progress)


def _export_model(run_dir, out, which, style, decoder_mode, progress) -> Path:
    run_dir, out = Path(run_dir), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model, meta, topo = load_run_for_export(run_dir, which)
    cfg = model.cfg
    if cfg.encoder != "mel":
        raise NotImplementedError(f"ONNX export supports the 'mel' audio encoder (this run uses {cfg.encoder!r})")
    enc, dec, md = model.audio_encoder, model.viseme_decoder, model.motion_decoder
    H, dh, d = dec.h, dec.dh, dec.d
    t0 = time.perf_counter()

    S = 16000
    audio = torch.randn(1, S) * 0.1
    _export(Frontend(enc), (audio,), out / "audio_frontend.onnx", ["audio"], ["logmel"],
            {"audio": {1: "S"}, "logmel": {2: "N"}})
    grid = mel_grid(enc)
    check_mel_grid(grid)
    mel = enc.features(audio)
    N, T = mel.shape[-1], 30
    pos = torch.from_numpy(mel_positions(N, T, grid))
    _export(EncoderBody(enc), (mel, pos), out / "audio_encoder.onnx", ["mel", "positions"], ["features"],
            {"mel": {2: "N"}, "positions": {0: "T"}, "features": {1: "T"}})
    progress(f"audio encoder exported ({time.perf_counter() - t0:.1f} s)")

    k = torch.randn(1, H, 3, dh)
    _export(Step(dec), (torch.randn(1, d), torch.randn(1, d), torch.tensor(3.0), k, torch.randn(1, H, 3, dh)),
            out / "viseme_step.onnx", ["prev", "audio_t", "t", "k_cache", "v_cache"],
            ["out", "k_cache_out", "v_cache_out"],
            {"k_cache": {2: "L"}, "v_cache": {2: "L"}, "k_cache_out": {2: "L1"}, "v_cache_out": {2: "L1"}})
    with tempfile.TemporaryDirectory() as tmp:
        pe_path = Path(tmp) / "pe.onnx"
        _export(PositionalEncoding(d), (torch.arange(5, dtype=torch.float32),), pe_path, ["positions"], ["pe"],
                {"positions": {0: "T"}, "pe": {0: "T"}})
        build_loop_model(out / "viseme_step.onnx", out / "viseme_loop.onnx", H, dh, d, pe_path=pe_path)
    progress(f"viseme decoder exported (step + loop) ({time.perf_counter() - t0:.1f} s)")

    style_vec = generic_style(model, meta, style)
    _export_motion(md, style_vec, topo.template, out / "motion_decoder.onnx")
    _save_basis(out / "basis.npz", md, topo.template, style_vec)
    topo.save(out / "topology.npz")
    progress(f"motion decoder exported ({time.perf_counter() - t0:.1f} s)")

    timing = time_decoder_modes(out, H, dh, d)
    # the Loop graph unless per-frame step calls are clearly faster here (timings on a shared CPU are noisy)
    mode = decoder_mode or ("step" if timing["step_ms"] < 0.85 * timing["loop_ms"] else "loop")
    ckpt = run_dir / f"{which}.pt"
    version = f"{run_dir.name}-{sha256_file(ckpt)[:12]}" if ckpt.exists() else run_dir.name
    metadata = {
        "model_version": version,
        "fps": int(meta.get("fps", cfg.fps)),
        "sample_rate": int(meta.get("sample_rate", cfg.sample_rate)),
        "topology": topo.name,
        "num_vertices": int(topo.num_vertices),
        "num_basis": int(md.basis.weight.shape[1]),
        "d_model": int(d), "heads": int(H), "head_dim": int(dh),
        "n_fft": int(cfg.n_fft), "hop": int(cfg.hop), "n_mels": int(cfg.n_mels),
        "encoder": cfg.encoder,
        "mel_grid": grid,
        "decoder_mode": mode,
        "decoder_timing_ms": timing,
        "style": "mean of training styles" if style is None else f"training style {style}",
        "styles": meta.get("styles", []),
        "source_run": str(run_dir),
        "checkpoint": which,
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "opset": OPSET,
        "files": {name: sha256_file(out / name) for name in MODEL_FILES},
    }
    (out / "metadata.json").write_text(json.dumps(metadata, indent=2))
    progress(f"wrote {out} (decoder_mode={mode}: loop {timing['loop_ms']:.1f} ms vs step {timing['step_ms']:.1f} ms "
             f"for {timing['frames']} frames)")
    return out


def _load_profile(profile_dir: Path) -> tuple[torch.Tensor, np.ndarray | None, dict]:
    """An adapted profile (model/adapt.py: style.npy, basis.npz {basis, bias, template, weight}, template.npy)
    -> (style vector (64,), template (V,3) or None, motion-decoder state overrides {"basis.weight", "basis.bias"})."""
    profile_dir = Path(profile_dir)
    if not (profile_dir / "style.npy").exists():
        raise FileNotFoundError(f"{profile_dir}/style.npy not found: not a profile written by model/adapt.py")
    style = torch.as_tensor(np.load(profile_dir / "style.npy").astype(np.float32)).reshape(-1)
    state: dict = {}
    template = None
    if (profile_dir / "basis.npz").exists():
        with np.load(profile_dir / "basis.npz", allow_pickle=False) as z:
            if "weight" in z:
                W = z["weight"].astype(np.float32)                                   # (V*3, 64)
            else:
                B = z["basis"].astype(np.float32)                                    # (64, V, 3)
                W = B.reshape(B.shape[0], -1).T
            state["basis.weight"] = torch.as_tensor(np.ascontiguousarray(W))
            state["basis.bias"] = torch.as_tensor(z["bias"].astype(np.float32).reshape(-1))
            if "template" in z:
                template = z["template"].astype(np.float32)
    if (profile_dir / "template.npy").exists():
        template = np.load(profile_dir / "template.npy").astype(np.float32)
    return style, template, state


def export_profile(run_dir: Path, profile_dir: Path, which: str = "best") -> Path:
    """Write motion_decoder.onnx (profile style baked in, refined basis, the user's template) and basis.npz
    into `profile_dir`; update profile.json with their sha256 and the model version."""
    with torch.no_grad():
        return _export_profile(run_dir, profile_dir, which)


def _export_profile(run_dir, profile_dir, which) -> Path:
    import copy
    run_dir, profile_dir = Path(run_dir), Path(profile_dir)
    model, meta, topo = load_run_for_export(run_dir, which)
    style_vec, template, state = _load_profile(profile_dir)
    md = copy.deepcopy(model.motion_decoder).eval()
    with torch.no_grad():
        for name, value in state.items():
            md.get_parameter(name).copy_(value)
    template = topo.template if template is None else template
    _export_motion(md, style_vec, template, profile_dir / "motion_decoder.onnx")
    _save_basis(profile_dir / "basis.npz", md, template, style_vec)
    pj = profile_dir / "profile.json"
    info = json.loads(pj.read_text()) if pj.exists() else {}
    ckpt = run_dir / f"{which}.pt"
    info.update({"exported_from": str(run_dir),
                 "model_version": f"{run_dir.name}-{sha256_file(ckpt)[:12]}" if ckpt.exists() else run_dir.name,
                 "files": {**info.get("files", {}),
                           **{n: sha256_file(profile_dir / n) for n in ("motion_decoder.onnx", "basis.npz")}}})
    tmp = pj.with_suffix(".tmp")
    tmp.write_text(json.dumps(info, indent=2))
    tmp.replace(pj)
    return profile_dir
