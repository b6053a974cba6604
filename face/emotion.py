"""An emotion layer: FACS prototypes built from the ARKit targets, blended over time, added to the speech motion.

Each emotion is a set of ARKit weights after its FACS action units (Ekman & Friesen's prototypes):

| emotion | action units | ARKit weights at intensity 1 |
|---|---|---|
| neutral | - | none |
| joy | AU6 + AU12 | cheekSquint 0.7, mouthSmile 0.7, eyeSquint 0.3 |
| sadness | AU1 + AU4 + AU15 | browInnerUp 0.8, browDown 0.2, mouthFrown 0.6, eyeBlink 0.15 (lids droop) |
| anger | AU4 + AU5 + AU7 + AU23 | browDown 0.9, eyeSquint 0.4, eyeWide 0.2, noseSneer 0.2, mouthPress 0.3 |
| surprise | AU1 + AU2 + AU5 + AU26 | browInnerUp 0.9, browOuterUp 0.9, eyeWide 0.8, jawOpen 0.1 |
| fear | AU1 + AU2 + AU4 + AU5 + AU20 | browInnerUp 0.8, browOuterUp 0.3, browDown 0.3, eyeWide 0.7, mouthStretch 0.5 |
| disgust | AU9 + AU10 | noseSneer 0.8, mouthUpperUp 0.4, browDown 0.4, cheekSquint 0.3 |

A request gives a name, a name with an intensity in [0, 1], valence/arousal in [-1, 1] (mapped onto the two
nearest prototypes on Russell's circumplex, intensity = the point's radius), or timecoded keyframes
`[{"t": 0.0, "emotion": "joy", "intensity": 0.6}, ...]`, each held until the next and blended into it over
the 0.5 s before it (smoothstep).

Speech comes first: `apply_layer` adds an ARKit-weight layer (emotion, or gestures) to an Animation through
*protected* targets: each target with its lip-parting part removed, i.e. at every inner-lip node pair both
lips take the pair's mean displacement, and that correction is spread over the lips. The inner-lip gap of the
speech motion is then kept exactly (closures at m/b/p stay closed, open vowels stay open) whatever the layer
does to the lips' shape and position. The layer is linear in its weights, so the result is the speech basis
extended with the protected targets: morph-target players show the same motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from imitator.face import mediapipe_mesh as mm
from imitator.face.arkit import ARKIT_NAMES, build_arkit_basis

_I = {n: i for i, n in enumerate(ARKIT_NAMES)}


def _both(name: str, w: float) -> dict[str, float]:
    return {name + "Left": w, name + "Right": w}


PROTOTYPES: dict[str, dict[str, float]] = {
    "neutral": {},
    "joy": {**_both("cheekSquint", 0.7), **_both("mouthSmile", 0.7), **_both("eyeSquint", 0.3)},
    "sadness": {"browInnerUp": 0.8, **_both("browDown", 0.2), **_both("mouthFrown", 0.6), **_both("eyeBlink", 0.15)},
    "anger": {
        **_both("browDown", 0.9),
        **_both("eyeSquint", 0.4),
        **_both("eyeWide", 0.2),
        **_both("noseSneer", 0.2),
        **_both("mouthPress", 0.3),
    },
    "surprise": {"browInnerUp": 0.9, **_both("browOuterUp", 0.9), **_both("eyeWide", 0.8), "jawOpen": 0.1},
    "fear": {
        "browInnerUp": 0.8,
        **_both("browOuterUp", 0.3),
        **_both("browDown", 0.3),
        **_both("eyeWide", 0.7),
        **_both("mouthStretch", 0.5),
    },
    "disgust": {
        **_both("noseSneer", 0.8),
        **_both("mouthUpperUp", 0.4),
        **_both("browDown", 0.4),
        **_both("cheekSquint", 0.3),
    },
}
EMOTIONS = tuple(PROTOTYPES)
# Russell's circumplex: (valence, arousal) of each prototype
CIRCUMPLEX = {
    "joy": (0.8, 0.4),
    "surprise": (0.2, 0.9),
    "fear": (-0.5, 0.8),
    "anger": (-0.7, 0.6),
    "disgust": (-0.8, 0.2),
    "sadness": (-0.7, -0.5),
}
BLEND_S = 0.5


class EmotionError(ValueError):
    """A bad emotion request; `field` names the offending field (the service turns it into a 422)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class EmotionKey:
    t: float  # seconds
    mix: tuple[tuple[str, float], ...]  # (emotion, intensity) pairs; intensities sum to <= 1


def _number(value, field_name: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise EmotionError(field_name, f"must be a number, got {value!r}")
    if not lo <= value <= hi:
        raise EmotionError(field_name, f"must be within [{lo}, {hi}], got {value!r}")
    return float(value)


def valence_arousal_mix(valence: float, arousal: float) -> tuple[tuple[str, float], ...]:
    """The two prototypes either side of the point's angle on the circumplex, by angle; intensity = radius."""
    v = _number(valence, "emotion.valence", -1, 1)
    a = _number(arousal, "emotion.arousal", -1, 1)
    r = min(1.0, math.hypot(v, a))
    if r < 1e-6:
        return ()
    ang = {k: math.atan2(y, x) % (2 * math.pi) for k, (x, y) in CIRCUMPLEX.items()}
    names = sorted(ang, key=ang.__getitem__)
    th = math.atan2(a, v) % (2 * math.pi)
    for i, n in enumerate(names):
        m = names[(i + 1) % len(names)]
        lo, hi = ang[n], ang[m] if ang[m] > ang[n] else ang[m] + 2 * math.pi
        x = th if th >= lo else th + 2 * math.pi
        if lo <= x <= hi:
            s = (x - lo) / (hi - lo)
            return tuple((k, w) for k, w in ((n, r * (1 - s)), (m, r * s)) if w > 0)
    raise AssertionError("unreachable: the angles cover the circle")


def _one(item, where: str) -> tuple[tuple[str, float], ...]:
    if isinstance(item, str):
        item = {"emotion": item}
    if not isinstance(item, dict):
        raise EmotionError(
            where, f"must be an emotion name, an object or a list of keyframes, got {type(item).__name__}"
        )
    if "valence" in item or "arousal" in item:
        extra = set(item) - {"valence", "arousal", "t"}
        if extra:
            raise EmotionError(where, f"unknown fields {sorted(extra)} beside valence/arousal")
        if "valence" not in item or "arousal" not in item:
            raise EmotionError(where, "valence and arousal come together")
        return valence_arousal_mix(item["valence"], item["arousal"])
    extra = set(item) - {"emotion", "intensity", "t"}
    if extra:
        raise EmotionError(where, f"unknown fields {sorted(extra)}")
    name = item.get("emotion")
    if not isinstance(name, str) or name not in PROTOTYPES:
        raise EmotionError(f"{where}.emotion", f"must be one of {list(EMOTIONS)}, got {name!r}")
    intensity = _number(item.get("intensity", 1.0), f"{where}.intensity", 0.0, 1.0)
    return ((name, intensity),) if name != "neutral" and intensity > 0 else ()


def parse_emotion(spec) -> list[EmotionKey]:
    """A request's `emotion` value -> keyframes sorted by time. None / "neutral" -> no keyframes."""
    if spec is None:
        return []
    if isinstance(spec, list):
        if not spec:
            raise EmotionError("emotion", "an empty keyframe list")
        keys, last = [], -math.inf
        for i, item in enumerate(spec):
            where = f"emotion[{i}]"
            if not isinstance(item, dict) or "t" not in item:
                raise EmotionError(where, 'a keyframe needs a time "t" in seconds')
            t = _number(item["t"], f"{where}.t", 0.0, 86400.0)
            if t <= last:
                raise EmotionError(f"{where}.t", f"keyframes must be in increasing time order ({t} after {last})")
            last = t
            keys.append(EmotionKey(t, _one(item, where)))
        return keys
    return [EmotionKey(0.0, _one(spec, "emotion"))]


def _vector(mix) -> np.ndarray:
    w = np.zeros(len(ARKIT_NAMES))
    for name, intensity in mix:
        for ch, x in PROTOTYPES[name].items():
            w[_I[ch]] += intensity * x
    return w


def emotion_weights(spec, num_frames: int, fps: int, start: int = 0) -> np.ndarray:
    """(T,52) float32 ARKit weights of the emotion layer (zeros without an emotion) for frames [start, start + T):
    a frame's weights depend on its time only, so a stream's blocks get the rows of the whole clip."""
    keys = spec if isinstance(spec, list) and all(isinstance(k, EmotionKey) for k in spec) else parse_emotion(spec)
    out = np.zeros((num_frames, len(ARKIT_NAMES)), np.float64)
    if not keys or num_frames == 0:
        return out.astype(np.float32)
    t = (np.arange(start, start + num_frames) + 0.5) / fps
    vecs = [_vector(k.mix) for k in keys]
    out[:] = vecs[0]
    for k in range(1, len(keys)):
        t1 = keys[k].t
        t0 = max(keys[k - 1].t, t1 - BLEND_S)
        x = np.clip((t - t0) / max(t1 - t0, 1e-9), 0, 1)
        s = (x * x * (3 - 2 * x))[:, None]
        out = out * (1 - s) + vecs[k][None] * s
    return np.clip(out, 0, 1).astype(np.float32)


# ----------------------------------------------------------------------------- adding a layer to an animation


def lip_protection(template: np.ndarray, upper_share: float = 0.5):
    """A linear map on (..,V,3) displacements removing their lip-parting part: at each inner-lip node pair
    (INNER_UPPER[i], INNER_LOWER[i]) both take the pair's mean, and each correction spreads over its lip with
    a Gaussian falloff in x and in the distance to the contour. Returns a function d -> protected d."""
    from imitator.face.rig import Rig

    T = np.asarray(template, np.float64)
    geo = Rig._geometry(T)
    up, lo = np.array(mm.INNER_UPPER[1:-1]), np.array(mm.INNER_LOWER[1:-1])
    xs = T[up, 0]
    sig = 5e-3
    K = np.exp(-((xs[:, None] - xs[None, :]) ** 2) / (2 * sig**2))
    Kv = np.exp(-((T[:, 0][:, None] - xs[None, :]) ** 2) / (2 * sig**2)) @ np.linalg.inv(K + 1e-9 * np.eye(len(xs)))
    d_up = np.min(np.linalg.norm(T[:, None] - T[None, up], axis=-1), axis=1)
    d_lo = np.min(np.linalg.norm(T[:, None] - T[None, lo], axis=-1), axis=1)
    W_up = Kv * (np.exp(-((d_up / 8e-3) ** 2)) * (1 - geo.lower))[:, None]
    W_lo = Kv * (np.exp(-((d_lo / 8e-3) ** 2)) * geo.lower)[:, None]
    W_up[up], W_lo[lo] = np.eye(len(xs)), np.eye(len(xs))
    W_up[lo], W_lo[up] = 0.0, 0.0

    def protect(d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, np.float64)
        sep = d[..., up, :] - d[..., lo, :]  # (..,N,3) how the layer parts each pair
        return d - 0.5 * np.einsum("vn,...nk->...vk", W_up, sep) + 0.5 * np.einsum("vn,...nk->...vk", W_lo, sep)

    return protect


def protected_targets(template: np.ndarray) -> np.ndarray:
    """(52,V,3) float32 ARKit targets (with the gesture targets) that never part or close the inner lips."""
    B = build_arkit_basis(template, gestures=True)
    return lip_protection(template)(B).astype(np.float32)


def apply_layer(anim, layer: np.ndarray, targets: np.ndarray | None = None):
    """A copy of `anim` with an additive ARKit-weight layer (T,52) (emotion and/or gestures): vertices +=
    layer @ targets, and the layer's active channels appended to the morph basis and weights (so
    `reconstruct()` still equals `vertices`). `targets`: protected_targets(anim.template), pass it to reuse.
    The speech's inner-lip gaps are unchanged. All-zero layers return `anim` itself."""
    w = np.asarray(layer, np.float32)
    if w.shape != (anim.num_frames, len(ARKIT_NAMES)):
        raise ValueError(f"layer must be ({anim.num_frames}, {len(ARKIT_NAMES)}), got {w.shape}")
    active = np.flatnonzero(np.abs(w).max(axis=0) > 0) if len(w) else np.zeros(0, int)
    if active.size == 0:
        return anim
    B = protected_targets(anim.template) if targets is None else np.asarray(targets, np.float32)
    active = active[np.abs(B[active]).reshape(active.size, -1).max(1) > 0]
    if active.size == 0:
        return anim
    Ba, wa = B[active], w[:, active]
    disp = (wa @ Ba.reshape(active.size, -1)).reshape(anim.num_frames, -1, 3)
    info = dict(anim.info)
    info["layer_channels"] = [ARKIT_NAMES[i] for i in active]
    return replace(
        anim,
        vertices=(anim.vertices + disp).astype(np.float32),
        weights=np.concatenate([anim.weights, wa], axis=1).astype(np.float32),
        basis=np.concatenate([anim.basis, Ba], axis=0).astype(np.float32),
        info=info,
    )


def combine_arkit(*layers: np.ndarray) -> np.ndarray:
    """ARKit weights of several layers (speech solve, gestures, emotion) summed and clipped to [0, 1]."""
    return np.clip(np.sum([np.asarray(x, np.float32) for x in layers], axis=0), 0.0, 1.0).astype(np.float32)
