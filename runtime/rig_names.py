"""Which ARKit channel drives which shape key / morph target: ARKit names in any case, and tables for common rigs.

Pure Python (no bpy, no numpy), so the matching is tested without Blender. A rig name maps to a sum of ARKit
channels with weights (clipped to [0, 1]); several rig keys may read the same channel (CC4 splits
mouthFunnel into four). integrations/blender/README.md lists the tables and where each name comes from.

One table, two places: this is runtime/rig_names.py (the service's user characters, runtime/character.py), and
the Blender add-on ships the same bytes as imitator_blender/names.py, because Blender's Python has no imitator
package to import it from. tests/test_characters.py checks the two files are identical.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field

# Apple's 52 names, in Apple's order (the order of `names` in our ARKit JSON; a test checks it
# against imitator.face.arkit, which Blender cannot import).
ARKIT_NAMES = (
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawRight",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
)

Source = tuple  # ((arkit_name, weight), ...)


def _one(name: str) -> Source:
    return ((name, 1.0),)


def _both(left: str, right: str) -> Source:
    return ((left, 0.5), (right, 0.5))


# Character Creator 4, "Extended" facial profile (CC4 has no single jawOpen morph: its jaw is the
# CC_Base_JawRoot bone, so `Jaw_Open` is listed for exports that bake one).
CC4: dict[str, Source] = {
    "Brow_Drop_L": _one("browDownLeft"),
    "Brow_Drop_R": _one("browDownRight"),
    "Brow_Raise_Inner_L": _one("browInnerUp"),
    "Brow_Raise_Inner_R": _one("browInnerUp"),
    "Brow_Raise_Outer_L": _one("browOuterUpLeft"),
    "Brow_Raise_Outer_R": _one("browOuterUpRight"),
    "Cheek_Puff_L": _one("cheekPuff"),
    "Cheek_Puff_R": _one("cheekPuff"),
    "Cheek_Raise_L": _one("cheekSquintLeft"),
    "Cheek_Raise_R": _one("cheekSquintRight"),
    "Eye_Blink_L": _one("eyeBlinkLeft"),
    "Eye_Blink_R": _one("eyeBlinkRight"),
    "Eye_L_Look_Down": _one("eyeLookDownLeft"),
    "Eye_R_Look_Down": _one("eyeLookDownRight"),
    "Eye_L_Look_R": _one("eyeLookInLeft"),
    "Eye_R_Look_L": _one("eyeLookInRight"),
    "Eye_L_Look_L": _one("eyeLookOutLeft"),
    "Eye_R_Look_R": _one("eyeLookOutRight"),
    "Eye_L_Look_Up": _one("eyeLookUpLeft"),
    "Eye_R_Look_Up": _one("eyeLookUpRight"),
    "Eye_Squint_L": _one("eyeSquintLeft"),
    "Eye_Squint_R": _one("eyeSquintRight"),
    "Eye_Wide_L": _one("eyeWideLeft"),
    "Eye_Wide_R": _one("eyeWideRight"),
    "Jaw_Forward": _one("jawForward"),
    "Jaw_L": _one("jawLeft"),
    "Jaw_R": _one("jawRight"),
    "Jaw_Open": _one("jawOpen"),
    "Mouth_Close": _one("mouthClose"),
    "Mouth_Dimple_L": _one("mouthDimpleLeft"),
    "Mouth_Dimple_R": _one("mouthDimpleRight"),
    "Mouth_Frown_L": _one("mouthFrownLeft"),
    "Mouth_Frown_R": _one("mouthFrownRight"),
    "Mouth_Funnel_Up_L": _one("mouthFunnel"),
    "Mouth_Funnel_Up_R": _one("mouthFunnel"),
    "Mouth_Funnel_Down_L": _one("mouthFunnel"),
    "Mouth_Funnel_Down_R": _one("mouthFunnel"),
    "Mouth_L": _one("mouthLeft"),
    "Mouth_R": _one("mouthRight"),
    "Mouth_Down_Lower_L": _one("mouthLowerDownLeft"),
    "Mouth_Down_Lower_R": _one("mouthLowerDownRight"),
    "Mouth_Press_L": _one("mouthPressLeft"),
    "Mouth_Press_R": _one("mouthPressRight"),
    "Mouth_Pucker_Up_L": _one("mouthPucker"),
    "Mouth_Pucker_Up_R": _one("mouthPucker"),
    "Mouth_Pucker_Down_L": _one("mouthPucker"),
    "Mouth_Pucker_Down_R": _one("mouthPucker"),
    "Mouth_Roll_In_Lower_L": _one("mouthRollLower"),
    "Mouth_Roll_In_Lower_R": _one("mouthRollLower"),
    "Mouth_Roll_In_Upper_L": _one("mouthRollUpper"),
    "Mouth_Roll_In_Upper_R": _one("mouthRollUpper"),
    "Mouth_Shrug_Lower": _one("mouthShrugLower"),
    "Mouth_Shrug_Upper": _one("mouthShrugUpper"),
    "Mouth_Smile_L": _one("mouthSmileLeft"),
    "Mouth_Smile_R": _one("mouthSmileRight"),
    "Mouth_Stretch_L": _one("mouthStretchLeft"),
    "Mouth_Stretch_R": _one("mouthStretchRight"),
    "Mouth_Up_Upper_L": _one("mouthUpperUpLeft"),
    "Mouth_Up_Upper_R": _one("mouthUpperUpRight"),
    "Nose_Sneer_L": _one("noseSneerLeft"),
    "Nose_Sneer_R": _one("noseSneerRight"),
}

# MetaHuman's face-board curves (CTRL_expressions_*), when a rig exposes them as shape keys; pairs as
# in the MetaHuman ARKit remap (L/R = the character's side, like ARKit's Left/Right).
_MH = "CTRL_expressions_"
METAHUMAN: dict[str, Source] = {
    _MH + k: v
    for k, v in {
        "browDownL": _one("browDownLeft"),
        "browDownR": _one("browDownRight"),
        "browRaiseInL": _one("browInnerUp"),
        "browRaiseInR": _one("browInnerUp"),
        "browRaiseOuterL": _one("browOuterUpLeft"),
        "browRaiseOuterR": _one("browOuterUpRight"),
        "eyeBlinkL": _one("eyeBlinkLeft"),
        "eyeBlinkR": _one("eyeBlinkRight"),
        "eyeWidenL": _one("eyeWideLeft"),
        "eyeWidenR": _one("eyeWideRight"),
        "eyeSquintInnerL": _one("eyeSquintLeft"),
        "eyeSquintInnerR": _one("eyeSquintRight"),
        "eyeCheekRaiseL": _one("cheekSquintLeft"),
        "eyeCheekRaiseR": _one("cheekSquintRight"),
        "eyeLookLeftL": _one("eyeLookOutLeft"),
        "eyeLookRightL": _one("eyeLookInLeft"),
        "eyeLookLeftR": _one("eyeLookInRight"),
        "eyeLookRightR": _one("eyeLookOutRight"),
        "eyeLookUpL": _one("eyeLookUpLeft"),
        "eyeLookUpR": _one("eyeLookUpRight"),
        "eyeLookDownL": _one("eyeLookDownLeft"),
        "eyeLookDownR": _one("eyeLookDownRight"),
        "jawOpen": _one("jawOpen"),
        "jawLeft": _one("jawLeft"),
        "jawRight": _one("jawRight"),
        "jawFwd": _one("jawForward"),
        "jawChinRaiseDL": _one("mouthShrugLower"),
        "jawChinRaiseDR": _one("mouthShrugLower"),
        "jawChinRaiseUL": _one("mouthShrugUpper"),
        "jawChinRaiseUR": _one("mouthShrugUpper"),
        "mouthLeft": _one("mouthLeft"),
        "mouthRight": _one("mouthRight"),
        "mouthUpperLipRaiseL": _one("mouthUpperUpLeft"),
        "mouthUpperLipRaiseR": _one("mouthUpperUpRight"),
        "mouthLowerLipDepressL": _one("mouthLowerDownLeft"),
        "mouthLowerLipDepressR": _one("mouthLowerDownRight"),
        "mouthCornerPullL": _one("mouthSmileLeft"),
        "mouthCornerPullR": _one("mouthSmileRight"),
        "mouthCornerDepressL": _one("mouthFrownLeft"),
        "mouthCornerDepressR": _one("mouthFrownRight"),
        "mouthDimpleL": _one("mouthDimpleLeft"),
        "mouthDimpleR": _one("mouthDimpleRight"),
        "mouthStretchL": _one("mouthStretchLeft"),
        "mouthStretchR": _one("mouthStretchRight"),
        **{f"mouthFunnel{q}": _one("mouthFunnel") for q in ("UL", "UR", "DL", "DR")},
        **{f"mouthLipsPurse{q}": _one("mouthPucker") for q in ("UL", "UR", "DL", "DR")},
        **{f"mouthLipsTogether{q}": _one("mouthClose") for q in ("UL", "UR", "DL", "DR")},
        "mouthPressUL": _one("mouthPressLeft"),
        "mouthPressDL": _one("mouthPressLeft"),
        "mouthPressUR": _one("mouthPressRight"),
        "mouthPressDR": _one("mouthPressRight"),
        "mouthUpperLipRollInL": _one("mouthRollUpper"),
        "mouthUpperLipRollInR": _one("mouthRollUpper"),
        "mouthLowerLipRollInL": _one("mouthRollLower"),
        "mouthLowerLipRollInR": _one("mouthRollLower"),
        "mouthCheekBlowL": _one("cheekPuff"),
        "mouthCheekBlowR": _one("cheekPuff"),
        "noseWrinkleL": _one("noseSneerLeft"),
        "noseWrinkleR": _one("noseSneerRight"),
        "tongueOut": _one("tongueOut"),
    }.items()
}

# VRoid Studio's face keys are visemes and expressions, not ARKit shapes: these are approximations
# (the vowel keys from the jaw and lip shapes).
VROID: dict[str, Source] = {
    "Fcl_EYE_Close_L": _one("eyeBlinkLeft"),
    "Fcl_EYE_Close_R": _one("eyeBlinkRight"),
    "Fcl_EYE_Close": _both("eyeBlinkLeft", "eyeBlinkRight"),
    "Fcl_MTH_A": _one("jawOpen"),
    "Fcl_MTH_I": _both("mouthStretchLeft", "mouthStretchRight"),
    "Fcl_MTH_U": _one("mouthPucker"),
    "Fcl_MTH_O": _one("mouthFunnel"),
    "Fcl_MTH_Close": _one("mouthClose"),
    "Fcl_MTH_Fun": _both("mouthSmileLeft", "mouthSmileRight"),
    "Fcl_MTH_Sorrow": _both("mouthFrownLeft", "mouthFrownRight"),
}

# Ready Player Me avatars carry the 52 ARKit names (matched as ARKit) plus these two and the
# Oculus visemes (viseme_*, VISEME_KEYS below).
READY_PLAYER_ME: dict[str, Source] = {
    "mouthOpen": _one("jawOpen"),
    "mouthSmile": _both("mouthSmileLeft", "mouthSmileRight"),
}

RIGS: dict[str, dict[str, Source]] = {
    "cc4": CC4,
    "metahuman": METAHUMAN,
    "vroid": VROID,
    "readyplayerme": READY_PLAYER_ME,
}

# Our `format=visemes` names -> Ready Player Me's / Oculus's shape keys.
VISEME_KEYS = {
    "sil": "viseme_sil",
    "PP": "viseme_PP",
    "FF": "viseme_FF",
    "TH": "viseme_TH",
    "DD": "viseme_DD",
    "kk": "viseme_kk",
    "CH": "viseme_CH",
    "SS": "viseme_SS",
    "nn": "viseme_nn",
    "RR": "viseme_RR",
    "aa": "viseme_aa",
    "E": "viseme_E",
    "ih": "viseme_I",
    "oh": "viseme_O",
    "ou": "viseme_U",
}

REFERENCE_KEYS = {"basis"}  # the rest shape, never keyed


def normalise(name: str) -> str:
    """Blender's `.001` duplicate suffix and an FBX/Maya namespace (`blendShape1.jawOpen`) go; then case
    and separators are ignored, so `JawOpen`, `jaw_open` and `jawOpen` are one name."""
    base = re.sub(r"\.\d+$", "", name).rsplit(".", 1)[-1]
    return re.sub(r"[^0-9a-z]", "", base.lower())


_ARKIT = {normalise(n): n for n in ARKIT_NAMES}
_RIG = {normalise(k): (rig, v) for rig, table in RIGS.items() for k, v in table.items()}
_VISEME = {normalise(v): k for k, v in VISEME_KEYS.items()}


@dataclass
class Plan:
    """For each shape key: what drives it. `unmatched`: keys nothing drives; `arkit_unused`: ARKit channels
    no key reads (e.g. mouthClose on a rig without it)."""

    arkit: dict[str, Source] = field(default_factory=dict)  # key -> ((arkit name, weight), ...)
    visemes: dict[str, str] = field(default_factory=dict)  # key -> our viseme name
    rig: dict[str, str] = field(default_factory=dict)  # key -> "arkit" / "cc4" / ...
    unmatched: list[str] = field(default_factory=list)
    arkit_unused: list[str] = field(default_factory=list)

    def mouth_driven(self) -> bool:
        return any(a.startswith(("jaw", "mouth")) for src in self.arkit.values() for a, _ in src)


def plan(key_names: Iterable[str]) -> Plan:
    p = Plan()
    for key in key_names:
        n = normalise(key)
        if n in REFERENCE_KEYS:
            continue
        if n in _ARKIT:
            p.arkit[key], p.rig[key] = _one(_ARKIT[n]), "arkit"
        elif n in _RIG:
            p.rig[key], p.arkit[key] = _RIG[n]
        elif n in _VISEME:
            p.visemes[key], p.rig[key] = _VISEME[n], "visemes"
        else:
            p.unmatched.append(key)
    read = {a for src in p.arkit.values() for a, _ in src}
    p.arkit_unused = [a for a in ARKIT_NAMES if a not in read]
    return p


def evaluate(source: Source, frame: list, index: dict) -> float:
    """One frame's value for a key: the weighted sum of its ARKit channels, in [0, 1]."""
    v = sum(w * frame[index[a]] for a, w in source if a in index)
    return min(1.0, max(0.0, v))
