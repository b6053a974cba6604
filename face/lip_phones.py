"""Lips against phones: do they close at m/b/p and open at open vowels? (numpy; the real-speech
benchmark's definitions, also used by `imitator ship` to choose the generic style on validation speakers.)

For a clip's inner-lip gap curve (mm per motion frame) and its phones:

* closure hit: the minimum gap over [start - 40 ms, end + 20 ms] of an M/B/P phone is at most
  max(1 mm, 12 % of the clip's 95th-percentile gap);
* open-vowel hit: the maximum gap during an AA/AE/AO/AW/AY phone of >= 50 ms is at least 35 % of the
  same percentile;
* contrast: median bilabial minimum over median open-vowel maximum (lower is better).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from imitator.constants import FPS

BILABIALS = frozenset({"M", "B", "P"})
OPEN_VOWELS = frozenset({"AA", "AE", "AO", "AW", "AY"})
CLOSURE_PRE_S, CLOSURE_POST_S = 0.040, 0.020
CLOSURE_FLOOR_MM, CLOSURE_SHARE = 1.0, 0.12
OPEN_MIN_S, OPEN_SHARE = 0.050, 0.35
PERCENTILE = 95


@dataclass
class ClipScore:
    name: str
    p95_mm: float
    closures: int
    closures_hit: int
    open_vowels: int
    open_vowels_hit: int
    bilabial_minima_mm: list[float]
    open_maxima_mm: list[float]
    meta: dict = field(default_factory=dict)


def _frames(lo_s: float, hi_s: float, n: int, fps: int) -> np.ndarray:
    """Frames whose time t/fps lies in [lo, hi]; the nearest frame when none does (very short phones)."""
    t = np.arange(n) / fps
    idx = np.flatnonzero((t >= lo_s) & (t <= hi_s))
    if idx.size == 0:
        idx = np.array([int(np.clip(round((lo_s + hi_s) / 2 * fps), 0, n - 1))])
    return idx


def score_clip(
    name: str, gap_mm: np.ndarray, phones: Iterable[tuple[str, float, float]], fps: int = FPS, meta: dict | None = None
) -> ClipScore:
    """Score one clip's inner-lip gap curve (mm per frame) against its phones (definitions above)."""
    gap = np.asarray(gap_mm, np.float64).reshape(-1)
    p95 = float(np.percentile(gap, PERCENTILE)) if gap.size else 0.0
    close_thr = max(CLOSURE_FLOOR_MM, CLOSURE_SHARE * p95)
    open_thr = OPEN_SHARE * p95
    minima, maxima = [], []
    hits_c = hits_o = 0
    for ph, a, b in phones:
        ph = str(ph).upper().rstrip("012")
        if ph in BILABIALS:
            m = float(gap[_frames(a - CLOSURE_PRE_S, b + CLOSURE_POST_S, gap.size, fps)].min())
            minima.append(m)
            hits_c += m <= close_thr
        elif ph in OPEN_VOWELS and b - a >= OPEN_MIN_S - 1e-9:
            m = float(gap[_frames(a, b, gap.size, fps)].max())
            maxima.append(m)
            hits_o += m >= open_thr
    return ClipScore(name, p95, len(minima), int(hits_c), len(maxima), int(hits_o), minima, maxima, meta or {})


def summarise(scores: list[ClipScore]) -> dict:
    closures = sum(s.closures for s in scores)
    opens = sum(s.open_vowels for s in scores)
    minima = [m for s in scores for m in s.bilabial_minima_mm]
    maxima = [m for s in scores for m in s.open_maxima_mm]
    med_min = float(np.median(minima)) if minima else float("nan")
    med_max = float(np.median(maxima)) if maxima else float("nan")
    return {
        "clips": len(scores),
        "closures": closures,
        "open_vowels": opens,
        "closure_recall": sum(s.closures_hit for s in scores) / closures if closures else float("nan"),
        "open_vowel_rate": sum(s.open_vowels_hit for s in scores) / opens if opens else float("nan"),
        "median_bilabial_min_mm": med_min,
        "median_open_max_mm": med_max,
        "contrast": med_min / med_max if maxima and med_max > 0 else float("nan"),
        "median_p95_gap_mm": float(np.median([s.p95_mm for s in scores])) if scores else float("nan"),
    }
