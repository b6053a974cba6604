"""The whole autoregressive viseme loop as one ONNX graph: the exported KV-cache step wrapped in an
ONNX Loop, with the audio-only and position-only parts of the step hoisted out of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _renamed_copy(node, name: str, inputs, outputs):
    """A copy of `node` with a new name, inputs and outputs (the same op, attributes and subgraphs)."""
    import onnx

    m = onnx.NodeProto()
    m.CopyFrom(node)
    m.name = name
    del m.input[:]
    m.input.extend(inputs)
    del m.output[:]
    m.output.extend(outputs)
    return m


def build_loop_model(
    step_path: Path, out_path: Path, heads: int, head_dim: int, d: int, pe_path: Path | None = None
) -> None:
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

    def rn(x):
        return x if (x == "" or x in inits) else P + x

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
            pre_nodes.append(
                _renamed_copy(
                    n,
                    "pre/" + (n.name or n.op_type),
                    [x if x in inits else "pre/" + x for x in n.input],
                    ["pre/" + x for x in n.output],
                )
            )
    # position-only cone (the sinusoidal encoding of t), replaced by a precomputed table when pe_path is given
    const_outs = {o for n in g.node if n.op_type == "Constant" for o in n.output}
    t_cone, t_known = [], {"t"}
    for n in g.node:
        if (
            n.op_type != "Constant"
            and n.input
            and any(x in t_known for x in n.input)
            and all(x in t_known or x in inits or x in const_outs for x in n.input)
        ):
            t_cone.append(n)
            t_known.update(n.output)
    t_ids = {id(n) for n in t_cone}
    t_prod = {o for n in t_cone for o in n.output}
    t_out = {x for n in g.node if id(n) not in t_ids for x in n.input if x in t_prod} | {
        o.name for o in g.output if o.name in t_prod
    }
    hoist_pe = (
        pe_path is not None
        and len(t_out) == 1
        and "t" not in {x for n in g.node if id(n) not in t_ids for x in n.input}
    )
    pe_inits = []
    if hoist_pe:
        pe = onnx.load(str(pe_path)).graph
        for i in pe.initializer:
            j = onnx.TensorProto()
            j.CopyFrom(i)
            j.name = "pe/" + i.name
            pe_inits.append(j)
        pre_nodes += [
            oh.make_node("Add", ["c_zero", "num_frames"], ["pe/T"]),
            oh.make_node("Add", ["start", "pe/T"], ["pe/end"]),
            oh.make_node("Range", ["start", "pe/end", "c_one"], ["pe/pos_i"]),
            oh.make_node("Cast", ["pe/pos_i"], ["pe/" + pe.input[0].name], to=TP.FLOAT),
        ]
        for n in pe.node:
            pre_nodes.append(
                _renamed_copy(
                    n,
                    "pe/" + (n.name or n.op_type),
                    ["" if x == "" else "pe/" + x for x in n.input],
                    ["pe/" + x for x in n.output],
                )
            )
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
        nodes += [
            oh.make_node("Add", ["iter", "start"], ["pos_i"]),
            oh.make_node("Cast", ["pos_i"], [P + "t"], to=TP.FLOAT),
        ]
    for n in g.node:
        if id(n) in cone_ids or id(n) in t_ids:
            continue
        nodes.append(_renamed_copy(n, P + (n.name or n.op_type), [rn(x) for x in n.input], [rn(x) for x in n.output]))
    nodes += [oh.make_node("Identity", ["cond_in"], ["cond_out"]), oh.make_node("Identity", [P + "out"], ["scan_out"])]
    body_outputs = {"cond_out", P + "out", P + "k_cache_out", P + "v_cache_out", "scan_out"}
    while True:  # drop nodes left without consumers by the hoisting
        used = {x for n in nodes for x in n.input} | body_outputs
        keep = [n for n in nodes if any(o in used for o in n.output)]
        if len(keep) == len(nodes):
            break
        nodes = keep
    cache = [1, heads, None, head_dim]
    body = oh.make_graph(
        nodes,
        "viseme_step_body",
        [
            oh.make_tensor_value_info("iter", TP.INT64, []),
            oh.make_tensor_value_info("cond_in", TP.BOOL, []),
            oh.make_tensor_value_info("prev_in", TP.FLOAT, [1, d]),
            oh.make_tensor_value_info("k_in", TP.FLOAT, cache),
            oh.make_tensor_value_info("v_in", TP.FLOAT, cache),
        ],
        [
            oh.make_tensor_value_info("cond_out", TP.BOOL, []),
            oh.make_tensor_value_info(P + "out", TP.FLOAT, [1, d]),
            oh.make_tensor_value_info(P + "k_cache_out", TP.FLOAT, cache),
            oh.make_tensor_value_info(P + "v_cache_out", TP.FLOAT, cache),
            oh.make_tensor_value_info("scan_out", TP.FLOAT, [1, d]),
        ],
    )
    main_nodes = (
        [
            oh.make_node("Shape", ["audio"], ["audio_shape"]),
            oh.make_node("Gather", ["audio_shape", "c_one"], ["num_frames"], axis=0),
        ]
        + pre_nodes
        + [
            oh.make_node(
                "Loop",
                ["num_frames", "c_true", "prev", "k_cache", "v_cache"],
                ["prev_out", "k_cache_out", "v_cache_out", "scan"],
                body=body,
                name="viseme_loop",
            ),
            oh.make_node("Transpose", ["scan"], ["visemes_tbd"], perm=[1, 0, 2]),
            oh.make_node("Reshape", ["visemes_tbd", "c_vis_shape"], ["visemes"]),
        ]
    )
    consts = [
        oh.make_tensor("c_one", TP.INT64, [], [1]),
        oh.make_tensor("c_true", TP.BOOL, [], [True]),
        oh.make_tensor("c_vis_shape", TP.INT64, [3], [1, -1, d]),
        oh.make_tensor("c_rows_shape", TP.INT64, [2], [-1, d]),
        oh.make_tensor("c_axes0", TP.INT64, [1], [0]),
        oh.make_tensor("c_zero", TP.INT64, [], [0]),
    ]
    graph = oh.make_graph(
        main_nodes,
        "viseme_loop",
        [
            oh.make_tensor_value_info("audio", TP.FLOAT, [1, "T", d]),
            oh.make_tensor_value_info("prev", TP.FLOAT, [1, d]),
            oh.make_tensor_value_info("k_cache", TP.FLOAT, [1, heads, "L", head_dim]),
            oh.make_tensor_value_info("v_cache", TP.FLOAT, [1, heads, "L", head_dim]),
            oh.make_tensor_value_info("start", TP.INT64, []),
        ],
        [
            oh.make_tensor_value_info("visemes", TP.FLOAT, [1, "T", d]),
            oh.make_tensor_value_info("prev_out", TP.FLOAT, [1, d]),
            oh.make_tensor_value_info("k_cache_out", TP.FLOAT, [1, heads, "L2", head_dim]),
            oh.make_tensor_value_info("v_cache_out", TP.FLOAT, [1, heads, "L2", head_dim]),
        ],
        initializer=list(g.initializer) + consts + pe_inits,
    )
    model = oh.make_model(graph, opset_imports=list(step.opset_import), producer_name="imitator-export")
    model.ir_version = step.ir_version
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))


def loop_feeds(feats: np.ndarray, heads: int, head_dim: int, d: int) -> dict:
    """Inputs for viseme_loop.onnx decoding `feats` (1,T,d) from the start token."""
    z = np.zeros((1, heads, 0, head_dim), np.float32)
    return {
        "audio": feats,
        "prev": np.zeros((1, d), np.float32),
        "k_cache": z,
        "v_cache": z.copy(),
        "start": np.array(0, np.int64),
    }
