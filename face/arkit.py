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
| mouthClose | the lips closed at a half-open jaw, minus the half-open jaw (ARKit's mouthClose is relative to jawOpen) |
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

Eye, brow and nose targets (built with `build_arkit_basis(template, gestures=True)`; the gesture and emotion
layers of face/gestures.py and face/emotion.py drive them, the speech solver never does). Displacement fields
on the MediaPipe template: each lid contour node moves as listed, and its neighbours follow with a Gaussian
falloff of their distance to that contour, confined to the lid's side of the eye:

| ARKit name | how the target is made |
|---|---|
| eyeBlinkLeft / Right | upper-lid nodes come down to 20 % up from their lower-lid partners, which rise to meet them |
| eyeSquintLeft / Right | lower lid up 25 % of the lid gap per node pair (wider falloff below it); upper lid down 8 % |
| eyeWideLeft / Right | the upper lid rises by 25 % of the local gap, the lower lid drops 5 % |
| browInnerUp | the inner halves of both brows 4 mm up, the forehead above them following |
| browOuterUpLeft / Right | the outer half of one brow 4 mm up |
| browDownLeft / Right | one brow 3 mm down (more at its inner end) and its inner end 1.5 mm towards the midline |
| noseSneerLeft / Right | one nose wing and the skin beside it 2.5 mm up and 0.5 mm back |

The brow and nose fields fade to zero at the upper lid's contour, so a blink closes whatever the brows do.
The gaze names (eyeLook*) and tongueOut stay zero: the mesh has no eyeballs and no tongue.
"""

from __future__ import annotations

import numpy as np

from imitator.face import mediapipe_mesh as mm

# Apple's order (ARFaceAnchor.BlendShapeLocation, as ARKit exporters list it).
ARKIT_NAMES: tuple[str, ...] = (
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
# Live Link Face's CSV order (PascalCase; its jaw and mouth left/right pairs come right before left).
LIVE_LINK_NAMES: tuple[str, ...] = (
    "EyeBlinkLeft",
    "EyeLookDownLeft",
    "EyeLookInLeft",
    "EyeLookOutLeft",
    "EyeLookUpLeft",
    "EyeSquintLeft",
    "EyeWideLeft",
    "EyeBlinkRight",
    "EyeLookDownRight",
    "EyeLookInRight",
    "EyeLookOutRight",
    "EyeLookUpRight",
    "EyeSquintRight",
    "EyeWideRight",
    "JawForward",
    "JawRight",
    "JawLeft",
    "JawOpen",
    "MouthClose",
    "MouthFunnel",
    "MouthPucker",
    "MouthRight",
    "MouthLeft",
    "MouthSmileLeft",
    "MouthSmileRight",
    "MouthFrownLeft",
    "MouthFrownRight",
    "MouthDimpleLeft",
    "MouthDimpleRight",
    "MouthStretchLeft",
    "MouthStretchRight",
    "MouthRollLower",
    "MouthRollUpper",
    "MouthShrugLower",
    "MouthShrugUpper",
    "MouthPressLeft",
    "MouthPressRight",
    "MouthLowerDownLeft",
    "MouthLowerDownRight",
    "MouthUpperUpLeft",
    "MouthUpperUpRight",
    "BrowDownLeft",
    "BrowDownRight",
    "BrowInnerUp",
    "BrowOuterUpLeft",
    "BrowOuterUpRight",
    "CheekPuff",
    "CheekSquintLeft",
    "CheekSquintRight",
    "NoseSneerLeft",
    "NoseSneerRight",
    "TongueOut",
)
LIVE_LINK_EXTRA = (
    "HeadYaw",
    "HeadPitch",
    "HeadRoll",
    "LeftEyeYaw",
    "LeftEyePitch",
    "LeftEyeRoll",
    "RightEyeYaw",
    "RightEyePitch",
    "RightEyeRoll",
)
MOVED = (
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
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
)
# Targets the gesture / emotion layers drive (not solved from speech): the upper face and the nose.
GESTURE_TARGETS = (
    "eyeBlinkLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeSquintRight",
    "eyeWideRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "noseSneerLeft",
    "noseSneerRight",
)
MM = 1e-3


def pascal(name: str) -> str:
    return name[0].upper() + name[1:]


def build_arkit_basis(template: np.ndarray, gestures: bool = False) -> np.ndarray:
    """(52, V, 3) float32 target displacements on `template` (MediaPipe topology). The speech targets (MOVED)
    always; with `gestures` also the eye, brow and nose targets (GESTURE_TARGETS); zeros for the rest. The
    speech solver fits the speech targets alone, so its weights do not depend on the gesture targets. See the
    module docstring for how each target is made."""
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
    near = np.exp(-(((np.hypot((T[:, 0] - g.centre[0]) / 1.4, T[:, 1] - g.centre[1])) / (26 * MM)) ** 2))[:, None]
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
    squeeze = np.zeros_like(T)  # the neutral face is already closed: pressing squeezes the lips further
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
        "mouthSmileLeft": f["smile_l"],
        "mouthSmileRight": f["smile_r"],
        "mouthFrownLeft": corner * [1, -1, 1] * left,
        "mouthFrownRight": corner * [1, -1, 1] * right,
        "mouthDimpleLeft": dimple(f["corner_pull_l"]),
        "mouthDimpleRight": dimple(f["corner_pull_r"]),
        "mouthStretchLeft": f["spread_l"],
        "mouthStretchRight": f["spread_r"],
        "mouthRollLower": f["lower_tuck"],
        "mouthRollUpper": np.c_[np.zeros(len(T)), -4.0 * MM * upper_lip[:, 0], -4.5 * MM * upper_lip[:, 0]]
        * np.exp(-(((T[:, 0] - g.centre[0]) / (22 * MM)) ** 2))[:, None],
        "mouthShrugLower": -f["lower_depress"],
        "mouthShrugUpper": 0.6 * f["upper_raise"]
        + np.c_[np.zeros(len(T)), np.zeros(len(T)), 1.0 * MM * upper_lip[:, 0]],
        "mouthPressLeft": (close + squeeze) * left,
        "mouthPressRight": (close + squeeze) * right,
        "mouthLowerDownLeft": f["lower_depress"] * left,
        "mouthLowerDownRight": f["lower_depress"] * right,
        "mouthUpperUpLeft": f["upper_raise"] * left,
        "mouthUpperUpRight": f["upper_raise"] * right,
        "cheekPuff": np.c_[
            3 * MM * np.sign(T[:, 0] - g.centre[0]) * cheek[:, 0], np.zeros(len(T)), 1 * MM * cheek[:, 0]
        ],
        "cheekSquintLeft": cheek_lift * left,
        "cheekSquintRight": cheek_lift * right,
    }
    assert set(targets) == set(MOVED)
    if gestures:
        targets.update(gesture_targets(T))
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


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _interp_nodes(x: np.ndarray, xs: np.ndarray, vals: np.ndarray) -> np.ndarray:
    """(V,k): each column of vals (N,k) interpolated along x through the nodes xs, held at the ends."""
    order = np.argsort(xs)
    return np.stack([np.interp(x, xs[order], vals[order, k]) for k in range(vals.shape[1])], axis=1)


def _nearest(T: np.ndarray, ids) -> np.ndarray:
    return np.min(np.linalg.norm(T[:, None, :] - T[None, list(ids), :], axis=-1), axis=1)


def _lid_fields(T: np.ndarray, upper: list[int], lower: list[int]) -> dict[str, np.ndarray]:
    """Blink / squint / wide fields of one eye: node displacements along each lid contour, spread over that
    lid's side of the eye with a Gaussian falloff."""
    x, y = T[:, 0], T[:, 1]
    U, L = T[upper], T[lower]
    mid_y = 0.5 * (_interp_nodes(x, U[:, 0], U[:, 1:2])[:, 0] + _interp_nodes(x, L[:, 0], L[:, 1:2])[:, 0])
    x_lo, x_hi = min(U[:, 0].min(), L[:, 0].min()), max(U[:, 0].max(), L[:, 0].max())
    beyond = np.maximum(x_lo - x, 0.0) + np.maximum(x - x_hi, 0.0)
    above = 1.0 / (1.0 + np.exp(-(y - mid_y) / (0.5 * MM)))
    d_up, d_lo = _nearest(T, upper), _nearest(T, lower)
    out = {}

    def spread(disp_up: np.ndarray, disp_lo: np.ndarray, s_up: float, s_lo: float) -> np.ndarray:
        f_up = _interp_nodes(x, U[:, 0], disp_up) * (np.exp(-((d_up / s_up) ** 2)) * above)[:, None]
        f_lo = _interp_nodes(x, L[:, 0], disp_lo) * (np.exp(-((d_lo / s_lo) ** 2)) * (1.0 - above))[:, None]
        f = (f_up + f_lo) * np.exp(-((beyond / (3 * MM)) ** 2))[:, None]
        f[upper], f[lower] = disp_up, disp_lo  # the contours themselves exactly
        return f

    # The contours pair up node by node (outer corner to inner corner), so each upper node meets its lower one.
    gap_u = gap_l = U - L  # (N,3) the lid gap at each node pair
    meet_u = meet_l = L + 0.2 * gap_u  # where the lids meet
    out["blink"] = spread(meet_u - U, meet_l - L, 5.0 * MM, 3.0 * MM)
    lift = lambda g, k: np.c_[np.zeros(len(g)), k * g[:, 1], np.zeros(len(g))]  # noqa: E731
    out["squint"] = spread(lift(gap_u, -0.08), lift(gap_l, 0.25), 4.0 * MM, 7.0 * MM)
    out["wide"] = spread(lift(gap_u, 0.25), lift(gap_l, -0.05), 5.0 * MM, 3.0 * MM)
    return out


def gesture_targets(template: np.ndarray) -> dict[str, np.ndarray]:
    """The eye, brow and nose targets (GESTURE_TARGETS) on a MediaPipe-topology template, (V,3) metres each."""
    T = np.asarray(template, np.float64)
    x, y = T[:, 0], T[:, 1]
    out: dict[str, np.ndarray] = {}
    for side, up, lo in (
        ("Right", mm.RIGHT_EYE_UPPER, mm.RIGHT_EYE_LOWER),
        ("Left", mm.LEFT_EYE_UPPER, mm.LEFT_EYE_LOWER),
    ):
        f = _lid_fields(T, up, lo)
        out["eyeBlink" + side], out["eyeSquint" + side], out["eyeWide" + side] = f["blink"], f["squint"], f["wide"]
    brows = {}
    for side, bu, bl, eu in (
        ("Right", mm.RIGHT_BROW_UPPER, mm.RIGHT_BROW_LOWER, mm.RIGHT_EYE_UPPER),
        ("Left", mm.LEFT_BROW_UPPER, mm.LEFT_BROW_LOWER, mm.LEFT_EYE_UPPER),
    ):
        ids = bu + bl
        near = np.exp(-((_nearest(T, ids) / (12 * MM)) ** 2))
        sign = 1.0 if side == "Left" else -1.0
        half = 1.0 / (1.0 + np.exp(-sign * x / (4 * MM)))  # this side of the face
        xin, xout = abs(T[bu[-1], 0]), abs(T[bu[0], 0])
        u = _smoothstep((np.abs(x) - xin) / (xout - xin))  # 0 at the inner end, 1 at the outer
        # zero at and below the upper lid, so the brows never hold a blink open
        lid_y = _interp_nodes(x, T[eu, 0], T[eu][:, 1:2])[:, 0]
        clear = _smoothstep((y - lid_y) / (8 * MM))
        w = near * half * clear
        brows[side] = (w, u)
    for side in ("Right", "Left"):
        w, u = brows[side]
        outer_up = np.zeros_like(T)
        outer_up[:, 1] = 4 * MM * w * u
        out["browOuterUp" + side] = outer_up
        down = np.zeros_like(T)
        down[:, 1] = -3 * MM * w * (0.6 + 0.4 * (1 - u))
        down[:, 0] = (1.5 * MM if side == "Right" else -1.5 * MM) * w * (1 - u)
        out["browDown" + side] = down
    inner = np.zeros_like(T)
    inner[:, 1] = 4 * MM * sum(w * (1 - u) for w, u in brows.values())
    out["browInnerUp"] = inner
    for side, wing in (("Right", mm.RIGHT_NOSE_WING), ("Left", mm.LEFT_NOSE_WING)):
        sign = 1.0 if side == "Left" else -1.0
        w = np.exp(-((_nearest(T, wing) / (7 * MM)) ** 2)) / (1.0 + np.exp(-sign * x / (2 * MM)))
        lip_y = T[mm.OUTER_UPPER, 1].max()
        w = w * _smoothstep((y - lip_y) / (4 * MM))  # the upper lip is the mouth's, not the nose's
        d = np.zeros_like(T)
        d[:, 1], d[:, 2] = 2.5 * MM * w, -0.5 * MM * w
        out["noseSneer" + side] = d
    assert set(out) == set(GESTURE_TARGETS)
    return out
