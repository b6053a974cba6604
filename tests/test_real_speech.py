"""The real-speech benchmark's definitions (hand-made curves), and the shipped model's floors on the 41
real Common Voice dev clips (tests/data/real_speech_dev, CC0): lips close at m/b/p and open at open vowels
for real voices, through the runtime a user gets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import (
    evaluate_variant,
    false_closures,
    load_speech_dir,
    load_split,
    near_miss_transcripts,
    score_clip,
    summarise,
)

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


def test_false_closures_count_closed_speech_frames_away_from_any_bilabial():
    gap = np.full(60, 10.0)  # p95 10 mm -> closed means <= 1.2 mm
    gap[[10, 31, 45]] = 0.5  # t = 0.333 s (speech, far), 1.033 s (inside the M), 1.5 s (silence)
    gap[40] = 0.5  # t = 1.333 s: speech, 133 ms after the M's end (>= 60 ms): false
    gap[34] = 0.5  # t = 1.133 s: 33 ms after the M's end: near it, not false
    phones = [("AA", 0.0, 1.0), ("M", 1.0, 1.1), ("IY", 1.1, 1.4), ("SIL", 1.4, 2.0)]
    closed, frames = false_closures(gap, phones)
    assert closed == 2  # frames 10 and 40
    assert frames == 29 + 7  # speech frames at least 60 ms from the M: t < 0.94 s (0-28), 1.16 s < t < 1.4 s (35-41)


def test_near_miss_transcripts_are_seeded_and_stay_near():
    text = "The edge runs three miles north from the Cowper Stone to Stanage End."
    nm = near_miss_transcripts("common_voice_en_19552037", text)
    assert nm == near_miss_transcripts("common_voice_en_19552037", text)  # fixed by the clip's name
    assert set(nm) == {"one word wrong", "a word missing", "numbers as digits"}
    words = text.split()
    wrong, missing = nm["one word wrong"].split(), nm["a word missing"].split()
    assert len(wrong) == len(words) and sum(a != b for a, b in zip(wrong, words, strict=True)) == 1
    assert len(missing) == len(words) - 1 and all(w in words for w in missing)
    assert nm["numbers as digits"] == text.replace("three", "3")
    assert near_miss_transcripts("c", "He was first hired, twenty one times.")["numbers as digits"] == (
        "He was 1st hired, 21 times."
    )
    assert near_miss_transcripts("c", "Ruth is upset.") == {}  # too short to miss a word, and no numbers


def test_the_dev_copy_is_complete():
    clips = load_speech_dir(DEV)
    assert len(clips) == 41
    assert sum(p in ("M", "B", "P") for c in clips for p, _, _ in c.phones) == 110
    assert all(c.audio.dtype == np.float32 and c.audio.size > 8000 for c in clips)
    split = load_split(DEV)  # the fixed tune / confirm halves, the same as ../shared/real-speech-dev/split.json
    assert sorted(split) == sorted(c.name for c in clips)
    for half in ("tune", "confirm"):
        mbp = sum(p in ("M", "B", "P") for c in clips if split[c.name] == half for p, _, _ in c.phones)
        assert mbp == 55, (half, mbp)


@pytest.mark.slow
def test_shipped_model_floors_on_real_speech():
    from imitator.assets import default_model_dir

    row = evaluate_variant("shipped", default_model_dir(), load_speech_dir(DEV), [], threads=2, split=load_split(DEV))
    print(row["halves"])
    # floors a little under what the shipped model measures on each half (benchmarks/results/real_speech.md):
    # a regression on either half fails here
    for half, floor in FLOORS.items():
        d = row["halves"][half]
        assert d["closure_recall"] >= floor["closure_recall"], (half, d)
        assert d["open_vowel_rate"] >= floor["open_vowel_rate"], (half, d)
        assert d["contrast"] <= floor["contrast"], (half, d)
        assert d["false_closure_frames"] <= floor["false_closure_frames"], (half, d)


# The shipped model measures closure recall 0.909 / 0.945 / 0.927 (tune / confirm / whole), open-vowel rate 1.000,
# contrast 0.019, and 26 / 26 / 52 false-closure frames (benchmarks/results/real_speech.md); floors a little under.
FLOORS = {
    "tune": {"closure_recall": 0.89, "open_vowel_rate": 0.95, "contrast": 0.06, "false_closure_frames": 30},
    "confirm": {"closure_recall": 0.92, "open_vowel_rate": 0.95, "contrast": 0.06, "false_closure_frames": 30},
    "whole": {"closure_recall": 0.91, "open_vowel_rate": 0.95, "contrast": 0.06, "false_closure_frames": 56},
}
# With the correct transcript it measures 1.000 / 1.000 on both halves (docs/transcripts.md).
TEXT_FLOORS = {"closure_recall": 0.98, "open_vowel_rate": 0.95}


@pytest.mark.slow
def test_shipped_model_with_transcripts_floors_on_real_speech():
    from benchmarks.real_speech import evaluate_text
    from imitator.assets import default_model_dir

    t = evaluate_text(default_model_dir(), load_speech_dir(DEV), threads=2, split=load_split(DEV))
    for half in ("tune", "confirm"):
        d = t["with_transcript"][half]
        assert d["closure_recall"] >= TEXT_FLOORS["closure_recall"], (half, d)
        assert d["open_vowel_rate"] >= TEXT_FLOORS["open_vowel_rate"], (half, d)
        w = t["wrong_transcript"][half]
        # every wrong pair refused, each returning exactly the audio-only animation (docs/transcripts.md)
        assert w["refused"] == w["pairs"] and w["refused_and_equal_to_audio_only"] == w["refused"], (half, w)
        # all 41 correct transcripts are used; at most 1 in 40 may be refused
        c = t["correct_transcripts"][half]
        assert c["refused"] <= max(1, c["clips"] // 40), (half, c)
    near = t["near_miss"]
    for kind, least in NEAR_MISS_FLOORS.items():
        got = near[kind]["whole"]
        assert got["used"] >= least * got["clips"], (kind, got)


# Near misses used (whole set): one word wrong 36 of 38, a word missing 37 of 38, numbers as digits 3 of 3.
NEAR_MISS_FLOORS = {"one word wrong": 0.9, "a word missing": 0.9, "numbers as digits": 1.0}


@pytest.mark.slow
def test_a_near_miss_transcript_is_used():
    """A script with one word left out ("We be used to this." for "We should be used to this.") still guides the
    lips: it is used, and every m/b/p of the clip closes."""
    from imitator.assets import default_model_dir
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.text_alignment import TranscriptAligner, animate_with_text

    c = next(c for c in load_speech_dir(DEV) if c.name == NEAR_MISS_CLIP)
    text = near_miss_transcripts(c.name, c.meta["text"])["a word missing"]
    assert text == "We be used to this."
    anim = Animator(default_model_dir(), threads=2)
    got, al = animate_with_text(anim, TranscriptAligner(), c.audio, text)
    assert al.used, al.reason
    assert got.info["text_alignment"]["used"] is True
    s = score_clip(c.name, lip_distance(got.vertices, got.inner_lip_pair) * 1000.0, c.phones)
    assert s.closures >= 1 and s.closures_hit == s.closures, s


NEAR_MISS_CLIP = "common_voice_en_22796563"  # "We should be used to this." (confirm half)
