"""export/shared_weights.py on small graphs: a tensor is stored once by its content whatever its name in each
graph, tensors that differ are stored once each, small ones stay inline, and onnxruntime computes what the
inline graphs compute (the Whisper graphs' own check is tests/test_whisper.py)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from imitator.export.shared_weights import ALIGN, share_weights  # noqa: E402

rng = np.random.default_rng(0)
W = rng.standard_normal((8, 64)).astype(np.float32)  # 2 kB: moved
V = rng.standard_normal((64, 32)).astype(np.float32)  # 8 kB: moved, only in the second graph
B = rng.standard_normal(64).astype(np.float32)  # 256 B: stays inline


def graph(path: Path, names: dict[str, str], extra: bool) -> None:
    """y = x @ W + B (then @ V when `extra`), the initializers under `names`."""
    nodes = [helper.make_node("MatMul", ["x", names["W"]], ["h"]), helper.make_node("Add", ["h", names["B"]], ["a"])]
    inits = [numpy_helper.from_array(W, names["W"]), numpy_helper.from_array(B, names["B"])]
    out_dim = 64
    if extra:
        nodes.append(helper.make_node("MatMul", ["a", "v"], ["y"]))
        inits.append(numpy_helper.from_array(V, "v"))
        out_dim = 32
    else:
        nodes.append(helper.make_node("Identity", ["a"], ["y"]))
    g = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, out_dim])],
        inits,
    )
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def run(path: Path, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


def test_tensors_are_stored_once_by_content_and_the_graphs_compute_the_same(tmp_path):
    src, out, again = tmp_path / "src", tmp_path / "out", tmp_path / "again"
    for d in (src, out, again):
        d.mkdir()
    graph(src / "a.onnx", {"W": "enc.w", "B": "enc.b"}, extra=False)
    graph(src / "b.onnx", {"W": "step.w", "B": "step.b"}, extra=True)
    sources = [src / "a.onnx", src / "b.onnx"]
    counts = share_weights(sources, [out / "a.onnx", out / "b.onnx"], out / "w.bin")
    assert counts == {"moved": 3, "stored": 2, "bytes": ALIGN + V.nbytes}  # W twice (one copy), V once, B inline
    blob = (out / "w.bin").read_bytes()
    assert blob[: W.nbytes] == W.tobytes() and blob[ALIGN:] == V.tobytes()
    assert sorted(p.name for p in out.iterdir()) == ["a.onnx", "b.onnx", "w.bin"]  # no temporary file left
    for name in ("a.onnx", "b.onnx"):
        inits = {t.name: t for t in onnx.load(str(out / name), load_external_data=False).graph.initializer}
        small = next(t for n, t in inits.items() if n.endswith(".b"))
        assert small.data_location != TensorProto.EXTERNAL and np.array_equal(numpy_helper.to_array(small), B)
        big = next(t for n, t in inits.items() if n.endswith(".w"))
        assert {e.key: e.value for e in big.external_data} == {
            "location": "w.bin",
            "offset": "0",
            "length": str(W.nbytes),
        }
        x = rng.standard_normal((5, 8)).astype(np.float32)
        assert np.array_equal(run(out / name, x), run(src / name, x))
    # the same graphs give the same bytes
    share_weights(sources, [again / "a.onnx", again / "b.onnx"], again / "w.bin")
    for name in ("a.onnx", "b.onnx", "w.bin"):
        assert (
            hashlib.sha256((out / name).read_bytes()).digest() == hashlib.sha256((again / name).read_bytes()).digest()
        )


def test_the_graphs_and_their_weights_must_share_a_directory(tmp_path):
    graph(tmp_path / "a.onnx", {"W": "w", "B": "b"}, extra=False)
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(ValueError, match="one directory"):
        share_weights([tmp_path / "a.onnx"], [tmp_path / "elsewhere" / "a.onnx"], tmp_path / "w.bin")
