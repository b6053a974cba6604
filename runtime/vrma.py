"""`format=vrma`: a VRM Animation (the VRMC_vrm_animation 1.0 glTF extension) for VRM characters.

A VRMA carries no mesh. It is a humanoid skeleton (hips .. head, in the VRM rest pose: T-pose, facing +Z, the
avatar's left at +X) and one node per expression; a player (three-vrm's VRMAnimationLoaderPlugin, UniVRM,
VSeeFace ...) reads an expression's weight from the x of its node's translation track and retargets the bone
rotations onto the loaded avatar. We write:

- the five mouth presets (aa ih ou ee oh), blink / blinkLeft / blinkRight from the ARKit weights and the visemes,
- the emotion presets (happy angry sad surprised) from the emotion layer's intensities, and our emotions that
  VRM has no preset for (fear, disgust) as custom expressions of the same name,
- the head's rotation on the `head` bone, when the animation has a head pose.

`VRM_MAPPING` below is the one table of where each expression comes from (docs/vrm.md shows it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from imitator.face.arkit import ARKIT_NAMES

from .blendshapes import OCULUS_VISEMES
from .glb_io import BlobWriter

if TYPE_CHECKING:
    from .animation import Animation
    from .text_alignment import TextAlignment

_I = {n: i for i, n in enumerate(ARKIT_NAMES)}
_V = {n: i for i, n in enumerate(OCULUS_VISEMES)}

# The inner-lip gap at which a mouth preset reaches 1: a VRM's `aa` is a fully open mouth, and our open vowels
# open the lips 10-14 mm (docs/vrm.md).
GAP_FULL_MM = 12.0
# Without the mesh's lip gap: jawOpen - mouthClose at which a mouth preset reaches 1 (the weaker signal: our
# solve seals closures with mouthPress as much as with mouthClose; docs/vrm.md).
APERTURE_FULL = 0.6
# VRM mouth preset -> the Oculus viseme whose share of the vowel visemes shapes the aperture
MOUTH_VISEMES = {"aa": "aa", "ih": "ih", "ou": "ou", "ee": "E", "oh": "oh"}
# VRM emotion preset -> our emotion (face/emotion.py); `relaxed` has no source in our vocabulary
EMOTION_PRESETS = {"happy": "joy", "angry": "anger", "sad": "sadness", "surprised": "surprise"}
# our emotions without a VRM preset, written as custom expressions of the same name
EMOTION_CUSTOM = ("fear", "disgust")

# expression -> where its weight comes from (the one documented table; docs/vrm.md)
VRM_MAPPING: dict[str, str] = {
    "aa": f"aperture x share(viseme aa); aperture = clip(inner-lip gap / {GAP_FULL_MM:g} mm, 0, 1) "
    f"(without a mesh: clip((jawOpen - mouthClose) / {APERTURE_FULL}, 0, 1))",
    "ih": "aperture x share(viseme ih)",
    "ou": "aperture x share(viseme ou)",
    "ee": "aperture x share(viseme E)",
    "oh": "aperture x share(viseme oh)",
    "blink": "min(eyeBlinkLeft, eyeBlinkRight)",
    "blinkLeft": "eyeBlinkLeft - blink",
    "blinkRight": "eyeBlinkRight - blink",
    "happy": "intensity of emotion joy",
    "angry": "intensity of emotion anger",
    "sad": "intensity of emotion sadness",
    "surprised": "intensity of emotion surprise",
    "relaxed": "not written: no calm/content emotion in our vocabulary",
    "fear (custom)": "intensity of emotion fear",
    "disgust (custom)": "intensity of emotion disgust",
    "head bone": "rotation Ry(yaw) Rx(pitch) Rz(roll) of the head pose (docs/gestures.md), as a quaternion",
}

# the humanoid chain a VRMA needs for a head track: name, parent, rest translation (metres, VRM T-pose)
_BONES = (
    ("hips", None, (0.0, 1.0, 0.0)),
    ("spine", "hips", (0.0, 0.1, 0.0)),
    ("chest", "spine", (0.0, 0.15, 0.0)),
    ("neck", "chest", (0.0, 0.25, 0.0)),
    ("head", "neck", (0.0, 0.1, 0.0)),
)


def mouth_presets(
    arkit: np.ndarray, visemes: np.ndarray | None, lip_gap_mm: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """(T,52) ARKit weights + (T,15) Oculus visemes (or None: the aperture goes to `aa` alone) + the mesh's
    (T,) inner-lip gap in mm (or None: the aperture comes from the ARKit weights) -> the five mouth presets,
    each (T,), summing to the aperture."""
    a = np.asarray(arkit, np.float64)
    if lip_gap_mm is not None:
        gap = np.asarray(lip_gap_mm, np.float64).reshape(-1)
        if gap.shape[0] != a.shape[0]:
            raise ValueError(f"lip_gap_mm has {gap.shape[0]} frames, the ARKit weights {a.shape[0]}")
        aperture = np.clip(gap / GAP_FULL_MM, 0.0, 1.0)
    else:
        aperture = np.clip((a[:, _I["jawOpen"]] - a[:, _I["mouthClose"]]) / APERTURE_FULL, 0.0, 1.0)
    if visemes is None:
        return {p: aperture if p == "aa" else np.zeros_like(aperture) for p in MOUTH_VISEMES}
    v = np.asarray(visemes, np.float64)
    if v.shape != (a.shape[0], len(OCULUS_VISEMES)):
        raise ValueError(f"visemes {v.shape} do not match {a.shape[0]} frames x {len(OCULUS_VISEMES)}")
    vowels = np.stack([v[:, _V[MOUTH_VISEMES[p]]] for p in MOUTH_VISEMES], 1)
    total = vowels.sum(1, keepdims=True)
    # no vowel probability at all (a consonant held with the mouth open): the open mouth is an `aa`
    share = np.where(total > 1e-6, vowels / np.maximum(total, 1e-12), np.eye(len(MOUTH_VISEMES))[0])
    return {p: aperture * share[:, k] for k, p in enumerate(MOUTH_VISEMES)}


def blink_presets(arkit: np.ndarray) -> dict[str, np.ndarray]:
    a = np.asarray(arkit, np.float64)
    left, right = a[:, _I["eyeBlinkLeft"]], a[:, _I["eyeBlinkRight"]]
    both = np.minimum(left, right)
    return {"blink": both, "blinkLeft": left - both, "blinkRight": right - both}


def emotion_intensities(spec: object, num_frames: int, fps: int) -> dict[str, np.ndarray]:
    """Each emotion's (T,) intensity under `spec` (a request's emotion value or parsed keys), blended between
    keyframes exactly as face.emotion.emotion_weights blends their ARKit vectors."""
    from imitator.face.emotion import BLEND_S, EMOTIONS, EmotionKey, parse_emotion

    keys = spec if isinstance(spec, list) and all(isinstance(k, EmotionKey) for k in spec) else parse_emotion(spec)
    names = [e for e in EMOTIONS if e != "neutral"]
    out = np.zeros((num_frames, len(names)))
    if keys and num_frames:
        vecs = [np.array([dict(k.mix).get(n, 0.0) for n in names]) for k in keys]
        t = (np.arange(num_frames) + 0.5) / fps
        out[:] = vecs[0]
        for k in range(1, len(keys)):
            t1 = keys[k].t
            t0 = max(keys[k - 1].t, t1 - BLEND_S)
            x = np.clip((t - t0) / max(t1 - t0, 1e-9), 0, 1)
            s = (x * x * (3 - 2 * x))[:, None]
            out = out * (1 - s) + vecs[k][None] * s
    return {n: np.clip(out[:, i], 0, 1) for i, n in enumerate(names)}


def head_quaternions(head_pose: np.ndarray) -> np.ndarray:
    """(T,3) degrees [yaw, pitch, roll] -> (T,4) unit quaternions (x, y, z, w), kept in one hemisphere frame
    to frame so LINEAR interpolation takes the short way."""
    from scipy.spatial.transform import Rotation

    from imitator.face.gestures import head_rotations

    q = Rotation.from_matrix(head_rotations(head_pose)).as_quat()
    for t in range(1, len(q)):
        if np.dot(q[t], q[t - 1]) < 0:
            q[t] = -q[t]
    return q.astype(np.float32)


def expression_tracks(
    arkit: np.ndarray,
    fps: int,
    visemes: np.ndarray | None = None,
    emotion: object = None,
    lip_gap_mm: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(preset tracks, custom tracks): expression name -> (T,) weight in [0, 1]."""
    arkit = np.asarray(arkit, np.float32)
    if arkit.ndim != 2 or arkit.shape[1] != len(ARKIT_NAMES):
        raise ValueError(f"ARKit weights must be (T, {len(ARKIT_NAMES)}), got {arkit.shape}")
    preset = {**mouth_presets(arkit, visemes, lip_gap_mm), **blink_presets(arkit)}
    custom: dict[str, np.ndarray] = {}
    if emotion is not None:
        inten = emotion_intensities(emotion, arkit.shape[0], fps)
        preset.update({p: inten[e] for p, e in EMOTION_PRESETS.items()})
        custom.update({e: inten[e] for e in EMOTION_CUSTOM})
    return preset, custom


def write_vrma(
    arkit: np.ndarray,
    fps: int,
    visemes: np.ndarray | None = None,
    head_pose: np.ndarray | None = None,
    emotion: object = None,
    lip_gap_mm: np.ndarray | None = None,
    name: str = "imitator_speech",
) -> bytes:
    """A VRMA (GLB bytes). `arkit` (T,52) in ARKIT_NAMES order; `visemes` (T,15) OCULUS_VISEMES; `head_pose`
    (T,3) degrees [yaw, pitch, roll] or None (no head track); `emotion` a request's emotion value (or parsed
    keys) or None (no emotion tracks); `lip_gap_mm` (T,) the mesh's inner-lip gap (the mouth's aperture)."""
    preset, custom = expression_tracks(arkit, fps, visemes, emotion, lip_gap_mm)
    T = int(np.asarray(arkit).shape[0])
    if T == 0:
        raise ValueError("an animation of 0 frames has no VRMA")
    nodes: list[dict] = []
    bone_node: dict[str, int] = {}
    for bone, parent, tr in _BONES:
        bone_node[bone] = len(nodes)
        nodes.append({"name": bone, "translation": list(tr)})
        if parent is not None:
            nodes[bone_node[parent]].setdefault("children", []).append(bone_node[bone])
    expr_node: dict[str, int] = {}
    for e in [*preset, *custom]:
        expr_node[e] = len(nodes)
        nodes.append({"name": f"Expression_{e}"})
    doc: dict = {
        "asset": {"version": "2.0", "generator": "imitator runtime", "extras": {"fps": int(fps), "frames": T}},
        "extensionsUsed": ["VRMC_vrm_animation"],
        "scene": 0,
        "scenes": [{"nodes": [bone_node["hips"], *expr_node.values()]}],
        "nodes": nodes,
        "extensions": {
            "VRMC_vrm_animation": {
                "specVersion": "1.0",
                "humanoid": {"humanBones": {b: {"node": i} for b, i in bone_node.items()}},
                "expressions": {
                    "preset": {e: {"node": expr_node[e]} for e in preset},
                    **({"custom": {e: {"node": expr_node[e]} for e in custom}} if custom else {}),
                },
            }
        },
    }
    w = BlobWriter(doc)
    times = np.arange(T, dtype=np.float64) / float(fps)
    t_acc = w.accessor(times.astype(np.float32), "SCALAR", min_max=True)
    samplers: list[dict] = []
    channels: list[dict] = []

    def channel(node: int, path: str, values: np.ndarray, gltf_type: str) -> None:
        samplers.append({"input": t_acc, "output": w.accessor(values, gltf_type), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for e, track in [*preset.items(), *custom.items()]:
        xyz = np.zeros((T, 3), np.float32)
        xyz[:, 0] = np.clip(track, 0.0, 1.0)
        channel(expr_node[e], "translation", xyz, "VEC3")
    if head_pose is not None:
        hp = np.asarray(head_pose, np.float64)
        if hp.shape != (T, 3):
            raise ValueError(f"head_pose must be ({T}, 3) degrees, got {hp.shape}")
        channel(bone_node["head"], "rotation", head_quaternions(hp), "VEC4")
    doc["animations"] = [{"name": f"{name}@{int(fps)}fps", "samplers": samplers, "channels": channels}]
    return w.glb()


def read_vrma(data: bytes) -> dict:
    """A VRMA written by write_vrma -> {"times", "expressions": {name: (T,)}, "head": (T,4) or None} (tests, tools)."""
    from .glb_io import unpack_glb

    doc, blob = unpack_glb(data)
    ext = doc["extensions"]["VRMC_vrm_animation"]
    node_expr = {v["node"]: k for kind in ("preset", "custom") for k, v in ext["expressions"].get(kind, {}).items()}
    head = ext["humanoid"]["humanBones"].get("head", {}).get("node")

    def arr(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        bv = doc["bufferViews"][acc["bufferView"]]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
        a = np.frombuffer(blob, np.float32, acc["count"] * n, bv.get("byteOffset", 0) + acc.get("byteOffset", 0))
        return a.reshape(acc["count"], n) if n > 1 else a

    anim = doc["animations"][0]
    out: dict = {"times": None, "expressions": {}, "head": None}
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        out["times"] = arr(s["input"])
        node = ch["target"]["node"]
        if node in node_expr:
            out["expressions"][node_expr[node]] = arr(s["output"])[:, 0]
        elif node == head:
            out["head"] = arr(s["output"])
    return out


def vrma_for_animation(anim: Animation, arkit: np.ndarray | None, alignment: TextAlignment | None = None) -> bytes:
    """`render("vrma", ...)`: the VRMA of an Animation. `arkit` (T,52) solved weights (None on a topology
    without ARKit targets: no blinks, the mouth from the lip gap and visemes alone); the visemes from the
    transcript's phones or the audio model's (none: the aperture goes to `aa`); the head pose and the emotion
    when the animation carries them (`anim.head_pose`, `anim.emotion` or `anim.info["emotion"]`)."""
    from imitator.face.topology import lip_distance

    from .formats import visemes_document

    used = alignment if alignment is not None and alignment.used else None  # the transcript's, when it was used
    try:
        doc = visemes_document(
            anim, used.phones if used is not None else None, used.phone_times if used is not None else None
        )
        visemes = np.asarray(doc["frames"], np.float32)
    except ValueError:
        visemes = None
    if arkit is None:
        arkit = np.zeros((anim.num_frames, len(ARKIT_NAMES)), np.float32)
    gap_mm = lip_distance(np.asarray(anim.vertices), anim.inner_lip_pair) * 1000.0
    emotion = getattr(anim, "emotion", None)
    if emotion is None:
        emotion = (anim.info or {}).get("emotion")
    return write_vrma(
        arkit, int(anim.fps), visemes, head_pose=getattr(anim, "head_pose", None), emotion=emotion, lip_gap_mm=gap_mm
    )
