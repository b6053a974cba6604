"""Per-speaker speaking style and identity, drawn from seeded distributions.

The ranges are wide on purpose: a generic average style must be visibly wrong for an
individual, or personalisation has nothing to learn. See docs/corpus.md for the table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from imitator.corpus.visemes import (
    BLEND_CONTROLS,
    blend_controls,
    closure_curve,
    closure_intervals,
    open_vowel_frames,
    open_vowel_jaw_floor,
)
from imitator.face import mediapipe_mesh as mm
from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig

MM = 1e-3

# (low, high) of each style parameter; gains are drawn log-uniformly.
GAIN_RANGES = {
    "jaw": (0.7, 1.35),
    "round": (0.45, 1.7),
    "spread": (0.45, 1.7),
    "funnel": (0.5, 1.6),
    "upper_raise": (0.3, 1.8),
    "lower_depress": (0.3, 1.8),
    "lower_tuck": (0.7, 1.3),
    "smile": (0.0, 1.0),
}
ASYMMETRY_RANGE = (-0.35, 0.35)  # left/right gain imbalance of lateral controls
REST_RANGES = {
    "jaw": (0.0, 0.12),
    "smile": (-0.15, 0.35),
    "round": (-0.1, 0.25),
    "upper_raise": (-0.2, 0.4),
    "lower_depress": (-0.2, 0.4),
}
WIDTH_RANGE = (0.7, 1.5)  # coarticulation width (scales the dominance decay)
LEAD_RANGE_S = (-0.01, 0.045)  # motion leads the audio by this much
CORNER_PULL_RANGE = (0.3, 1.2)  # idiosyncrasy: one-sided corner pull per unit jaw
RESIDUAL_GAP_RANGE = (0.1e-3, 0.5e-3)  # lip press: gap left when sealed
UPPER_SHARE_RANGE = (0.2, 0.45)  # how much of a closure the upper lip does


@dataclass
class SpeakingStyle:
    gains: dict
    asymmetry: float
    rest: dict
    width: float
    lead_s: float
    corner_pull_side: str  # "l" | "r"
    corner_pull_gain: float
    residual_gap: float
    upper_share: float

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Identity:
    scale: float
    mouth_width: float
    lip_thickness: float
    jaw_length: float
    depth: float

    def to_json(self) -> dict:
        return asdict(self)


def _loguniform(rng, lo, hi):
    if lo <= 0:
        return float(rng.uniform(lo, hi))
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_style(rng: np.random.Generator) -> SpeakingStyle:
    return SpeakingStyle(
        gains={k: _loguniform(rng, *v) for k, v in GAIN_RANGES.items()},
        asymmetry=float(rng.uniform(*ASYMMETRY_RANGE)),
        rest={k: float(rng.uniform(*v)) for k, v in REST_RANGES.items()},
        width=_loguniform(rng, *WIDTH_RANGE),
        lead_s=float(rng.uniform(*LEAD_RANGE_S)),
        corner_pull_side=str(rng.choice(["l", "r"])),
        corner_pull_gain=float(rng.uniform(*CORNER_PULL_RANGE)),
        residual_gap=float(rng.uniform(*RESIDUAL_GAP_RANGE)),
        upper_share=float(rng.uniform(*UPPER_SHARE_RANGE)),
    )


def sample_identity(rng: np.random.Generator) -> Identity:
    return Identity(
        scale=float(rng.uniform(0.93, 1.07)),
        mouth_width=float(rng.uniform(0.9, 1.12)),
        lip_thickness=float(rng.uniform(0.8, 1.25)),
        jaw_length=float(rng.uniform(0.94, 1.07)),
        depth=float(rng.uniform(0.94, 1.06)),
    )


def identity_template(template: np.ndarray, ident: Identity) -> np.ndarray:
    """A smooth per-speaker shape variation of the base template (the speaker's neutral face)."""
    t = template.astype(np.float64).copy()
    centre = 0.5 * (t[mm.INNER_LIP_PAIR[0]] + t[mm.INNER_LIP_PAIR[1]])
    near = np.exp(-((np.linalg.norm((t - centre)[:, :2] / [1.4, 1.0], axis=1) / 0.03) ** 2))
    # Mouth width: stretch x around the mouth centre, fading away from the mouth.
    t[:, 0] += (ident.mouth_width - 1.0) * (t[:, 0] - centre[0]) * near
    # Lip thickness: outer contours move away from the (closed) inner line.
    lips = np.array(mm.OUTER_UPPER[1:-1] + mm.OUTER_LOWER[1:-1])
    t[lips, 1] += (ident.lip_thickness - 1.0) * (t[lips, 1] - centre[1])
    # Jaw length: stretch the lower face downwards below the mouth.
    below = np.clip((centre[1] - t[:, 1]) / 0.05, 0, 1)
    t[:, 1] -= (ident.jaw_length - 1.0) * below * (centre[1] - t[:, 1])
    t[:, 2] *= ident.depth
    return (t * ident.scale).astype(np.float32)


def control_curves(phones, phone_times: np.ndarray, num_frames: int, fps: int, style: SpeakingStyle) -> np.ndarray:
    """Rig controls (num_frames, len(CONTROLS)) for one utterance in one speaking style."""
    times = np.arange(num_frames) / fps
    blended = blend_controls(phones, phone_times, times + style.lead_s, width_scale=style.width)
    C = np.zeros((num_frames, len(CONTROLS)))
    asym = {"l": 1.0 + style.asymmetry, "r": 1.0 - style.asymmetry}
    for k, name in enumerate(BLEND_CONTROLS):
        v = blended[:, k] * style.gains[name] + style.rest.get(name, 0.0)
        if name in ("round", "spread", "smile"):
            for side in "lr":
                C[:, CONTROL_INDEX[f"{name}_{side}"]] = v * asym[side]
        else:
            C[:, CONTROL_INDEX[name]] = v
    # Open vowels open the mouth, however short: a floor on the jaw (anchored to the audio).
    vowels = open_vowel_frames(phones, phone_times, times)
    C[:, CONTROL_INDEX["jaw"]] = np.maximum(C[:, CONTROL_INDEX["jaw"]], open_vowel_jaw_floor(vowels, times, fps))
    # Speech-coupled smile: speakers with a smile gain smile a little more on open vowels.
    C[:, CONTROL_INDEX["smile_l"]] += 0.3 * style.gains["smile"] * blended[:, 0] * asym["l"]
    C[:, CONTROL_INDEX["smile_r"]] += 0.3 * style.gains["smile"] * blended[:, 0] * asym["r"]
    jaw = C[:, CONTROL_INDEX["jaw"]]
    C[:, CONTROL_INDEX[f"corner_pull_{style.corner_pull_side}"]] = style.corner_pull_gain * np.clip(jaw, 0, None)
    # Closure is anchored to the audio: a seal must hold during the actual closure, whatever the lead.
    close = closure_curve(closure_intervals(phones, phone_times), times)
    sealed = close >= 1.0
    for k, _, _ in vowels:  # a neighbouring closure's ramp must not swallow the vowel's middle frame
        if not sealed[k]:
            close[k] = 0.0
    C[:, CONTROL_INDEX["close"]] = close
    return C


def animate(
    rig: Rig, template: np.ndarray, phones, phone_times, num_frames: int, fps: int, style: SpeakingStyle
) -> np.ndarray:
    """Vertices (T,V,3) for one utterance, speaker template + speaking style."""
    C = control_curves(phones, phone_times, num_frames, fps, style)
    return rig.deform(C, template=template, residual_gap=style.residual_gap, upper_share=style.upper_share)
