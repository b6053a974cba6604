"""Animation -> binary glTF (GLB) with morph targets, written with pygltflib.

Layout: one mesh whose base POSITION is `anim.base` (template + basis bias), K POSITION morph
targets = `anim.basis` (K,V,3), target names in `mesh.extras.targetNames`, and one animation whose
channel drives the node's `weights` with LINEAR interpolation sampled at `anim.fps`
(input: times in seconds; output: frames x K scalars). three.js maps this onto
`morphTargetInfluences`, Blender imports the targets as shape keys.

With `targets="arkit"` the morph targets are the 52 ARKit blendshapes on the template (face/arkit.py),
named as ARKit names them, and the animation drives their solved weights: a user retargets by name.
The base mesh and every target carry NORMAL (vertex normals; for targets the normal deltas), so the mask
renders smooth. The frame rate is in `asset.extras.fps` and the animation's name.
"""

from __future__ import annotations

import json
import struct
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
import pygltflib as g

from .animation import Animation

_ALIGN = 4


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) or (N,V,3) -> area-weighted unit vertex normals (zero for vertices in no face)."""
    v = np.asarray(vertices, np.float64)
    single = v.ndim == 2
    v = v[None] if single else v
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    n = np.zeros_like(v)
    if f.size:
        fn = np.cross(v[:, f[:, 1]] - v[:, f[:, 0]], v[:, f[:, 2]] - v[:, f[:, 0]])  # (N,F,3), |.| = 2 area
        for k in range(3):
            # numpy's stubs type ufunc.at's index as an integer array only; numpy takes a tuple of them
            np.add.at(n, (slice(None), f[:, k]), fn)  # type: ignore[arg-type]
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    out = np.where(norm > 0, n / np.maximum(norm, 1e-30), 0.0).astype(np.float32)
    return out[0] if single else out


def _static_part(anim: Animation, name: str, target_names: list[str] | None = None) -> tuple[dict, bytes]:
    """The clip-independent part of the GLB (mesh, morph targets, material, scene), built with pygltflib:
    (glTF JSON as a dict, binary blob padded to 4 bytes)."""
    base = np.ascontiguousarray(anim.base, np.float32)
    basis = np.ascontiguousarray(anim.basis, np.float32)
    faces = np.asarray(anim.faces)
    V = base.shape[0]
    K = basis.shape[0]
    if basis.shape != (K, V, 3):
        raise ValueError(f"inconsistent shapes: base {base.shape}, basis {basis.shape}")

    blob = bytearray()
    views: list[g.BufferView] = []

    def add_view(arr: np.ndarray, target: int | None, stride: int | None = None) -> int:
        while len(blob) % _ALIGN:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        views.append(
            g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target, byteStride=stride)
        )
        blob.extend(data)
        return len(views) - 1

    accessors: list[g.Accessor] = []

    def add_accessor(**kw: Any) -> int:
        accessors.append(g.Accessor(**kw))
        return len(accessors) - 1

    idx: np.ndarray
    if V <= 65535:
        idx = faces.astype(np.uint16).reshape(-1)
        ctype = g.UNSIGNED_SHORT
    else:
        idx = faces.astype(np.uint32).reshape(-1)
        ctype = g.UNSIGNED_INT
    iv = add_view(idx, g.ELEMENT_ARRAY_BUFFER)
    ia = add_accessor(
        bufferView=iv,
        componentType=ctype,
        count=int(idx.size),
        type=g.SCALAR,
        min=[int(idx.min())] if idx.size else [0],
        max=[int(idx.max())] if idx.size else [0],
    )
    pv = add_view(base, g.ARRAY_BUFFER)
    pa = add_accessor(
        bufferView=pv,
        componentType=g.FLOAT,
        count=V,
        type=g.VEC3,
        min=[float(x) for x in base.min(axis=0)],
        max=[float(x) for x in base.max(axis=0)],
    )
    base_n = vertex_normals(base, faces)
    nv = add_view(base_n, g.ARRAY_BUFFER)
    na = add_accessor(bufferView=nv, componentType=g.FLOAT, count=V, type=g.VEC3)
    tv = add_view(basis, g.ARRAY_BUFFER, stride=12)  # shared by K accessors -> stride required
    tmin, tmax = basis.min(axis=1), basis.max(axis=1)  # (K,3)
    # each target's normal delta: the normals of base + target (at weight 1) minus the base's
    dn = np.ascontiguousarray(vertex_normals(base[None] + basis, faces) - base_n[None], np.float32) if K else basis
    dv = add_view(dn, g.ARRAY_BUFFER, stride=12)
    targets = []
    for k in range(K):
        a = add_accessor(
            bufferView=tv,
            byteOffset=k * V * 12,
            componentType=g.FLOAT,
            count=V,
            type=g.VEC3,
            min=[float(x) for x in tmin[k]],
            max=[float(x) for x in tmax[k]],
        )
        b = add_accessor(bufferView=dv, byteOffset=k * V * 12, componentType=g.FLOAT, count=V, type=g.VEC3)
        targets.append({"POSITION": a, "NORMAL": b})
    while len(blob) % _ALIGN:
        blob.append(0)

    names = list(target_names) if target_names is not None else [f"basis_{k:02d}" for k in range(K)]
    if len(names) != K:
        raise ValueError(f"{len(names)} target names for {K} morph targets")
    material = g.Material(
        name="skin",
        doubleSided=True,
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[0.8, 0.62, 0.55, 1.0], metallicFactor=0.0, roughnessFactor=0.7
        ),
    )
    prim = g.Primitive(
        attributes=g.Attributes(POSITION=pa, NORMAL=na), indices=ia, material=0, mode=g.TRIANGLES, targets=targets
    )
    mesh = g.Mesh(name=name, primitives=[prim], weights=[0.0] * K, extras={"targetNames": names})
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="imitator runtime"),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(name=name, mesh=0)],
        meshes=[mesh],
        materials=[material],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    return json.loads(gltf.gltf_to_json()), bytes(blob)


# (base, faces, name, target names, basis shape) -> static part; keyed by object identity, holding the arrays
# so ids stay valid. A living face's basis is a new array each clip (the speech basis plus the layer's channels):
# equal contents count as a hit (comparing is ~1 ms, rebuilding the static part ~45 ms).
_STATIC_CACHE: OrderedDict[tuple, tuple] = OrderedDict()
_STATIC_CACHE_SIZE = 16
_STATIC_LOCK = threading.Lock()


def _cached_static(anim: Animation, name: str, target_names: list[str] | None = None) -> tuple[dict, bytes]:
    basis = anim.basis
    key = (id(anim.base), id(anim.faces), name, tuple(target_names or ()), np.shape(basis))
    with _STATIC_LOCK:
        hit = _STATIC_CACHE.get(key)
    if (
        hit is not None
        and hit[0] is anim.base
        and hit[2] is anim.faces
        and (hit[1] is basis or np.array_equal(hit[1], basis))
    ):
        with _STATIC_LOCK:
            if key in _STATIC_CACHE:
                _STATIC_CACHE.move_to_end(key)
        return hit[3], hit[4]
    doc, blob = _static_part(anim, name, target_names)
    with _STATIC_LOCK:
        _STATIC_CACHE[key] = (anim.base, basis, anim.faces, doc, blob)
        while len(_STATIC_CACHE) > _STATIC_CACHE_SIZE:
            _STATIC_CACHE.popitem(last=False)
    return doc, blob


def head_pivot(template: np.ndarray) -> np.ndarray:
    """(3,) metres: the point the head pose turns about, roughly the top of the neck: the face's mid x, 30 % of
    its height up from the chin, 10 cm behind its most forward point (the mesh is a face mask, not a head)."""
    T = np.asarray(template, np.float64)
    lo, hi = T.min(axis=0), T.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, lo[1] + 0.3 * (hi[1] - lo[1]), hi[2] - 0.10])


def head_quaternions(head_pose: np.ndarray) -> np.ndarray:
    """(T,3) degrees [yaw, pitch, roll] -> (T,4) glTF quaternions [x, y, z, w] of R = Ry(yaw) Rx(pitch) Rz(roll)."""
    h = np.radians(np.asarray(head_pose, np.float64)) / 2
    T = h.shape[0]
    axes = np.eye(3)[[1, 0, 2]]  # yaw about y, pitch about x, roll about z

    def mul(a, b):  # Hamilton product of [x, y, z, w] arrays
        ax, ay, az, aw = a.T
        bx, by, bz, bw = b.T
        return np.stack(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ],
            axis=1,
        )

    q = np.tile([0.0, 0.0, 0.0, 1.0], (T, 1))
    for k in range(3):
        qk = np.concatenate([np.sin(h[:, k])[:, None] * axes[k][None], np.cos(h[:, k])[:, None]], axis=1)
        q = mul(q, qk)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def write_glb(
    anim: Animation,
    name: str = "imitator_face",
    targets: str = "basis",
    arkit: tuple[np.ndarray, np.ndarray] | None = None,
) -> bytes:
    """GLB bytes: the static mesh part (pygltflib, cached per base/basis/faces) plus this clip's
    `weights` animation (LINEAR, times in seconds). targets="arkit": `arkit` = (weights (T,52), targets
    (52,V,3)) from runtime.blendshapes.ArkitSolver, on the template as the base mesh.

    A living face (anim.layer): with basis targets, the layer's ARKit channels are appended to the basis and named
    by their ARKit names (the speech targets keep basis_NN). With a head pose, the same animation also drives the
    node's rotation (quaternions, LINEAR) and translation, turning the mesh about `head_pivot` (translation =
    pivot - R pivot): a rigid track beside the morph weights, which a user can drop."""
    names = None
    if anim.layer is not None and targets == "basis":
        added = list(anim.info.get("layer_channels", []))
        K = int(anim.basis.shape[0])
        names = [f"basis_{k:02d}" for k in range(K - len(added))] + added
    if targets == "arkit":
        from dataclasses import replace

        from imitator.face.arkit import ARKIT_NAMES

        if arkit is None:
            raise ValueError('targets="arkit" needs arkit=(weights, targets)')
        w, B = arkit
        anim = replace(anim, weights=np.asarray(w, np.float32), basis=B, base=anim.template)
        names = list(ARKIT_NAMES)
    elif targets != "basis":
        raise ValueError(f"targets must be 'basis' or 'arkit', not {targets!r}")
    doc, static_blob = _cached_static(anim, name, names)
    weights = np.ascontiguousarray(anim.weights, np.float32)
    K = len(doc["meshes"][0]["primitives"][0].get("targets", []))
    T = int(weights.shape[0])
    if T and weights.shape[1] != K:
        raise ValueError(f"weights {weights.shape} do not match {K} morph targets")
    doc = dict(doc)
    doc["bufferViews"] = list(doc["bufferViews"])
    doc["accessors"] = list(doc["accessors"])
    doc["extras"] = {"fps": int(anim.fps), "frames": T, "units": "metres"}
    doc["asset"] = {
        **doc.get("asset", {}),
        "extras": {"fps": int(anim.fps), "frames": T, "targets": targets},
    }
    parts = [static_blob]
    offset = len(static_blob)
    if T > 0 and K > 0:
        times = (np.arange(T, dtype=np.float64) / float(anim.fps)).astype(np.float32)
        tb, wb = times.tobytes(), weights.tobytes()
        nv = len(doc["bufferViews"])
        doc["bufferViews"] += [
            {"buffer": 0, "byteOffset": offset, "byteLength": len(tb)},
            {"buffer": 0, "byteOffset": offset + len(tb), "byteLength": len(wb)},
        ]
        na = len(doc["accessors"])
        doc["accessors"] += [
            {
                "bufferView": nv,
                "componentType": g.FLOAT,
                "count": T,
                "type": g.SCALAR,
                "min": [float(times[0])],
                "max": [float(times[-1])],
            },
            {"bufferView": nv + 1, "componentType": g.FLOAT, "count": T * K, "type": g.SCALAR},
        ]
        doc["animations"] = [
            {
                "name": f"speech@{int(anim.fps)}fps",
                "samplers": [{"input": na, "output": na + 1, "interpolation": "LINEAR"}],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ]
        parts += [tb, wb]
        offset += len(tb) + len(wb)
        if anim.head_pose is not None:
            from imitator.face.gestures import head_rotations

            q = np.ascontiguousarray(head_quaternions(anim.head_pose), np.float32)
            p = head_pivot(anim.template)
            tr = np.ascontiguousarray(p[None] - head_rotations(anim.head_pose) @ p, np.float32)
            qb, trb = q.tobytes(), tr.tobytes()
            nv = len(doc["bufferViews"])
            doc["bufferViews"] += [
                {"buffer": 0, "byteOffset": offset, "byteLength": len(qb)},
                {"buffer": 0, "byteOffset": offset + len(qb), "byteLength": len(trb)},
            ]
            nq = len(doc["accessors"])
            doc["accessors"] += [
                {"bufferView": nv, "componentType": g.FLOAT, "count": T, "type": g.VEC4},
                {"bufferView": nv + 1, "componentType": g.FLOAT, "count": T, "type": g.VEC3},
            ]
            doc["animations"][0]["samplers"] += [
                {"input": na, "output": nq, "interpolation": "LINEAR"},
                {"input": na, "output": nq + 1, "interpolation": "LINEAR"},
            ]
            doc["animations"][0]["channels"] += [
                {"sampler": 1, "target": {"node": 0, "path": "rotation"}},
                {"sampler": 2, "target": {"node": 0, "path": "translation"}},
            ]
            doc["extras"]["head_pivot"] = [round(float(x), 6) for x in p]
            parts += [qb, trb]
            offset += len(qb) + len(trb)
    blob = b"".join(parts)
    blob += b"\x00" * (-len(blob) % 4)
    doc["buffers"] = [{"byteLength": len(blob)}]
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join(
        [
            b"glTF",
            struct.pack("<II", 2, total),
            struct.pack("<I", len(js)),
            b"JSON",
            js,
            struct.pack("<I", len(blob)),
            b"BIN\x00",
            blob,
        ]
    )


def read_glb_animation(data: bytes) -> dict:
    """Parse a GLB written by `write_glb` back into numpy arrays (for tests and tools):
    {"base", "targets", "times", "weights", "faces", "target_names"}."""
    gltf = g.GLTF2.load_from_bytes(data)
    blob = gltf.binary_blob()

    def arr(i: int) -> np.ndarray:
        acc = gltf.accessors[i]
        bv = gltf.bufferViews[acc.bufferView]
        dt = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32}[acc.componentType]
        n = {g.SCALAR: 1, g.VEC3: 3}[acc.type]
        off = (bv.byteOffset or 0) + (acc.byteOffset or 0)
        return (
            np.frombuffer(blob, dtype=dt, count=acc.count * n, offset=off).reshape(acc.count, n)
            if n > 1
            else np.frombuffer(blob, dtype=dt, count=acc.count, offset=off)
        )

    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    base = arr(prim.attributes.POSITION)
    targets = (
        np.stack([arr(t["POSITION"]) for t in prim.targets])
        if prim.targets
        else np.zeros((0,) + base.shape, np.float32)
    )
    faces = arr(prim.indices).reshape(-1, 3).astype(np.int32)
    times = weights = None
    if gltf.animations:
        s = gltf.animations[0].samplers[0]
        times = arr(s.input)
        weights = arr(s.output).reshape(times.shape[0], -1)
    return {
        "base": base,
        "targets": targets,
        "times": times,
        "weights": weights,
        "faces": faces,
        "target_names": (mesh.extras or {}).get("targetNames"),
    }
