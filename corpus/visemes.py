"""Phone -> articulatory targets, and Cohen-Massaro coarticulation.

Every phone has a target value for each rig control it specifies, and a dominance for each.
Controls a phone does not specify have a low dominance ("transparent"), so rounding from an
UW spreads across neighbouring consonants as it does in real speech. Control curves are the
dominance-weighted average of targets (Cohen & Massaro 1993):

    c(t) = sum_i D_i(t) T_i / sum_i D_i(t),   D_i(t) = a_i exp(-|t - tau_i| / w_i)

`close` is not blended: bilabial closure is a contact, so it is a hard constraint during the
closure part of M/B/P (see `closure_curve`), with short anticipatory/release ramps.
"""

from __future__ import annotations

import numpy as np

from imitator.corpus.phones import BILABIALS

# Blended controls (the rig's `close` and the left/right splits are handled by the caller).
BLEND_CONTROLS = ("jaw", "round", "spread", "funnel", "upper_raise", "lower_depress", "lower_tuck", "smile")

_V = dict  # brevity
TARGETS: dict[str, dict[str, float]] = {
    "AA": _V(jaw=1.0, lower_depress=0.3),
    "AE": _V(jaw=0.8, spread=0.4, upper_raise=0.2),
    "AH": _V(jaw=0.7),
    "AO": _V(jaw=0.85, round=0.45),
    "AW": _V(jaw=0.85, round=0.3),
    "AY": _V(jaw=0.85, spread=0.2),
    "EH": _V(jaw=0.5, spread=0.4),
    "ER": _V(jaw=0.3, round=0.3, funnel=0.45),
    "EY": _V(jaw=0.4, spread=0.55),
    "IH": _V(jaw=0.3, spread=0.5),
    "IY": _V(jaw=0.18, spread=0.85),
    "OW": _V(jaw=0.5, round=0.8),
    "OY": _V(jaw=0.5, round=0.6),
    "UH": _V(jaw=0.3, round=0.6),
    "UW": _V(jaw=0.18, round=1.0),
    "W": _V(jaw=0.1, round=1.0),
    "Y": _V(jaw=0.15, spread=0.5),
    "R": _V(jaw=0.2, round=0.4, funnel=0.5),
    "L": _V(jaw=0.35, upper_raise=0.1),
    "M": _V(jaw=0.08),
    "B": _V(jaw=0.08),
    "P": _V(jaw=0.08),
    "F": _V(jaw=0.15, lower_tuck=1.0),
    "V": _V(jaw=0.15, lower_tuck=1.0),
    "TH": _V(jaw=0.22),
    "DH": _V(jaw=0.22),
    "S": _V(jaw=0.1, spread=0.4),
    "Z": _V(jaw=0.1, spread=0.4),
    "SH": _V(jaw=0.15, round=0.3, funnel=1.0),
    "ZH": _V(jaw=0.15, round=0.3, funnel=1.0),
    "CH": _V(jaw=0.15, round=0.3, funnel=1.0),
    "JH": _V(jaw=0.15, round=0.3, funnel=1.0),
    "T": _V(jaw=0.2),
    "D": _V(jaw=0.2),
    "N": _V(jaw=0.2),
    "K": _V(jaw=0.3),
    "G": _V(jaw=0.3),
    "NG": _V(jaw=0.3),
    "HH": _V(jaw=0.4),
    "sil": _V(),
}
VOWEL_DOMINANCE = 1.0
CONSONANT_DOMINANCE = 0.7
TRANSPARENT_DOMINANCE = 0.12
SILENCE_DOMINANCE = 0.35
BASE_WIDTH_S = 0.045  # dominance decay constant; a speaker's coarticulation width scales it
CLOSURE_SHARE_STOP = 0.75  # share of a B/P interval that is the closure (the rest is the release)
CLOSURE_RAMP_IN_S = 0.035
CLOSURE_RAMP_OUT_S = 0.025


def _is_vowel(p: str) -> bool:
    return p in {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"}


def blend_controls(
    phones, phone_times: np.ndarray, times: np.ndarray, width_scale: float = 1.0, jaw_dominance_scale: float = 1.0
) -> np.ndarray:
    """(N phones, N x 2 times) -> (len(times), len(BLEND_CONTROLS)) control curves."""
    times = np.asarray(times, dtype=np.float64)
    C = len(BLEND_CONTROLS)
    num = np.zeros((len(times), C))
    den = np.full((len(times), C), 1e-6)
    for p, (t0, t1) in zip(phones, phone_times, strict=True):
        tgt = TARGETS.get(p)
        if tgt is None:
            raise KeyError(f"no articulatory target for phone {p!r}")
        centre = 0.5 * (t0 + t1)
        dur = max(t1 - t0, 0.02)
        # Long phones hold their target: distance is measured from the phone's core, not its centre.
        core = 0.25 * dur
        d = np.maximum(np.abs(times - centre) - core, 0.0)
        w = BASE_WIDTH_S * width_scale
        for k, c in enumerate(BLEND_CONTROLS):
            if p == "sil":
                a = SILENCE_DOMINANCE
            elif c in tgt:
                a = VOWEL_DOMINANCE if _is_vowel(p) else CONSONANT_DOMINANCE
                if c == "jaw":
                    a *= jaw_dominance_scale if _is_vowel(p) else 1.0
            else:
                a = TRANSPARENT_DOMINANCE
            D = a * np.exp(-d / w)
            num[:, k] += D * tgt.get(c, 0.0)
            den[:, k] += D
    return num / den


def closure_intervals(phones, phone_times: np.ndarray) -> list[tuple[float, float, str]]:
    """Where the lips are sealed: all of M, the closure part of B and P."""
    out = []
    for p, (t0, t1) in zip(phones, phone_times, strict=True):
        if p in BILABIALS:
            end = t1 if p == "M" else t0 + CLOSURE_SHARE_STOP * (t1 - t0)
            out.append((float(t0), float(end), p))
    return out


def closure_curve(intervals, times: np.ndarray) -> np.ndarray:
    """1 inside closures, raised-cosine ramps before (anticipation) and after (release).

    A closure shorter than a frame period still seals the frame nearest its middle, so every
    bilabial is visible at the motion frame rate."""
    c = np.zeros(len(times))
    for t0, t1, _ in intervals:
        inside = (times >= t0) & (times <= t1)
        if not inside.any() and len(times):
            inside[int(np.argmin(np.abs(times - 0.5 * (t0 + t1))))] = True
        before = (times < t0) & (times > t0 - CLOSURE_RAMP_IN_S)
        after = (times > t1) & (times < t1 + CLOSURE_RAMP_OUT_S)
        r = np.zeros(len(times))
        r[before] = 0.5 * (1 + np.cos(np.pi * (t0 - times[before]) / CLOSURE_RAMP_IN_S))
        r[after] = 0.5 * (1 + np.cos(np.pi * (times[after] - t1) / CLOSURE_RAMP_OUT_S))
        r[inside] = 1.0
        c = np.maximum(c, r)
    return c


OPEN_VOWEL_MIN_JAW = 0.42  # ~7 mm inner-lip gap: an open vowel opens the mouth even when it is short


def open_vowel_frames(phones, phone_times: np.ndarray, times: np.ndarray) -> list[tuple[int, float, float]]:
    """(frame nearest the vowel's middle, start, end) for each open vowel."""
    from imitator.corpus.phones import OPEN_VOWELS

    out = []
    for p, (t0, t1) in zip(phones, phone_times, strict=True):
        if p in OPEN_VOWELS and len(times):
            out.append((int(np.argmin(np.abs(times - 0.5 * (t0 + t1)))), float(t0), float(t1)))
    return out


def open_vowel_jaw_floor(vowels, times: np.ndarray, fps: int) -> np.ndarray:
    """A lower bound on the jaw: flat at OPEN_VOWEL_MIN_JAW over each open vowel (and at least its
    middle frame), decaying with a 30 ms Gaussian outside it."""
    floor = np.zeros(len(times))
    for k, t0, t1 in vowels:
        a, b = min(t0, times[k]), max(t1, times[k])
        d = np.maximum(np.maximum(a - times, times - b), 0.0)
        floor = np.maximum(floor, OPEN_VOWEL_MIN_JAW * np.exp(-((d / 0.03) ** 2)))
    return floor
