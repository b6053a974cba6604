"""Smaller GLBs: KHR_mesh_quantization of our mesh (`compress=true`, `imitator animate --compress`).

Positions and morph-target displacements become 16-bit normalized integers, normals and their target deltas
8-bit normalized integers; the dequantization is a scale and an offset on a child node that now holds the mesh
(the original node keeps its name and its head rotation/translation channels, the weights channel follows the
mesh). Pure numpy, so the service needs nothing at request time. three.js and Blender 4.2's importer read
KHR_mesh_quantization natively; EXT_meshopt_compression (gltfpack) is smaller still but Blender cannot import it
(docs/integrations.md, benchmarks/formats.py).
"""

from __future__ import annotations

import numpy as np

from .glb_io import pack_glb, unpack_glb

_DT = {5126: np.float32}
_N = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
EXTENSION = "KHR_mesh_quantization"


def _read(doc: dict, blob: bytes, i: int) -> np.ndarray:
    acc = doc["accessors"][i]
    bv = doc["bufferViews"][acc["bufferView"]]
    n = _N[acc["type"]]
    stride = bv.get("byteStride") or 4 * n
    off = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
    if acc["componentType"] != 5126:
        raise ValueError(f"accessor {i} is already quantized")
    if stride == 4 * n:
        return np.frombuffer(blob, np.float32, acc["count"] * n, off).reshape(acc["count"], n)
    raw = np.frombuffer(blob, np.uint8, stride * (acc["count"] - 1) + 4 * n, off)
    return np.stack([raw[k * stride : k * stride + 4 * n].view(np.float32) for k in range(acc["count"])])


def _quantize(x: np.ndarray, bits: int) -> np.ndarray:
    top = (1 << (bits - 1)) - 1
    return np.round(np.clip(x, -1.0, 1.0) * top).astype(np.int16 if bits == 16 else np.int8)


def quantize_glb(data: bytes) -> bytes:
    """A GLB written by runtime.gltf.write_glb -> the same scene and animation with KHR_mesh_quantization."""
    doc, blob = unpack_glb(data)
    out = bytearray(blob)
    mesh_node = next(i for i, n in enumerate(doc["nodes"]) if "mesh" in n)
    prim = doc["meshes"][doc["nodes"][mesh_node]["mesh"]]["primitives"][0]
    pos = _read(doc, blob, prim["attributes"]["POSITION"]).astype(np.float64)
    targets = prim.get("targets") or []
    disp = [_read(doc, blob, t["POSITION"]).astype(np.float64) for t in targets]
    lo, hi = pos.min(0), pos.max(0)
    center = (lo + hi) / 2
    # one scale for the base and the displacements (the node's scale applies to the morphed position)
    scale = np.maximum.reduce([(hi - lo) / 2] + [np.abs(d).max(0) for d in disp] + [np.full(3, 1e-9)])

    def add(arr: np.ndarray, component: int, gltf_type: str, stride: int, **extra: object) -> int:
        while len(out) % 4:
            out.append(0)
        n = arr.shape[1]
        padded = np.zeros((arr.shape[0], stride // arr.itemsize), arr.dtype)
        padded[:, :n] = arr
        raw = padded.tobytes()
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(out), "byteLength": len(raw), "byteStride": stride})
        out.extend(raw)
        doc["accessors"].append(
            {
                "bufferView": len(doc["bufferViews"]) - 1,
                "componentType": component,
                "normalized": True,
                "count": int(arr.shape[0]),
                "type": gltf_type,
                **extra,
            }
        )
        return len(doc["accessors"]) - 1

    def minmax(q: np.ndarray) -> dict:
        return {"min": [int(v) for v in q.min(0)], "max": [int(v) for v in q.max(0)]}

    qp = _quantize((pos - center) / scale, 16)
    prim["attributes"]["POSITION"] = add(qp, 5122, "VEC3", 8, **minmax(qp))
    if "NORMAL" in prim["attributes"]:
        qn = _quantize(_read(doc, blob, prim["attributes"]["NORMAL"]), 8)
        prim["attributes"]["NORMAL"] = add(qn, 5120, "VEC3", 4)
    for t, d in zip(targets, disp, strict=True):
        qd = _quantize(d / scale, 16)
        t["POSITION"] = add(qd, 5122, "VEC3", 8, **minmax(qd))
        if "NORMAL" in t:
            t["NORMAL"] = add(_quantize(_read(doc, blob, t["NORMAL"]), 8), 5120, "VEC3", 4)
    # the mesh moves to a child carrying the dequantization; the weights channel follows it
    child = len(doc["nodes"])
    parent = doc["nodes"][mesh_node]
    doc["nodes"].append(
        {
            "name": f"{parent.get('name', 'mesh')}_mesh",
            "mesh": parent.pop("mesh"),
            "translation": [float(v) for v in center],
            "scale": [float(v) for v in scale],
        }
    )
    parent.setdefault("children", []).append(child)
    for anim in doc.get("animations") or []:
        for ch in anim["channels"]:
            if ch["target"].get("node") == mesh_node and ch["target"]["path"] == "weights":
                ch["target"]["node"] = child
    _drop_unused(doc)
    doc["extensionsUsed"] = sorted(set(doc.get("extensionsUsed", [])) | {EXTENSION})
    doc["extensionsRequired"] = sorted(set(doc.get("extensionsRequired", [])) | {EXTENSION})
    doc, packed = _compact(doc, bytes(out))
    return pack_glb(doc, packed)


def _drop_unused(doc: dict) -> None:
    """Forget the float accessors the quantized ones replaced (renumbering the rest)."""
    used: set[int] = set()
    for m in doc["meshes"]:
        for p in m["primitives"]:
            used.update(p["attributes"].values())
            if "indices" in p:
                used.add(p["indices"])
            for t in p.get("targets") or []:
                used.update(t.values())
    for a in doc.get("animations") or []:
        for s in a["samplers"]:
            used.update((s["input"], s["output"]))
    keep = sorted(used)
    remap = {old: new for new, old in enumerate(keep)}
    doc["accessors"] = [doc["accessors"][i] for i in keep]
    for m in doc["meshes"]:
        for p in m["primitives"]:
            p["attributes"] = {k: remap[v] for k, v in p["attributes"].items()}
            if "indices" in p:
                p["indices"] = remap[p["indices"]]
            p["targets"] = [{k: remap[v] for k, v in t.items()} for t in p.get("targets") or []]
    for a in doc.get("animations") or []:
        for s in a["samplers"]:
            s["input"], s["output"] = remap[s["input"]], remap[s["output"]]


def _compact(doc: dict, blob: bytes) -> tuple[dict, bytes]:
    """Keep only the buffer views the accessors use, packed one after another."""
    used = sorted({a["bufferView"] for a in doc["accessors"] if "bufferView" in a})
    out = bytearray()
    views: list[dict] = []
    remap: dict[int, int] = {}
    for old in used:
        v = dict(doc["bufferViews"][old])
        while len(out) % 4:
            out.append(0)
        start = v.get("byteOffset", 0)
        chunk = blob[start : start + v["byteLength"]]
        v["byteOffset"] = len(out)
        out.extend(chunk)
        remap[old] = len(views)
        views.append(v)
    for a in doc["accessors"]:
        if "bufferView" in a:
            a["bufferView"] = remap[a["bufferView"]]
    doc["bufferViews"] = views
    return doc, bytes(out)


def dequantized_positions(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(base (V,3), targets (K,V,3)) in metres of a quantized GLB, as a player decodes them (tests, benchmark)."""
    doc, blob = unpack_glb(data)
    node = next(n for n in doc["nodes"] if "mesh" in n)
    scale, offset = np.asarray(node.get("scale", [1, 1, 1])), np.asarray(node.get("translation", [0, 0, 0]))
    prim = doc["meshes"][node["mesh"]]["primitives"][0]

    def q(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        bv = doc["bufferViews"][acc["bufferView"]]
        raw = np.frombuffer(blob, np.int16, acc["count"] * 4, bv["byteOffset"]).reshape(acc["count"], 4)[:, :3]
        return np.maximum(raw / 32767.0, -1.0)

    base = q(prim["attributes"]["POSITION"]) * scale + offset
    targets = np.stack([q(t["POSITION"]) * scale for t in prim.get("targets") or []])
    return base, targets
