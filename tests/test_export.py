"""export.onnx_export: the model directory's files, metadata and hashes."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from export.onnx_export import MODEL_FILES, export_model, sha256_file  # noqa: E402
from export.random_run import make_random_run  # noqa: E402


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
    assert set(meta["files"]) == set(MODEL_FILES)
    for name, digest in meta["files"].items():
        assert sha256_file(out / name) == digest
    for name in MODEL_FILES:
        if name.endswith(".onnx"):
            onnx.checker.check_model(str(out / name))


def test_basis_is_the_final_linear(model_dir):
    run, out = model_dir
    from model.imitator import load_run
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
