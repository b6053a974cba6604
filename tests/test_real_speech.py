"""The real-speech benchmark's definitions (hand-made curves), and the shipped model's floors on the 41
real Common Voice dev clips (tests/data/real_speech_dev, CC0): lips close at m/b/p and open at open vowels
for real voices, through the runtime a user gets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import evaluate_variant, load_speech_dir, score_clip, summarise

DEV = Path(__file__).resolve().parent / "data" / "real_speech_dev"


def test_closure_hit_uses_the_window_and_the_relative_threshold():
    gap = np.full(60, 10.0)  # 2 s at 30 fps, p95 = 10 mm -> closure threshold max(1, 1.2) = 1.2 mm
    gap[29] = 1.1  # t = 0.967 s: 40 ms before the phone still counts
    s = score_clip("c", gap, [("M", 1.0, 1.1)])
    assert s.closures == 1 and s.closures_hit == 1 and abs(s.bilabial_minima_mm[0] - 1.1) < 1e-9
    gap[29] = 1.3  # above 12 % of p95
    assert score_clip("c", gap, [("M", 1.0, 1.1)]).closures_hit == 0
    gap[29], gap[25] = 10.0, 0.5  # t = 0.833 s: outside [start - 40 ms, end + 20 ms]
    assert score_clip("c", gap, [("B", 1.0, 1.1)]).closures_hit == 0
    small = np.full(60, 4.0)  # p95 4 mm -> the 1 mm floor applies
    small[30] = 0.9
    assert score_clip("c", small, [("P", 1.0, 1.05)]).closures_hit == 1


def test_open_vowel_hit_needs_50_ms_and_35_percent():
    gap = np.full(90, 1.0)
    gap[60:80] = 10.0  # p95 = 10 mm -> open threshold 3.5 mm
    gap[30] = 3.6
    s = score_clip("c", gap, [("AA", 0.98, 1.04), ("AE", 1.5, 1.52), ("IY", 2.0, 2.5)])
    assert s.open_vowels == 1 and s.open_vowels_hit == 1  # AE is under 50 ms, IY is not open
    gap[30] = 3.4
    assert score_clip("c", gap, [("AA", 0.98, 1.04)]).open_vowels_hit == 0


def test_summary_pools_phones_and_computes_contrast():
    a = score_clip("a", np.r_[np.full(30, 8.0), np.full(30, 0.5)], [("M", 1.2, 1.3), ("AA", 0.2, 0.5)])
    b = score_clip("b", np.full(60, 6.0), [("B", 1.0, 1.1), ("AY", 0.2, 0.5)])
    r = summarise([a, b])
    assert r["closures"] == 2 and r["closure_recall"] == 0.5 and r["open_vowels"] == 2
    assert abs(r["contrast"] - np.median([0.5, 6.0]) / np.median([8.0, 6.0])) < 1e-9


def test_the_dev_copy_is_complete():
    clips = load_speech_dir(DEV)
    assert len(clips) == 41
    assert sum(p in ("M", "B", "P") for c in clips for p, _, _ in c.phones) == 110
    assert all(c.audio.dtype == np.float32 and c.audio.size > 8000 for c in clips)


@pytest.mark.slow
def test_shipped_model_floors_on_real_speech():
    from imitator.assets import default_model_dir

    row = evaluate_variant("shipped", default_model_dir(), load_speech_dir(DEV), [], threads=2)
    d = row["dev"]
    print(d)
    # floors a little under what the shipped model measures (docs/real_speech.md): a regression fails here
    assert d["closure_recall"] >= FLOORS["closure_recall"], d
    assert d["open_vowel_rate"] >= FLOORS["open_vowel_rate"], d
    assert d["contrast"] <= FLOORS["contrast"], d


# The shipped model measures 0.927 / 1.000 / 0.019 (benchmarks/results/real_speech.md; 0.900 before the heard
# bilabials were closed, runtime/guide.py); floors a little under.
FLOORS = {"closure_recall": 0.90, "open_vowel_rate": 0.95, "contrast": 0.06}
# With the correct transcript it measures 1.000 / 1.000 (docs/transcripts.md).
TEXT_FLOORS = {"closure_recall": 0.97, "open_vowel_rate": 0.95}


@pytest.mark.slow
def test_shipped_model_with_transcripts_floors_on_real_speech():
    from benchmarks.real_speech import evaluate_text
    from imitator.assets import default_model_dir

    t = evaluate_text(default_model_dir(), load_speech_dir(DEV), threads=2)
    d = t["with_transcript"]
    assert d["closure_recall"] >= TEXT_FLOORS["closure_recall"], d
    assert d["open_vowel_rate"] >= TEXT_FLOORS["open_vowel_rate"], d
    w = t["wrong_transcript"]
    # 205 of 205 wrong pairs are refused and 40 of 41 correct transcripts used (docs/transcripts.md)
    assert w["refused"] >= 0.98 * w["clips"] and w["refused_and_equal_to_audio_only"] == w["refused"], w
    assert t["correct_transcripts_used"] >= 39, t
