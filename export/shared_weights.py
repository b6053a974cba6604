"""Several ONNX graphs of one set of weights, their large tensors stored once: `share_weights` moves each
graph's initializers of at least `min_bytes` into one file beside them (ONNX external data: location, offset,
length), a tensor whose bytes, dtype and shape are already there pointing at that copy whatever its name.

Same graphs in, same bytes out (graphs and weights file): tensors are written in the order the graphs and
their initializers are given, each at the next `ALIGN`-byte offset (page-aligned, so onnxruntime may map
rather than copy them).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import onnx
from onnx import TensorProto
from onnx.external_data_helper import set_external_data

ALIGN = 4096
MIN_BYTES = 1024  # smaller tensors stay inline: an external entry would cost about as much as the data


def _initializers(graph: onnx.GraphProto) -> Iterator[TensorProto]:
    """The graph's initializers, then its subgraphs' (If/Loop bodies), in file order."""
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _initializers(attr.g)
            elif attr.type == onnx.AttributeProto.GRAPHS:
                for g in attr.graphs:
                    yield from _initializers(g)


def share_weights(
    sources: Sequence[Path], targets: Sequence[Path], weights: Path, min_bytes: int = MIN_BYTES
) -> dict[str, int]:
    """Read each inline graph `sources[i]`, write it to `targets[i]` with its large tensors in `weights` (a file
    in the targets' directory: onnxruntime resolves the location relative to the graph). Each file is written
    under a temporary name and renamed, so an interrupted run leaves no half-written file under a final name.
    Returns counts: tensors moved, unique tensors stored, bytes in the weights file."""
    weights = Path(weights)
    if any(Path(t).parent.resolve() != weights.parent.resolve() for t in targets):
        raise ValueError("the graphs and their weights file must share one directory")
    if len(sources) != len(targets):
        raise ValueError("one target per source graph")
    tmp_weights = weights.with_name(weights.name + ".tmp")
    try:
        models, stored, size = _move_tensors(sources, tmp_weights, weights.name, min_bytes)
    except BaseException:
        tmp_weights.unlink(missing_ok=True)
        raise
    os.replace(tmp_weights, weights)  # first: the graphs point into it
    for model, target in zip(models, targets, strict=True):
        tmp = Path(target).with_name(Path(target).name + ".tmp")
        tmp.write_bytes(model.SerializeToString())
        os.replace(tmp, target)
    moved = sum(1 for m in models for t in _initializers(m.graph) if t.data_location == TensorProto.EXTERNAL)
    return {"moved": moved, "stored": stored, "bytes": size}


def _move_tensors(
    sources: Sequence[Path], path: Path, location: str, min_bytes: int
) -> tuple[list[onnx.ModelProto], int, int]:
    """The source graphs with every large tensor pointing at its one copy in `path` (written here, named
    `location` in the graphs); -> (graphs, unique tensors, bytes written)."""
    stored: dict[tuple[str, int, tuple[int, ...]], tuple[int, int]] = {}  # content key -> (offset, length)
    models, size = [], 0
    with open(path, "wb") as out:
        for src in sources:
            model = onnx.load(str(src), load_external_data=False)
            for t in _initializers(model.graph):
                if t.data_location == TensorProto.EXTERNAL:
                    raise ValueError(f"{src}: {t.name} already uses external data")
                if not t.HasField("raw_data") or len(t.raw_data) < min_bytes:
                    continue
                key = (hashlib.sha256(t.raw_data).hexdigest(), int(t.data_type), tuple(int(d) for d in t.dims))
                if key not in stored:
                    offset = -(-size // ALIGN) * ALIGN
                    out.write(b"\0" * (offset - size))
                    out.write(t.raw_data)
                    stored[key] = (offset, len(t.raw_data))
                    size = offset + len(t.raw_data)
                offset, length = stored[key]
                set_external_data(t, location, offset, length)
                t.ClearField("raw_data")
            models.append(model)
    return models, len(stored), size
