"""The living face over an offline animation: the gesture layer (blinks, gaze, brows, head) and the emotion layer.

    layers = FaceLayers()
    anim = layers.apply(speech_anim, audio, gestures=GestureConfig(seed=0), emotion=parse_emotion("joy:0.6"))

The speech animation comes first and is not changed: the layers' ARKit weights go into the vertices through
lip-protected targets (face.emotion.apply_layer: the inner-lip gaps stay the speech's), the head pose and gaze
ride beside them (`Animation.head_pose`, `.gaze`, `.blinks`), and `Animation.speech_vertices` keeps the speech
alone so the ARKit/Live Link weights are the speech solve plus the layer (`arkit_weights`). With neither layer
the animation is returned as it came, so every output format gives the speech-only bytes.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from imitator.face.arkit import ARKIT_NAMES
from imitator.face.emotion import EmotionKey, apply_layer, combine_arkit, emotion_weights, protected_targets
from imitator.face.gestures import GestureConfig, NonverbalStyle, gestures_for

from .animation import Animation

if TYPE_CHECKING:
    from .animator import ProfileRef
    from .blendshapes import ArkitSolver

# Speech-closure guard for the ARKit output: between these inner-lip gaps (mm) of the speech animation a layer's
# lip-parting channels fade out (closed lips) and its lip-closing ones fade in (open lips keep open).
CLOSED_GAP_MM, OPEN_GAP_MM = 1.0, 3.0
# a channel parts (or closes) the lips when its target moves the inner-lip pairs apart (together) by this much
LIP_EFFECT_MM = 0.05


def style_for(profile: ProfileRef) -> NonverbalStyle | None:
    """The profile's measured non-verbal style (face/nonverbal.py), None for no profile or no measurement."""
    if profile is None:
        return None
    from imitator.face.nonverbal import load_style

    return load_style(Path(os.fspath(profile)))


def with_style(config: GestureConfig, profile: ProfileRef) -> GestureConfig:
    """`config` with the profile's measured style, unless the caller set a style of their own (any style other
    than the generic default wins: an explicit choice)."""
    if config.style != NonverbalStyle():
        return config
    style = style_for(profile)
    return config if style is None else replace(config, style=style)


def has_mediapipe_topology(anim: Animation) -> bool:
    from imitator.face import mediapipe_mesh as mm

    return anim.vertices.shape[1] == mm.NUM_VERTICES


def layers_on(gestures: GestureConfig | None, emotion: list[EmotionKey] | None) -> bool:
    """Whether either layer does anything: enabled gestures, or an emotion keyframe that is not neutral."""
    return (gestures is not None and gestures.enabled) or any(k.mix for k in emotion or ())


class FaceLayers:
    """Adds the layers to animations of one model; caches the protected targets per template (17 ms to build)."""

    def __init__(self, cache_size: int = 8):
        self._targets: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._size = cache_size
        self._lock = threading.Lock()

    def targets(self, template: np.ndarray) -> np.ndarray:
        key = np.asarray(template, np.float32).tobytes()
        with self._lock:
            hit = self._targets.get(key)
        if hit is None:
            hit = protected_targets(template)
            with self._lock:
                self._targets[key] = hit
                while len(self._targets) > self._size:
                    self._targets.popitem(last=False)
        return hit

    def apply(
        self,
        anim: Animation,
        audio: np.ndarray,
        gestures: GestureConfig | None = None,
        emotion: list[EmotionKey] | None = None,
        profile: ProfileRef = None,
    ) -> Animation:
        """`anim` with the gesture layer (None or disabled: none) and the emotion layer (None or []: none)."""
        if not layers_on(gestures, emotion):
            return anim
        on = gestures is not None and gestures.enabled
        emotion = emotion if any(k.mix for k in emotion or ()) else None
        T, fps = anim.num_frames, anim.fps
        layer = np.zeros((T, len(ARKIT_NAMES)), np.float32)
        fields: dict = {}
        if on:
            assert gestures is not None
            g = gestures_for(audio, fps, T, with_style(gestures, profile))
            layer += g.arkit
            fields.update(head_pose=g.head_pose, gaze=g.gaze, blinks=list(g.blinks))
        if emotion:
            layer += emotion_weights(emotion, T, fps)
            fields["emotion"] = list(emotion)
        layer = np.clip(layer, 0.0, 1.0).astype(np.float32)
        # the ARKit targets exist on the MediaPipe mesh only: another topology keeps its vertices and gets the
        # head pose, gaze and the layer's weights (for nothing to play them on, they are not in the mesh)
        out = apply_layer(anim, layer, self.targets(anim.template)) if has_mediapipe_topology(anim) else anim
        info = dict(out.info)
        info["living_face"] = {
            "gestures": on,
            "seed": gestures.seed if on and gestures is not None else None,
            "emotion": bool(emotion),
            "blinks": len(fields.get("blinks", [])),
        }
        return replace(out, layer=layer, speech_vertices=anim.vertices, info=info, **fields)


def guard_closures(
    layer: np.ndarray, speech_gap_mm: np.ndarray, rig_gap_mm: np.ndarray, effects_mm: np.ndarray
) -> np.ndarray:
    """The layer's ARKit weights made safe to add to the speech solve at the lips:
    - lip-parting channels (effects_mm > 0: the target moves the inner lips apart) fade out where the speech
      animation closes the lips (speech_gap_mm under OPEN_GAP_MM, gone under CLOSED_GAP_MM): m/b/p stay closed;
    - lip-closing channels (mouthPress, mouthClose) fade out where the speech opens the lips, and never close
      the rig's lips past contact (rig_gap_mm: the speech weights' signed gap on the ARKit targets): the targets
      press through each other beyond it, which reads as parted lips.
    The mesh needs none of this: apply_layer keeps the speech's inner-lip gaps exactly."""
    closed = np.clip((OPEN_GAP_MM - np.asarray(speech_gap_mm, np.float64)) / (OPEN_GAP_MM - CLOSED_GAP_MM), 0, 1)
    w = np.asarray(layer, np.float64).copy()
    parting, closing = effects_mm > LIP_EFFECT_MM, effects_mm < -LIP_EFFECT_MM
    w[:, parting] *= (1.0 - closed)[:, None]
    if closing.any():
        shut = -(w[:, closing] @ effects_mm[closing])  # mm the layer would close
        room = np.clip(np.asarray(rig_gap_mm, np.float64), 0, None)
        w[:, closing] *= (closed * np.clip(room / np.maximum(shut, 1e-9), 0, 1))[:, None]
    return w.astype(np.float32)


def arkit_weights(anim: Animation, solver: ArkitSolver) -> tuple[np.ndarray, np.ndarray]:
    """(weights (T,52), targets (52,V,3)) of the animation's ARKit outputs: the speech-only solve
    (runtime.blendshapes.ArkitSolver) for a speech-only animation; with a layer, that solve on the speech
    vertices plus the guarded layer (guard_closures), on the targets with the eye, brow and nose shapes."""
    if anim.layer is None:
        return solver.weights(anim)
    speech = np.asarray(anim.speech_vertices if anim.speech_vertices is not None else anim.vertices, np.float32)
    tpl = np.asarray(anim.template, np.float32)
    w_speech = solver.fit(anim.template).solve(speech - tpl[None])
    B = solver.gesture_basis(anim.template)
    up, lo = (int(i) for i in anim.inner_lip_pair)
    effects = (np.asarray(B[:, up, 1], np.float64) - B[:, lo, 1]) * 1e3  # (52,) mm of inner-lip gap per unit weight
    rig_gap = (float(tpl[up, 1]) - float(tpl[lo, 1])) * 1e3 + w_speech.astype(np.float64) @ effects
    speech_gap = np.linalg.norm(speech[:, up] - speech[:, lo], axis=-1) * 1e3
    return combine_arkit(w_speech, guard_closures(anim.layer, speech_gap, rig_gap, effects)), B


# ----------------------------------------------------------------------------- request fields (API and CLI)

GESTURE_FIELDS = ("enabled", "seed", "blink_rate", "head", "brows", "gaze")
_ON, _OFF = ("on", "true", "1", "yes"), ("off", "false", "0", "no", "none")


def gestures_from_field(value: str | dict | None) -> GestureConfig:
    """A request's `gestures` -> GestureConfig. None/"" -> the default (on, seed 0, scales 1); "on"/"off"; or
    a JSON object (or dict) with any of GESTURE_FIELDS. GestureConfigError (`.field`) for anything else."""
    from imitator.face.gestures import GestureConfigError

    if value is None:
        return GestureConfig()
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in _ON or text == "":
            return GestureConfig()
        if text.lower() in _OFF:
            return GestureConfig(enabled=False)
        import json

        try:
            value = json.loads(text)
        except (ValueError, RecursionError):  # RecursionError: absurdly deep nesting
            raise GestureConfigError(
                "gestures", 'must be "on", "off" or a JSON object {"enabled", "seed", "blink_rate", ...}'
            ) from None
    if not isinstance(value, dict):
        raise GestureConfigError("gestures", f"must be a JSON object, got {type(value).__name__}")
    unknown = sorted(set(value) - set(GESTURE_FIELDS))
    if unknown:
        raise GestureConfigError(f"gestures.{unknown[0]}", f"unknown field; the fields are {list(GESTURE_FIELDS)}")
    return GestureConfig(**value)  # its __post_init__ checks each value and names the field


def emotion_from_field(value: str | list | dict | None) -> list[EmotionKey]:
    """A request's `emotion` -> keyframes ([] = neutral). None/"" -> neutral; "joy" or "joy:0.6"; or JSON: an object
    {"emotion", "intensity"} or {"valence", "arousal"}, or a keyframe list [{"t", "emotion", "intensity"}, ...].
    EmotionError (`.field`) for anything else."""
    from imitator.face.emotion import EmotionError, parse_emotion

    if value is None:
        return []
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return []
        if text[0] in "[{":
            import json

            try:
                value = json.loads(text)
            except (ValueError, RecursionError):
                raise EmotionError("emotion", "is not valid JSON") from None
        elif ":" in text:
            name, _, level = text.partition(":")
            try:
                intensity = float(level)
            except ValueError:
                raise EmotionError("emotion.intensity", f"must be a number, got {level!r}") from None
            value = {"emotion": name.strip(), "intensity": intensity}
        else:
            value = text
    keys = parse_emotion(value)
    return keys if any(k.mix for k in keys) else []  # all neutral: no layer
