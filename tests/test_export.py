"""export.model: the model directory's files, metadata and hashes."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

# after the importorskips: these import torch and onnx, and without them the module is skipped rather than failing
from harness.random_run import make_random_run  # noqa: E402
from imitator.export.model import export_model, model_files  # noqa: E402
from imitator.export.wrappers import sha256_file  # noqa: E402


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("exp")
    run = make_random_run(root / "run", seed=1)
    return run, export_model(run, root / "model", progress=lambda *_: None)


def test_files_and_metadata(model_dir):
    run, out = model_dir
    meta = json.loads((out / "metadata.json").read_text())
    for key in ("model_version", "fps", "sample_rate", "topology", "num_basis", "files", "decoder_mode", "mel_grid"):
        assert key in meta
    assert meta["fps"] == 30 and meta["sample_rate"] == 16000 and meta["num_basis"] == 64
    assert meta["decoder_mode"] in ("loop", "step")
    assert meta["frontend"] == "logmel" and set(meta["files"]) == set(model_files("logmel"))
    for name, digest in meta["files"].items():
        assert sha256_file(out / name) == digest
    for name in model_files("logmel"):
        if name.endswith(".onnx"):
            onnx.checker.check_model(str(out / name))


def test_basis_is_the_final_linear(model_dir):
    run, out = model_dir
    from imitator.model.imitator import load_run

    model, _ = load_run(run)
    z = np.load(out / "basis.npz")
    W = model.motion_decoder.basis.weight.detach().numpy()
    V = W.shape[0] // 3
    assert z["basis"].shape == (64, V, 3)
    c = np.random.default_rng(0).standard_normal(64).astype(np.float32)
    np.testing.assert_allclose(np.einsum("k,kvc->vc", c, z["basis"]), (W @ c).reshape(V, 3), atol=1e-6)
    np.testing.assert_allclose(z["bias"].reshape(-1), model.motion_decoder.basis.bias.detach().numpy())


def test_dynamic_lengths(model_dir):
    import onnxruntime as ort

    _, out = model_dir
    s = ort.InferenceSession(str(out / "motion_decoder.onnx"), providers=["CPUExecutionProvider"])
    for T in (1, 5, 333):
        coef, verts = s.run(None, {"visemes": np.zeros((1, T, 64), np.float32)})
        assert coef.shape == (1, T, 64) and verts.shape[:2] == (1, T)
    f = ort.InferenceSession(str(out / "audio_frontend.onnx"), providers=["CPUExecutionProvider"])
    for S in (400, 16000, 16123):
        assert f.run(None, {"audio": np.zeros((1, S), np.float32)})[0].shape[2] == S // 160 + 1


@pytest.mark.slow
def test_real_training_run_and_adapted_profile(tmp_path):
    """A (tiny) real model/train.py run and a real model/adapt.py profile export and run in the runtime."""
    from typer.testing import CliRunner

    from harness.fake_corpus import make_fake_corpus
    from imitator.cli import app
    from imitator.corpus import format as cf
    from imitator.model.adapt import ReferenceClip, adapt_profile
    from imitator.model.config import AdaptConfig, ModelConfig, TrainConfig
    from imitator.model.imitator import load_run
    from imitator.model.train import train
    from imitator.runtime.animator import Animator

    corpus = make_fake_corpus(tmp_path / "corpus", num_vertices=30)
    run = tmp_path / "run"
    train(
        corpus,
        run,
        TrainConfig(epochs=1, minutes=1.0, threads=1, augment=False),
        ModelConfig(encoder="mel", mel_transformer_layers=1, mel_channels=32),
        progress=False,
        log=lambda *a: None,
    )
    res = CliRunner().invoke(app, ["export", str(run), "--out", str(tmp_path / "model")])
    assert res.exit_code == 0, res.output
    seqs = [cf.read_sequence(corpus, "test0", f"seq{j:02d}") for j in range(2)]
    clips = [ReferenceClip(vertices=s.vertices, audio=s.audio, template=s.template) for s in seqs]
    prof = adapt_profile(
        run, clips, tmp_path / "profile", config=AdaptConfig(stage1_steps=5, stage2_steps=5, threads=1)
    )
    res = CliRunner().invoke(app, ["export", str(prof)])
    assert res.exit_code == 0, res.output
    info = json.loads((prof / "profile.json").read_text())
    assert set(info["files"]) == {"motion_decoder.onnx", "basis.npz"}
    assert info["model_version"] == json.loads((tmp_path / "model" / "metadata.json").read_text())["model_version"]

    audio = seqs[0].audio
    # the raw output: the runtime would also close the profile where the generic style closes (runtime/guide.py)
    anim = Animator(tmp_path / "model", close_heard_bilabials=False).animate(audio, profile_dir=prof)
    model, _ = load_run(run)
    z = np.load(prof / "basis.npz")
    with torch.no_grad():
        a = torch.from_numpy(audio)[None]
        vis = model.visemes(a, anim.num_frames)
        coef = model.motion_decoder.coefficients(vis, torch.from_numpy(np.load(prof / "style.npy")))
        disp = torch.nn.functional.linear(coef, torch.from_numpy(z["weight"]), torch.from_numpy(z["bias"].reshape(-1)))
        ref = (torch.from_numpy(np.load(prof / "template.npy"))[None] + disp.view(anim.num_frames, -1, 3)).numpy()
    assert np.abs(anim.vertices - ref).max() <= 1e-5


def test_export_leaves_grad_mode_alone(tmp_path):
    assert torch.is_grad_enabled()
    export_model(make_random_run(tmp_path / "run", seed=2), tmp_path / "m", progress=lambda *_: None)
    assert torch.is_grad_enabled()
