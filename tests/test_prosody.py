"""Prosody per frame: YIN F0 on known tones, pauses where the aligner put silence, accents on an F0 rise, and a
stream in chunks finding exactly what the whole clip gives."""

import json
from pathlib import Path

import numpy as np

from imitator.face.prosody import ProsodyStream, analyse
from imitator.runtime.audio import decode_audio

DEV = Path(__file__).resolve().parent / "data" / "real_speech_dev"
SR = 16000


def tone(f0_hz, seconds=None):
    """A harmonic tone following the F0 contour `f0_hz` (per sample, or a constant over `seconds`)."""
    f = np.full(int(seconds * SR), float(f0_hz)) if seconds is not None else np.asarray(f0_hz, float)
    ph = 2 * np.pi * np.cumsum(f) / SR
    return (0.3 * sum(np.sin(k * ph) / k for k in range(1, 6))).astype(np.float32)


def test_yin_finds_the_pitch_of_tones_and_no_pitch_in_silence():
    for f in (90.0, 150.0, 240.0):
        a = np.concatenate([np.zeros(SR // 2, np.float32), tone(f, 1.0), np.zeros(SR // 2, np.float32)])
        p = analyse(a, 30)
        mid = p.f0[20:40]
        assert np.isfinite(mid).all() and np.abs(mid / f - 1).max() < 0.01, (f, mid)
        assert not p.voiced[:10].any() and not p.voiced[-10:].any()


def test_pauses_fall_where_the_aligner_put_silence():
    hits, total = 0, 0
    for clip in sorted(DEV.glob("*.json"))[:8]:
        phones = json.loads(clip.read_text())["phones"]
        a = decode_audio(clip.with_suffix(".wav"), max_seconds=None)
        p = analyse(a, 30)
        sil = np.zeros(p.num_frames, bool)
        for ph, s, e in phones:
            if ph == "SIL":
                sil[int(s * 30) : int(np.ceil(e * 30))] = True
        for s, e in p.pauses():
            total += 1
            hits += sil[s:e].mean() > 0.7
        assert p.pauses(), clip.name  # every clip starts or ends with a silence of >= 150 ms
    assert hits / total >= 0.8, (hits, total)


def test_an_f0_rise_is_an_accent():
    f = np.concatenate(
        [np.full(SR, 120.0), np.linspace(120, 170, SR // 5), np.linspace(170, 115, SR // 2), np.full(SR, 115.0)]
    )
    p = analyse(tone(f), 30)
    acc = p.frames("accent")
    assert len(acc) >= 1 and np.min(np.abs(acc - 36)) <= 4, acc  # the peak is at 1.2 s = frame 36
    assert all(e.known_at - e.frame <= 5 for e in p.events)


def test_a_stream_in_chunks_gives_the_clips_prosody():
    a = np.concatenate([decode_audio(c, max_seconds=None) for c in sorted(DEV.glob("*.wav"))[:4]])
    T = int(len(a) * 30 / SR)
    whole = analyse(a, 30, T)
    s = ProsodyStream(30)
    for k in range(0, len(a), 1234):
        s.push(a[k : k + 1234])
    s.finish(T)
    part = s.prosody()
    assert part.num_frames == T
    assert np.array_equal(part.energy_db, whole.energy_db) and np.array_equal(part.f0, whole.f0, equal_nan=True)
    assert part.events == whole.events and len(whole.events) > 20
    again = analyse(a, 30, T)
    assert again.events == whole.events and np.array_equal(again.f0_st, whole.f0_st, equal_nan=True)


def test_a_long_stream_keeps_only_the_audio_its_next_frames_read():
    a = np.concatenate([decode_audio(c, max_seconds=None) for c in sorted(DEV.glob("*.wav"))[:6]])
    T = int(len(a) * 30 / SR)
    s = ProsodyStream(30)
    longest = 0
    for k in range(0, len(a), 1600):  # 100 ms chunks
        s.push(a[k : k + 1600])
        longest = max(longest, len(s.audio))
    s.finish(T)
    assert len(a) > 20 * SR and longest < 2 * SR and s.base > len(a) - 2 * SR
    whole = analyse(a, 30, T)
    part = s.prosody()
    assert np.array_equal(part.f0, whole.f0, equal_nan=True) and part.events == whole.events
