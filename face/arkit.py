"""ARKit's 52 blendshapes on our face mesh, built from the articulatory rig (face/rig.py) and a template.

Practitioners drive characters through named blendshapes (ARKit 52: Unreal Live Link and MetaHuman,
Unity, Ready Player Me, VRM). Each name here is one target mesh (a displacement from the template, in
metres) that the mesh can show, made from the rig's fields at a named strength, so a user can
retarget our motion onto their own character by name:

| ARKit name | how the target is made (rig controls / fields; "L/R half" = the subject's left/right half) |
|---|---|
| jawOpen | jaw rotation 1.0 (0.22 rad about the TMJ axis) |
| jawForward | the jaw-driven region moved 4 mm forward |
| jawLeft / jawRight | the jaw-driven region moved 4 mm to the subject's left / right |
| mouthClose | the lips closed while the jaw is half open, minus the half-open jaw (ARKit's mouthClose is relative to jawOpen) |
| mouthFunnel | funnel 1 |
| mouthPucker | round_l + round_r 1 |
| mouthLeft / mouthRight | the lips and mouth region shifted 4 mm to the subject's left / right |
| mouthSmileLeft / Right | smile_l / smile_r 1 |
| mouthFrownLeft / Right | the smile field's corner part with its lift reversed (corners down), L / R half |
| mouthDimpleLeft / Right | corner_pull's corner field pulled back instead of up, L / R |
| mouthStretchLeft / Right | spread_l / spread_r 1 |
| mouthRollLower | lower_tuck 1 |
| mouthRollUpper | the upper lip rolled in: lower_tuck's field mirrored onto the upper lip |
| mouthShrugLower | the lower lip raised: lower_depress reversed |
| mouthShrugUpper | upper_raise 0.6 with the lip pushed 1 mm forward |
| mouthPressLeft / Right | mouthClose's closure, L / R half, pressed 0.3 mm further |
| mouthLowerDownLeft / Right | lower_depress, L / R half |
| mouthUpperUpLeft / Right | upper_raise, L / R half |
| cheekPuff | the cheek region 3 mm outwards and 1 mm forward |
| cheekSquintLeft / Right | the smile field's cheek lift alone, L / R |

The eye, brow, nose and tongue names are present and stay zero: the model never moves them.
"""
from __future__ import annotations

import numpy as np

from imitator.face import mediapipe_mesh as mm

# Apple's order (ARFaceAnchor.BlendShapeLocation, as ARKit exporters list it).
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft", "mouthPressRight",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight", "browDownLeft",
    "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)
# Live Link Face's CSV order (PascalCase; its jaw and mouth left/right pairs come right before left).
LIVE_LINK_NAMES: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)
LIVE_LINK_EXTRA = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
                   "RightEyePitch", "RightEyeRoll")
MOVED = ("jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft",
         "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft",
         "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight", "mouthRollLower", "mouthRollUpper",
         "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft",
         "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight", "cheekPuff", "cheekSquintLeft",
         "cheekSquintRight")
MM = 1e-3


def pascal(name: str) -> str:
    return name[0].upper() + name[1:]


def build_arkit_basis(template: np.ndarray) -> np.ndarray:
    """(52, V, 3) float32 target displacements on `template` (MediaPipe topology), zeros for the names the
    model never moves. See the module docstring for how each target is made."""
    from imitator.face.rig import CONTROLS, Rig
    T = np.asarray(template, np.float64)
    rig = Rig(T)
    g, f = rig.geo, rig.fields
    zero = np.zeros(len(CONTROLS))

    def deform(**controls) -> np.ndarray:
        c = zero.copy()
        for k, v in controls.items():
            c[CONTROLS.index(k)] = v
        return rig.deform(c[None])[0].astype(np.float64) - T

    left, right = g.left[:, None], 1.0 - g.left[:, None]
    near = np.exp(-((np.hypot((T[:, 0] - g.centre[0]) / 1.4, T[:, 1] - g.centre[1])) / (26 * MM)) ** 2)[:, None]
    mouth = np.maximum(g.lip[:, None], near)
    upper_lip = (g.lip * (1.0 - g.lower))[:, None]
    cheek = g.cheek[:, None]
    smile_corner = f["smile_l"] + f["smile_r"]
    cheek_lift = np.zeros_like(T)
    cheek_lift[:, 1], cheek_lift[:, 2] = 2.5 * MM * g.cheek, 1.0 * MM * g.cheek
    corner = smile_corner - cheek_lift
    def dimple(pull: np.ndarray) -> np.ndarray:
        """corner_pull's corner field, pulled back (-z) instead of up."""
        d = pull.copy()
        d[:, 1] = 0.0
        d[:, 2] = -0.6 * np.abs(pull[:, 0])
        return d

    half_open = deform(jaw=0.5)
    close = deform(jaw=0.5, close=1.0) - half_open
    squeeze = np.zeros_like(T)            # the neutral face is already closed: pressing squeezes the lips further
    squeeze[:, 1] = 0.3 * MM * g.lip * (1.0 - 2.0 * g.lower)
    targets = {
        "jawOpen": deform(jaw=1.0),
        "jawForward": np.c_[np.zeros(len(T)), np.zeros(len(T)), 4 * MM * g.lower],
        "jawLeft": np.c_[4 * MM * g.lower, np.zeros(len(T)), np.zeros(len(T))],
        "jawRight": np.c_[-4 * MM * g.lower, np.zeros(len(T)), np.zeros(len(T))],
        "mouthClose": close,
        "mouthFunnel": deform(funnel=1.0),
        "mouthPucker": deform(round_l=1.0, round_r=1.0),
        "mouthLeft": np.c_[4 * MM * mouth[:, 0], np.zeros(len(T)), np.zeros(len(T))],
        "mouthRight": np.c_[-4 * MM * mouth[:, 0], np.zeros(len(T)), np.zeros(len(T))],
        "mouthSmileLeft": f["smile_l"], "mouthSmileRight": f["smile_r"],
        "mouthFrownLeft": corner * [1, -1, 1] * left, "mouthFrownRight": corner * [1, -1, 1] * right,
        "mouthDimpleLeft": dimple(f["corner_pull_l"]), "mouthDimpleRight": dimple(f["corner_pull_r"]),
        "mouthStretchLeft": f["spread_l"], "mouthStretchRight": f["spread_r"],
        "mouthRollLower": f["lower_tuck"],
        "mouthRollUpper": np.c_[np.zeros(len(T)), -4.0 * MM * upper_lip[:, 0], -4.5 * MM * upper_lip[:, 0]]
        * np.exp(-((T[:, 0] - g.centre[0]) / (22 * MM)) ** 2)[:, None],
        "mouthShrugLower": -f["lower_depress"],
        "mouthShrugUpper": 0.6 * f["upper_raise"] + np.c_[np.zeros(len(T)), np.zeros(len(T)), 1.0 * MM * upper_lip[:, 0]],
        "mouthPressLeft": (close + squeeze) * left, "mouthPressRight": (close + squeeze) * right,
        "mouthLowerDownLeft": f["lower_depress"] * left, "mouthLowerDownRight": f["lower_depress"] * right,
        "mouthUpperUpLeft": f["upper_raise"] * left, "mouthUpperUpRight": f["upper_raise"] * right,
        "cheekPuff": np.c_[3 * MM * np.sign(T[:, 0] - g.centre[0]) * cheek[:, 0], np.zeros(len(T)), 1 * MM * cheek[:, 0]],
        "cheekSquintLeft": cheek_lift * left, "cheekSquintRight": cheek_lift * right,
    }
    assert set(targets) == set(MOVED)
    out = np.zeros((len(ARKIT_NAMES), len(T), 3), np.float32)
    for i, name in enumerate(ARKIT_NAMES):
        if name in targets:
            out[i] = targets[name]
    return out


def fit_region(num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices the weights are solved on (lips, jaw and cheeks: where the model moves the face) and their
    weights: the inner-lip midpoints count ten times, so closures survive the projection."""
    idx = np.arange(num_vertices)
    w = np.ones(num_vertices)
    up, lo = mm.INNER_LIP_PAIR
    w[[up, lo]] = 10.0
    return idx, w
