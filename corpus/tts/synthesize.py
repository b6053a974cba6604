"""``synthesize(text, voice)``: dispatch to a synthesiser family, resample to 16 kHz, normalise.

Steps: the family backend (``espeak`` / ``festival`` / ``flite``) returns audio at its native rate with
exact phone times; the audio is resampled to 16 kHz with ``scipy.signal.resample_poly`` (times in seconds
are unchanged; the last phone is re-ended at the exact new duration); if the backend could not apply
``voice.pitch`` natively (festival's HTS voice, flite's rms), :func:`pitch_shift` is applied; finally the
audio is peak-normalised to 0.9.

:func:`pitch_shift` keeps timing: resample by 2**(-st/12) (pitch and formants move by st semitones, the
signal gets shorter), then WSOLA time-stretch back to the exact original length.  WSOLA frames follow a
linear time map with at most +-8 ms local deviation, so phone times stay valid.  It is deterministic.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from scipy.signal import resample_poly

from imitator.constants import SAMPLE_RATE
from imitator.corpus.tts.voice import TTSError, Utterance, Voice

PEAK = 0.9

__all__ = ["synthesize", "base_voices", "pitch_shift", "wsola_stretch", "resample", "TTSError"]


def _backend(family: str):
    if family == "espeak":
        from imitator.corpus.tts import espeak as m
    elif family == "festival":
        from imitator.corpus.tts import festival as m
    elif family == "flite":
        from imitator.corpus.tts import flite as m
    elif family == "kokoro":
        from imitator.corpus.tts import kokoro as m
    else:
        raise TTSError(f"unknown TTS family {family!r}")
    return m


def resample(x: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    if sr_in == sr_out:
        return x.astype(np.float32, copy=True)
    f = Fraction(sr_out, sr_in)
    return resample_poly(x.astype(np.float64), f.numerator, f.denominator).astype(np.float32)


def wsola_stretch(x: np.ndarray, out_len: int, frame: int = 512, tol: int = 128) -> np.ndarray:
    """Waveform-similarity overlap-add time stretch of ``x`` to exactly ``out_len`` samples."""
    x = np.asarray(x, np.float64)
    if len(x) == 0 or out_len <= 0:
        return np.zeros(max(out_len, 0), np.float32)
    alpha = out_len / len(x)
    hs = frame // 2
    win = np.hanning(frame + 2)[1:-1]
    pad = frame + tol + hs
    xp = np.pad(x, (pad, pad))
    n_frames = int(np.ceil(out_len / hs)) + 1
    y = np.zeros(n_frames * hs + frame)
    wsum = np.zeros_like(y)
    prev = None
    for m in range(n_frames):
        ideal = int(round((m * hs + frame / 2) / alpha - frame / 2)) + pad
        ideal = min(max(ideal, tol), len(xp) - frame - tol - 1)
        if prev is None:
            pos = ideal
        else:
            nat = prev + hs
            target = xp[nat : nat + frame]
            region = xp[ideal - tol : ideal + tol + frame]
            if np.dot(target, target) < 1e-12:
                pos = ideal
            else:
                corr = np.correlate(region, target, mode="valid")
                pos = ideal - tol + int(np.argmax(corr))
        y[m * hs : m * hs + frame] += xp[pos : pos + frame] * win
        wsum[m * hs : m * hs + frame] += win
        prev = pos
    y = y / np.maximum(wsum, 1e-3)
    return y[:out_len].astype(np.float32)


def pitch_shift(x: np.ndarray, sr: int, semitones: float) -> np.ndarray:
    """Shift pitch by ``semitones`` keeping the length and the time axis (see module docstring)."""
    if semitones == 0 or len(x) == 0:
        return x.astype(np.float32, copy=True)
    k = 2.0 ** (semitones / 12.0)
    f = Fraction(1.0 / k).limit_denominator(256)
    shorter = resample_poly(np.asarray(x, np.float64), f.numerator, f.denominator)
    return wsola_stretch(shorter, len(x))


def synthesize(text: str, voice: Voice) -> Utterance:
    """Synthesise ``text`` with ``voice``: 16 kHz float32 audio with exact contiguous ARPAbet phone times."""
    if not text or not text.strip():
        raise ValueError("synthesize: empty text")
    raw = _backend(voice.family).synth(text, voice)
    audio = resample(raw.audio, raw.sample_rate, SAMPLE_RATE)
    if not raw.pitch_applied and voice.pitch != 0.0:
        audio = pitch_shift(audio, SAMPLE_RATE, voice.pitch)
    peak = float(np.max(np.abs(audio))) if audio.size else 0.0
    if peak <= 1e-6:
        raise TTSError(f"{voice.family}: silent output for {text!r} (voice {voice.name})")
    audio = (audio * (PEAK / peak)).astype(np.float32)
    total = len(audio) / SAMPLE_RATE
    times = np.asarray(raw.phone_times, np.float64).copy()
    phones = list(raw.phones)
    times = np.minimum(times, total)
    keep = times[:, 1] > times[:, 0]
    keep[-1] = True
    times, phones = times[keep], [p for p, k in zip(phones, keep, strict=True) if k]
    times[1:, 0] = times[:-1, 1]
    times[0, 0] = 0.0
    times[-1, 1] = total
    return Utterance(audio=audio, phones=phones, phone_times=times, timing=raw.timing)


def base_voices() -> list[Voice]:
    """Every base voice (rate 1, pitch 0) available on this machine, per family."""
    out: list[Voice] = []
    for fam in ("espeak", "festival", "flite", "kokoro"):
        try:
            names = _backend(fam).voices()
        except Exception:  # a missing synthesiser contributes no voices
            names = []
        out += [Voice(fam, n) for n in names]
    return out
