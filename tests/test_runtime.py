"""runtime.animator.Animator (onnxruntime) against the torch model it was exported from.

The model is randomly initialised (with a random, non-zero motion basis) and saved as a run
directory in model/train.py's format, then exported with export.model."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

# after the importorskip: these import torch, and without it the module is skipped rather than failing
from harness.random_run import make_random_run  # noqa: E402
from imitator.export.model import export_model  # noqa: E402
from imitator.export.profile import export_profile  # noqa: E402
from imitator.runtime.animator import Animator  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def speechlike(seconds: float, seed: int = 0) -> np.ndarray:
    """The speed benchmark's speech-like test signal, at 16 kHz."""
    from benchmarks.speed import speechlike as bench_speechlike

    return bench_speechlike(seconds, sr=16000, seed=seed)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("rt")
    run = make_random_run(root / "run", seed=0)
    model_dir = export_model(run, root / "model", progress=lambda *_: None)
    from imitator.model.imitator import load_run

    model, meta = load_run(run)
    return {"run": run, "model_dir": model_dir, "model": model, "root": root}


@pytest.fixture(scope="module")
def animator(exported):
    return Animator(exported["model_dir"], threads=1)


def torch_reference(model, audio, template, style_vec):
    with torch.no_grad():
        return model.generate(audio, template, style_vec=np.asarray(style_vec, np.float32))


def test_ort_matches_torch_10s(exported, animator):
    audio = speechlike(10.0)
    anim = animator.animate(audio)
    model = exported["model"]
    sv = model.motion_decoder.style.weight.mean(1).detach().numpy()
    ref = torch_reference(model, audio, animator.generic.template, sv)
    assert anim.vertices.shape == ref.shape == (300, animator.generic.template.shape[0], 3)
    assert np.abs(ref - ref[:1]).max() > 1e-4  # there is motion to compare
    assert np.abs(anim.vertices - ref).max() <= 1e-5
    assert np.abs(anim.reconstruct() - anim.vertices).max() <= 1e-5  # GLB morph weights reproduce vertices
    assert anim.info["encoder_windows"] == [(0, 300)] and anim.info["exact"]


def test_step_graph_equals_loop_graph_and_full_recompute(exported, animator):
    """Incremental KV-cache decoding (ORT step graph, ORT Loop graph) == full-prefix recompute (torch)."""
    model = exported["model"]
    dec = model.viseme_decoder
    rng = np.random.default_rng(1)
    feats = rng.standard_normal((60, 64)).astype(np.float32)
    step = Animator(exported["model_dir"], decoder_mode="step")
    v_step = step.decode_visemes(feats)
    v_loop = (
        animator.decode_visemes(feats)
        if animator.decoder_mode == "loop"
        else Animator(exported["model_dir"], decoder_mode="loop").decode_visemes(feats)
    )
    with torch.no_grad():
        a = torch.from_numpy(feats)[None]
        outs = torch.zeros(1, 0, 64)
        for t in range(60):  # the reference implementation's O(T^2) inference
            inp = torch.cat([torch.zeros(1, 1, 64), outs], 1)
            outs = torch.cat([outs, dec(inp, a[:, : t + 1])[:, -1:]], 1)
    full = outs[0].numpy()
    assert np.abs(v_step - full).max() <= 1e-5
    assert np.abs(v_loop - full).max() <= 1e-5


def test_rolling_cache_matches_torch_with_the_same_rule(exported):
    """Beyond max_cache_frames the cache is trimmed between decoder chunks to the first `sink` + the most
    recent positions; Loop graph, step graph and torch's step with the same rule agree."""
    model = exported["model"]
    dec = model.viseme_decoder
    feats = np.random.default_rng(2).standard_normal((90, 64)).astype(np.float32)
    N, sink, C = 25, 4, 10
    loop = Animator(
        exported["model_dir"], decoder_mode="loop", max_cache_frames=N, cache_sink=sink, decoder_chunk_frames=C
    )  # chunks hand the state on
    step = Animator(
        exported["model_dir"], decoder_mode="step", max_cache_frames=N, cache_sink=sink, decoder_chunk_frames=C
    )
    with torch.no_grad():
        k, v = dec.empty_cache(1)
        p = torch.zeros(1, 64)
        ref = []
        for t in range(90):
            p, k, v = dec.step(p, torch.from_numpy(feats[t : t + 1]), t, k, v)
            if (t + 1) % C == 0 and k.shape[2] > N:
                k = torch.cat([k[:, :, :sink], k[:, :, -(N - sink) :]], 2)
                v = torch.cat([v[:, :, :sink], v[:, :, -(N - sink) :]], 2)
            ref.append(p[0].numpy())
    ref = np.stack(ref)
    assert np.abs(loop.decode_visemes(feats) - ref).max() <= 1e-5
    assert np.abs(step.decode_visemes(feats) - ref).max() <= 1e-5
    full = Animator(exported["model_dir"]).decode_visemes(feats)
    assert np.abs(full[:N] - ref[:N]).max() <= 1e-5  # identical while the cache is not full


def _frame_jumps(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(v, axis=0), axis=-1).max(axis=1)  # (T-1,) max vertex jump per frame


def test_no_seams_at_encoder_window_boundaries(exported):
    overlap = 30
    a = Animator(exported["model_dir"], encoder_window_frames=150, encoder_overlap_frames=overlap, context_frames=60)
    audio = speechlike(20.0, seed=3)
    anim = a.animate(audio)
    wins = anim.info["encoder_windows"]
    assert len(wins) >= 4 and all(e - s <= 150 for s, e in wins)
    jumps = _frame_jumps(anim.vertices)
    boundary = np.zeros_like(jumps, bool)
    for s, _ in wins[1:]:
        boundary[[s - 1, s, s + overlap - 1, s + overlap]] = True  # where a window's contribution starts / is complete
    p99 = np.percentile(jumps[~boundary], 99)
    assert jumps[boundary].max() <= p99, (jumps[boundary].max(), p99)
    # the windowed result is close to the single-window (exact) one
    whole = Animator(exported["model_dir"], encoder_window_frames=1000).animate(audio)
    assert whole.info["exact"] and not anim.info["exact"]
    motion = np.abs(whole.vertices - whole.template[None]).max()
    assert np.abs(whole.vertices - anim.vertices).max() < 0.05 * motion


def test_rolling_cache_is_continuous(exported):
    N, C = 200, 100
    audio = speechlike(20.0, seed=7)
    anim = Animator(exported["model_dir"], max_cache_frames=N, decoder_chunk_frames=C).animate(audio)
    whole = Animator(exported["model_dir"], max_cache_frames=10_000).animate(audio)
    # nothing is trimmed before the cache exceeds N at a chunk boundary (after frame 299 here)
    assert np.abs(anim.vertices[:300] - whole.vertices[:300]).max() <= 1e-6
    assert np.abs(anim.vertices[300:] - whole.vertices[300:]).max() > 0
    jumps = _frame_jumps(anim.vertices)
    at = np.zeros_like(jumps, bool)
    for c0 in range(300, 600, C):  # frames right after each trim
        at[c0 - 1 : c0 + 1] = True
    assert jumps[at].max() <= np.percentile(jumps[~at], 99)


@pytest.mark.slow
def test_300s_audio_runs_in_bounded_windows(animator):
    audio = speechlike(300.0, seed=4)
    seen = []
    t0 = time.perf_counter()
    anim = animator.animate(audio, progress=lambda stage, frac: seen.append((stage, frac)))
    dt = time.perf_counter() - t0
    assert anim.vertices.shape[0] == 9000 and np.isfinite(anim.vertices).all()
    assert max(e - s for s, e in anim.info["encoder_windows"]) <= animator.encoder_window_frames
    assert [st for st, _ in seen][0] == "encoder" and seen[-1] == ("motion", 1.0)
    assert all(0 < f <= 1 for _, f in seen)
    assert dt < 60


def test_profile_export_and_lru(exported, tmp_path):
    model = exported["model"]
    V = model.cfg.num_vertices
    rng = np.random.default_rng(5)
    prof = tmp_path / "profile"
    prof.mkdir()
    style = rng.standard_normal(64).astype(np.float32) * 0.3
    W = model.motion_decoder.basis.weight.detach().numpy() * 1.5
    b = model.motion_decoder.basis.bias.detach().numpy().reshape(V, 3)
    template = animator_template = (np.load(exported["model_dir"] / "basis.npz")["template"] + 0.001).astype(np.float32)
    np.save(prof / "style.npy", style)
    np.save(prof / "template.npy", template)
    np.savez(prof / "basis.npz", basis=W.T.reshape(-1, V, 3), bias=b, template=template, weight=W)
    (prof / "profile.json").write_text("{}")
    export_profile(exported["run"], prof)
    assert (prof / "motion_decoder.onnx").exists()
    a = Animator(exported["model_dir"], profile_cache_size=1, close_heard_bilabials=False)  # the raw output
    audio = speechlike(3.0, seed=6)
    anim = a.animate(audio, profile_dir=prof)
    import copy

    m2 = copy.deepcopy(model)
    with torch.no_grad():
        m2.motion_decoder.basis.weight.copy_(torch.from_numpy(W))
    ref = torch_reference(m2, audio, animator_template, style)
    assert np.abs(anim.vertices - ref).max() <= 1e-5
    assert np.abs(anim.template - template).max() == 0
    first = a.motion_for(prof)
    assert a.motion_for(prof) is first  # cached
    generic = a.animate(audio)
    assert np.abs(generic.vertices - anim.vertices).max() > 1e-4
    # LRU of size 1: a second profile evicts the first
    prof2 = tmp_path / "profile2"
    prof2.mkdir()
    for f in ("style.npy", "template.npy", "basis.npz", "profile.json"):
        (prof2 / f).write_bytes((prof / f).read_bytes())
    export_profile(exported["run"], prof2)
    a.motion_for(prof2)
    assert a.motion_for(prof) is not first


def test_runtime_never_imports_torch():
    code = (
        "import sys; import runtime.animator, runtime.audio, runtime.gltf, runtime.npz; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)


def test_concurrent_animate_is_consistent(animator):
    from concurrent.futures import ThreadPoolExecutor

    clips = [speechlike(2.0 + i, seed=10 + i) for i in range(4)]
    serial = [animator.animate(c).vertices for c in clips]
    with ThreadPoolExecutor(4) as ex:
        parallel = list(ex.map(lambda c: animator.animate(c).vertices, clips))
    for a, b in zip(serial, parallel, strict=True):
        assert np.array_equal(a, b)
