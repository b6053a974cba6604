"""A minimal VRM 1.0 avatar for the VRMA consumer test: the 15 humanoid bones three-vrm requires (plus chest and
neck) in the VRM T-pose (facing +Z, the avatar's left at +X), and a small mesh under the head with one morph
target per expression, each expression (VRMC_vrm) bound to its own target at weight 1."""

from __future__ import annotations

import numpy as np

from imitator.runtime.glb_io import BlobWriter

EXPRESSIONS = (
    "aa", "ih", "ou", "ee", "oh", "blink", "blinkLeft", "blinkRight",
    "happy", "angry", "sad", "relaxed", "surprised",
)  # fmt: skip
# bone, parent, translation from the parent (metres)
BONES = (
    ("hips", None, (0, 0.9, 0)),
    ("spine", "hips", (0, 0.1, 0)),
    ("chest", "spine", (0, 0.15, 0)),
    ("neck", "chest", (0, 0.25, 0)),
    ("head", "neck", (0, 0.1, 0)),
    ("leftUpperLeg", "hips", (0.1, -0.05, 0)),
    ("leftLowerLeg", "leftUpperLeg", (0, -0.4, 0)),
    ("leftFoot", "leftLowerLeg", (0, -0.4, 0)),
    ("rightUpperLeg", "hips", (-0.1, -0.05, 0)),
    ("rightLowerLeg", "rightUpperLeg", (0, -0.4, 0)),
    ("rightFoot", "rightLowerLeg", (0, -0.4, 0)),
    ("leftUpperArm", "chest", (0.2, 0.2, 0)),
    ("leftLowerArm", "leftUpperArm", (0.25, 0, 0)),
    ("leftHand", "leftLowerArm", (0.25, 0, 0)),
    ("rightUpperArm", "chest", (-0.2, 0.2, 0)),
    ("rightLowerArm", "rightUpperArm", (-0.25, 0, 0)),
    ("rightHand", "rightLowerArm", (-0.25, 0, 0)),
)


def minimal_vrm() -> bytes:
    """GLB bytes of the avatar (a .vrm file)."""
    n = 4  # a 4 x 4 vertex grid facing +Z in front of the head
    xs = np.linspace(-0.08, 0.08, n)
    pos = np.array([[x, y, 0.1] for y in xs for x in xs], np.float32)
    faces = [(r * n + c, r * n + c + 1, (r + 1) * n + c) for r in range(n - 1) for c in range(n - 1)]
    faces += [(r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c) for r in range(n - 1) for c in range(n - 1)]
    idx = np.array(faces, np.uint16).reshape(-1)
    nodes: list[dict] = []
    index: dict[str, int] = {}
    for name, parent, tr in BONES:
        index[name] = len(nodes)
        nodes.append({"name": name, "translation": [float(v) for v in tr]})
        if parent is not None:
            nodes[index[parent]].setdefault("children", []).append(index[name])
    mesh_node = len(nodes)
    nodes.append({"name": "face", "mesh": 0})
    nodes[index["head"]].setdefault("children", []).append(mesh_node)
    doc: dict = {
        "asset": {"version": "2.0", "generator": "imitator tests"},
        "extensionsUsed": ["VRMC_vrm"],
        "scene": 0,
        "scenes": [{"nodes": [index["hips"]]}],
        "nodes": nodes,
    }
    w = BlobWriter(doc)
    pa = w.accessor(pos, "VEC3", min_max=True)
    while len(w.blob) % 4:
        w.blob.append(0)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(w.blob), "byteLength": idx.nbytes, "target": 34963})
    w.blob.extend(idx.tobytes())
    doc["accessors"].append(
        {"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5123, "count": int(idx.size), "type": "SCALAR"}
    )
    ia = len(doc["accessors"]) - 1
    targets = []
    for k in range(len(EXPRESSIONS)):
        d = np.zeros_like(pos)
        d[k % len(pos), 2] = 0.01  # each expression pushes its own vertex 1 cm forward
        targets.append({"POSITION": w.accessor(d, "VEC3", min_max=True)})
    doc["meshes"] = [
        {
            "primitives": [{"attributes": {"POSITION": pa}, "indices": ia, "targets": targets}],
            "weights": [0.0] * len(EXPRESSIONS),
            "extras": {"targetNames": list(EXPRESSIONS)},
        }
    ]
    doc["extensions"] = {
        "VRMC_vrm": {
            "specVersion": "1.0",
            "meta": {
                "name": "imitator test avatar",
                "version": "1",
                "authors": ["imitator tests"],
                "licenseUrl": "https://vrm.dev/licenses/1.0/",
                "avatarPermission": "onlyAuthor",
                "commercialUsage": "personalNonProfit",
            },
            "humanoid": {"humanBones": {name: {"node": i} for name, i in index.items()}},
            "expressions": {
                "preset": {
                    e: {"morphTargetBinds": [{"node": mesh_node, "index": k, "weight": 1.0}]}
                    for k, e in enumerate(EXPRESSIONS)
                }
            },
        }
    }
    return w.glb()
