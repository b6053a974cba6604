"""Split one long enrolment clip at its pauses into sentence-sized references (numpy only).

Why: adaptation holds out part of the references for early stopping and fits full batches of
clips. A single long clip leaves one choice, its last quarter, which is one arbitrary stretch of
speech cut mid-word; sentence-sized pieces give a held-out piece that is a whole utterance and let
the batch see several starts and ends of speech, as separate clips do. The rule (pause length,
threshold, piece length) was chosen by measurement: see docs/results/enrolment-history.md.

A pause is a run of 20 ms audio windows whose RMS is at least ``PAUSE_DB`` below the clip's loud
speech (95th percentile window RMS), lasting at least ``MIN_PAUSE_S``. The clip is cut in the middle
of pauses, greedily, so that every piece lasts ``MIN_PIECE_S`` or more; pieces longer than
``MAX_PIECE_S`` are kept whole (a long sentence is still one sentence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WINDOW_S = 0.02


@dataclass(frozen=True)
class SplitRule:
    min_pause_s: float = 0.15
    pause_db: float = 30.0
    min_piece_s: float = 2.0
    only_longer_than_s: float = 6.0  # shorter clips are not split (one sentence already)


def pause_centres(audio: np.ndarray, sample_rate: int, rule: SplitRule = SplitRule()) -> np.ndarray:
    """Centres (seconds) of the pauses in ``audio``, leading and trailing silence excluded."""
    hop = int(round(WINDOW_S * sample_rate))
    n = len(audio) // hop
    if n < 3:
        return np.zeros(0)
    frames = np.asarray(audio[: n * hop], np.float64).reshape(n, hop)
    rms_db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-12)
    quiet = rms_db < np.percentile(rms_db, 95) - rule.pause_db
    edges = np.diff(np.concatenate([[0], quiet.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    min_len = rule.min_pause_s / WINDOW_S
    keep = (ends - starts >= min_len) & (starts > 0) & (ends < n)
    return (starts[keep] + ends[keep]) / 2 * WINDOW_S


def split_points(duration_s: float, pauses_s: np.ndarray, rule: SplitRule = SplitRule()) -> list[float]:
    """Cut times (seconds) at pauses such that every piece is at least ``rule.min_piece_s`` long."""
    if duration_s <= rule.only_longer_than_s:
        return []
    cuts, last = [], 0.0
    for t in np.sort(pauses_s):
        if t - last >= rule.min_piece_s and duration_s - t >= rule.min_piece_s:
            cuts.append(float(t))
            last = float(t)
    return cuts


def split_frames(n_frames: int, fps: int, cuts_s: list[float]) -> list[tuple[int, int]]:
    """Frame ranges [start, end) of the pieces for cut times in seconds."""
    bounds = [0] + [int(round(t * fps)) for t in cuts_s] + [n_frames]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
