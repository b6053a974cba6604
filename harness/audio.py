"""Test audio shared by the tests and the benchmarks: a speech-like signal and 16-bit PCM WAV bytes."""

from __future__ import annotations

import io
import wave

import numpy as np

from imitator.constants import SAMPLE_RATE


def speech(seconds: float, seed: int = 0) -> np.ndarray:
    """Speech-like audio (voiced harmonics under a syllable-rate envelope): the model needs no real words here."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    env = 0.5 + 0.5 * np.sin(2 * np.pi * 3 * t)
    x = env * (np.sin(2 * np.pi * 150 * t) + 0.4 * np.sin(2 * np.pi * 450 * t)) + 0.02 * rng.standard_normal(t.size)
    return (0.4 * x).astype(np.float32)


def wav_bytes(x: np.ndarray, sr: int = SAMPLE_RATE) -> bytes:
    pcm = (np.clip(x, -1, 1) * 32767).astype("<i2")
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())
    return buf.getvalue()
