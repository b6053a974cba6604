"""The user's own character: their GLB, animated by our ARKit weights.

`inspect_character` checks an uploaded GLB (structure and limits, with pygltflib; no node, no Khronos validator at
request time: tests run that on what we write) and says which of its morph targets our weights drive, by name
(runtime/rig_names.py: ARKit names in any case and the rig tables). `animate_character` returns the same GLB,
every byte of the original kept, with one more animation: a `weights` channel on each node whose mesh has driven
targets (undriven targets stay at 0) and, when the rig has a head node and the animation a head pose, a
`rotation` channel on that node.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from . import rig_names
from .glb_io import BlobWriter, GlbError, unpack_glb

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

    from .animation import Animation
    from .blendshapes import ArkitSolver


class CharacterError(ValueError):
    """An upload we cannot use as a character (the service answers 422 with the message)."""


@dataclass(frozen=True)
class CharacterLimits:
    max_bytes: int = 32 << 20
    max_meshes: int = 64
    max_targets: int = 512  # morph targets per mesh
    max_vertices: int = 500_000  # POSITION elements over all primitives
    max_nodes: int = 10_000


@dataclass
class CharacterInfo:
    """What an upload offers: per animated node its mesh's target names; which targets we drive and how."""

    nodes: dict[int, list[str]] = field(default_factory=dict)  # node index -> its mesh's target names
    driven: dict[str, str] = field(default_factory=dict)  # target name -> "arkit" / "cc4" / "metahuman" / ...
    unmatched: list[str] = field(default_factory=list)  # target names nothing drives
    head_node: int | None = None
    head_name: str | None = None
    vertices: int = 0

    def summary(self) -> dict:
        return {
            "meshes": len(self.nodes),
            "targets": sorted({n for names in self.nodes.values() for n in names}),
            "driven": dict(sorted(self.driven.items())),
            "unmatched": sorted(set(self.unmatched)),
            "head_node": self.head_name,
            "vertices": self.vertices,
        }


_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_TYPE_COUNT = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _norm(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.rsplit(":", 1)[-1].rsplit("|", 1)[-1].lower())


def head_node_of(doc: dict) -> int | None:
    """The rig's head: VRM 1.0's / 0.x's humanoid `head` bone, else a node named as rigs name it (Head,
    mixamorig:Head, CC_Base_Head, J_Bip_C_Head, DEF-head ...: a name ending in "head", not a head-top end bone)."""
    ext = doc.get("extensions") or {}
    vrm1 = ((ext.get("VRMC_vrm") or {}).get("humanoid") or {}).get("humanBones") or {}
    if isinstance(vrm1.get("head"), dict) and isinstance(vrm1["head"].get("node"), int):
        return vrm1["head"]["node"]
    for b in ((ext.get("VRM") or {}).get("humanoid") or {}).get("humanBones") or []:
        if isinstance(b, dict) and b.get("bone") == "head" and isinstance(b.get("node"), int):
            return b["node"]
    for i, n in enumerate(doc.get("nodes") or []):
        name = _norm(str(n.get("name", "")))
        if name.endswith("head") and not any(s in name for s in ("top", "end", "nub")) and "mesh" not in n:
            return i
    return None


def _check_structure(doc: dict, blob: bytes, limits: CharacterLimits) -> None:
    buffers = doc.get("buffers") or []
    if len(buffers) != 1 or "uri" in buffers[0]:
        raise CharacterError("the GLB must hold its data in its own binary chunk (one buffer, no external uri)")
    if int(buffers[0].get("byteLength", -1)) > len(blob):
        raise CharacterError("the buffer's byteLength is larger than the GLB's binary chunk")
    for i, img in enumerate(doc.get("images") or []):
        if "uri" in img and not str(img["uri"]).startswith("data:"):
            raise CharacterError(f"images[{i}] points to an external file; embed textures in the GLB")
    views = doc.get("bufferViews") or []
    for i, v in enumerate(views):
        end = int(v.get("byteOffset", 0)) + int(v.get("byteLength", 0))
        if v.get("buffer") != 0 or end > len(blob) or int(v.get("byteOffset", 0)) < 0:
            raise CharacterError(f"bufferViews[{i}] lies outside the binary chunk")
    for i, a in enumerate(doc.get("accessors") or []):
        if "bufferView" not in a:
            continue
        v = views[a["bufferView"]] if 0 <= a["bufferView"] < len(views) else None
        size = _COMPONENT_BYTES.get(a.get("componentType"), 0) * _TYPE_COUNT.get(a.get("type"), 0)
        if v is None or size == 0:
            raise CharacterError(f"accessors[{i}] has no valid bufferView, component type or type")
        stride = int(v.get("byteStride") or size)
        count = int(a.get("count", 0))
        need = int(a.get("byteOffset", 0)) + (stride * (count - 1) + size if count else 0)
        if need > int(v.get("byteLength", 0)):
            raise CharacterError(f"accessors[{i}] runs past its bufferView")
    nodes = doc.get("nodes") or []
    if len(nodes) > limits.max_nodes:
        raise CharacterError(f"{len(nodes)} nodes; at most {limits.max_nodes} are accepted")
    meshes = doc.get("meshes") or []
    for i, n in enumerate(nodes):
        if "mesh" in n and not 0 <= n["mesh"] < len(meshes):
            raise CharacterError(f"nodes[{i}].mesh is not a mesh of the file")
        for c in n.get("children") or []:
            if not (isinstance(c, int) and 0 <= c < len(nodes)):
                raise CharacterError(f"nodes[{i}].children names a node the file does not have")


def _mesh_targets(doc: dict, mesh_index: int, limits: CharacterLimits) -> list[str]:
    mesh = doc["meshes"][mesh_index]
    counts = {len(p.get("targets") or []) for p in mesh.get("primitives") or []}
    if len(counts) > 1:
        raise CharacterError(f"meshes[{mesh_index}]: its primitives have different numbers of morph targets")
    k = counts.pop() if counts else 0
    if k > limits.max_targets:
        raise CharacterError(f"meshes[{mesh_index}] has {k} morph targets; at most {limits.max_targets} are accepted")
    if k == 0:
        return []
    names = (mesh.get("extras") or {}).get("targetNames")
    if not isinstance(names, list) or len(names) != k or not all(isinstance(n, str) for n in names):
        raise CharacterError(
            f"meshes[{mesh_index}]: its {k} morph targets have no names (mesh.extras.targetNames, as Blender "
            "and three.js write them)"
        )
    return names


def inspect_character(data: bytes, limits: CharacterLimits | None = None) -> CharacterInfo:
    """Check an upload and say what drives it. Raises CharacterError with the reason (-> 422)."""
    import pygltflib

    limits = limits or CharacterLimits()
    if len(data) > limits.max_bytes:
        raise CharacterError(f"the GLB has {len(data)} bytes; at most {limits.max_bytes} are accepted")
    try:
        doc, blob = unpack_glb(data)
        pygltflib.GLTF2.from_json(json.dumps(doc))  # the glTF schema's shapes, as pygltflib reads them
    except GlbError as e:
        raise CharacterError(str(e)) from None
    except Exception as e:  # pygltflib's dataclass parsing raises TypeError/KeyError/ValueError on bad shapes
        raise CharacterError(f"the glTF JSON does not parse as glTF 2.0 ({type(e).__name__}: {e})") from None
    if str((doc.get("asset") or {}).get("version")) != "2.0":
        raise CharacterError("asset.version must be 2.0")
    _check_structure(doc, blob, limits)
    meshes = doc.get("meshes") or []
    if len(meshes) > limits.max_meshes:
        raise CharacterError(f"{len(meshes)} meshes; at most {limits.max_meshes} are accepted")
    info = CharacterInfo()
    accessors = doc.get("accessors") or []
    for m in meshes:
        for p in m.get("primitives") or []:
            pos = (p.get("attributes") or {}).get("POSITION")
            if isinstance(pos, int) and 0 <= pos < len(accessors):
                info.vertices += int(accessors[pos].get("count", 0))
    if info.vertices > limits.max_vertices:
        raise CharacterError(f"{info.vertices} vertices; at most {limits.max_vertices} are accepted")
    target_names = {i: _mesh_targets(doc, i, limits) for i in range(len(meshes))}
    for i, n in enumerate(doc.get("nodes") or []):
        if "mesh" in n and target_names[n["mesh"]]:
            info.nodes[i] = target_names[n["mesh"]]
    plan = rig_names.plan(sorted({t for names in info.nodes.values() for t in names}))
    info.driven = {k: v for k, v in plan.rig.items() if k in plan.arkit}
    info.unmatched = list(plan.unmatched) + [k for k in plan.visemes]
    if not info.driven:
        raise CharacterError(
            "no morph target has an ARKit name (or a name of the rig tables: CC4, MetaHuman, VRoid, Ready Player "
            "Me): nothing for the animation to drive"
        )
    info.head_node = head_node_of(doc)
    if info.head_node is not None:
        info.head_name = str(doc["nodes"][info.head_node].get("name", f"node {info.head_node}"))
    return info


def _node_trs(node: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation, rotation xyzw, scale) of a node, its matrix decomposed when it has one."""
    from scipy.spatial.transform import Rotation

    if "matrix" in node:
        m = np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # glTF matrices are column-major
        t = m[:3, 3]
        s = np.linalg.norm(m[:3, :3], axis=0)
        r = Rotation.from_matrix(m[:3, :3] / np.where(s > 0, s, 1)).as_quat()
        return t, r, s
    return (
        np.asarray(node.get("translation", [0, 0, 0]), np.float64),
        np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64),
        np.asarray(node.get("scale", [1, 1, 1]), np.float64),
    )


def _parent_world_rotation(doc: dict, node_index: int) -> Rotation:
    from scipy.spatial.transform import Rotation

    nodes = doc.get("nodes") or []
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children") or []}
    r = Rotation.identity()
    i, seen = node_index, set()
    while i in parent and i not in seen:
        seen.add(i)
        i = parent[i]
        r = Rotation.from_quat(_node_trs(nodes[i])[1]) * r
    return r


def head_track(doc: dict, head_node: int, head_pose: np.ndarray) -> np.ndarray:
    """(T,4) xyzw local rotations of the head node: the pose's rotation (docs/gestures.md, in the model's
    axes: glTF's +Y up, the character facing +Z) applied about the head, on top of its rest rotation."""
    from scipy.spatial.transform import Rotation

    from imitator.face.gestures import head_rotations

    rest = Rotation.from_quat(_node_trs(doc["nodes"][head_node])[1])
    p = _parent_world_rotation(doc, head_node)
    r = Rotation.from_matrix(head_rotations(head_pose))
    q = (p.inv() * r * p * rest).as_quat()
    for t in range(1, len(q)):
        if np.dot(q[t], q[t - 1]) < 0:
            q[t] = -q[t]
    return q.astype(np.float32)


def animate_character(
    data: bytes,
    arkit: np.ndarray,
    fps: int,
    head_pose: np.ndarray | None = None,
    name: str = "imitator_speech",
    limits: CharacterLimits | None = None,
) -> bytes:
    """The character's GLB plus one animation (LINEAR, times in seconds) of our (T,52) ARKit weights on its
    morph targets by name, and the head pose on its head node when both exist."""
    from imitator.face.arkit import ARKIT_NAMES

    info = inspect_character(data, limits)
    arkit = np.asarray(arkit, np.float64)
    if arkit.ndim != 2 or arkit.shape[1] != len(ARKIT_NAMES) or arkit.shape[0] == 0:
        raise ValueError(f"ARKit weights must be (T>0, {len(ARKIT_NAMES)}), got {arkit.shape}")
    doc, blob = unpack_glb(data)
    doc["buffers"][0]["byteLength"] = len(blob)  # the chunk may be padded beyond it; we append after the chunk
    index = {n: i for i, n in enumerate(ARKIT_NAMES)}
    plan = rig_names.plan(sorted(info.driven))
    T = arkit.shape[0]
    w = BlobWriter(doc, blob)
    t_acc = w.accessor((np.arange(T) / float(fps)).astype(np.float32), "SCALAR", min_max=True)
    samplers: list[dict] = []
    channels: list[dict] = []
    for node, names in info.nodes.items():
        weights = np.zeros((T, len(names)), np.float32)
        for k, target in enumerate(names):
            src = plan.arkit.get(target)
            if src:
                weights[:, k] = np.clip(sum(wt * arkit[:, index[a]] for a, wt in src), 0.0, 1.0)
        samplers.append(
            {"input": t_acc, "output": w.accessor(weights.reshape(-1), "SCALAR"), "interpolation": "LINEAR"}
        )
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
    if head_pose is not None and info.head_node is not None:
        hp = np.asarray(head_pose, np.float64)
        if hp.shape != (T, 3):
            raise ValueError(f"head_pose must be ({T}, 3) degrees, got {hp.shape}")
        node = doc["nodes"][info.head_node]
        if "matrix" in node:  # an animated node must carry TRS, not a matrix (glTF 2.0, 5.25)
            t, r, s = _node_trs(node)
            del node["matrix"]
            node.update(translation=[float(x) for x in t], rotation=[float(x) for x in r], scale=[float(x) for x in s])
        q = head_track(doc, info.head_node, hp)
        samplers.append({"input": t_acc, "output": w.accessor(q, "VEC4"), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": info.head_node, "path": "rotation"}})
    doc.setdefault("animations", []).append(
        {"name": f"{name}@{int(fps)}fps", "samplers": samplers, "channels": channels}
    )
    extras = doc.setdefault("asset", {}).setdefault("extras", {})
    if isinstance(extras, dict):
        extras.update(imitator={"fps": int(fps), "frames": T, "animation": f"{name}@{int(fps)}fps"})
    return w.glb()


def render_character(data: bytes, anim: Animation, solver: ArkitSolver | None = None) -> bytes:
    """POST /v1/animations with a character: the animation's ARKit weights (runtime/living.arkit_weights: the
    speech solve plus the living face's layer) and head pose on the character's GLB."""
    from .blendshapes import ArkitSolver
    from .living import arkit_weights
    from .outputs import FormatUnavailable, arkit_available

    if not arkit_available(anim):
        raise FormatUnavailable(
            "a character is driven by ARKit weights, which need the 468-vertex MediaPipe face mesh; this model's "
            f"topology has {anim.vertices.shape[1]} vertices"
        )
    weights, _ = arkit_weights(anim, solver or ArkitSolver())
    return animate_character(data, weights, int(anim.fps), head_pose=anim.head_pose)
