"""Whisper's log-mel front end in numpy (the runtime's; model/whisper.py has the torch twin).

Whisper was trained on exactly this input, so its features are only as good as the match:
80 Slaney-scale mel filters (librosa's construction, which made Whisper's mel_filters.npz), a
periodic Hann window of 400 samples, hop 160, reflect padding of n_fft/2 at both ends, the last
STFT frame dropped (n_frames = samples // 160), log10 of the power clamped at 1e-10, a floor 8
below the clip's maximum, and (x + 4) / 4. Matches openai-whisper to ~1e-5.

The floor depends on the maximum over the whole clip; `log_mel(..., floor_from=max)` lets the
runtime compute a long clip in pieces and still normalise it as one clip.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from imitator.constants import SAMPLE_RATE

N_FFT, HOP, N_MELS = 400, 160, 80
DYNAMIC_RANGE = 8.0  # log10 units kept below the clip's maximum


def _hz_to_mel(f):
    f = np.asarray(f, np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3.0, 1000.0, math.log(6.4) / 27.0
    return np.where(f >= min_log_hz, min_log_hz / f_sp + np.log(np.maximum(f, 1e-12) / min_log_hz) / logstep, f / f_sp)


def _mel_to_hz(m):
    m = np.asarray(m, np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3.0, 1000.0, math.log(6.4) / 27.0
    min_log_mel = min_log_hz / f_sp
    return np.where(m >= min_log_mel, min_log_hz * np.exp(logstep * (m - min_log_mel)), f_sp * m)


def mel_filterbank(sr: int = SAMPLE_RATE, n_fft: int = N_FFT, n_mels: int = N_MELS) -> np.ndarray:
    """Slaney-scale, area-normalised triangles (n_mels, n_fft//2+1) float32 (librosa.filters.mel defaults)."""
    fft_hz = np.linspace(0.0, sr / 2.0, n_fft // 2 + 1)
    edges = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(sr / 2.0), n_mels + 2))
    width = np.diff(edges)
    ramps = edges[:, None] - fft_hz[None, :]
    fb = np.maximum(0.0, np.minimum(-ramps[:-2] / width[:-1, None], ramps[2:] / width[1:, None]))
    fb *= (2.0 / (edges[2:] - edges[:-2]))[:, None]
    return fb.astype(np.float32)


_FILTERS = mel_filterbank()
_WINDOW = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(N_FFT) / N_FFT)
_WINDOW32 = _WINDOW.astype(np.float32)


def log10_mel(audio: np.ndarray, chunk_frames: int = 6000) -> np.ndarray:
    """(S,) 16 kHz -> log10 mel power (80, S // 160), before the floor and scaling. Computed in chunks of
    frames (bounded memory for 300 s clips), identical to one pass."""
    # float32 like openai-whisper's torch STFT; frames are strided views of the padded signal (no copy)
    x = np.asarray(audio, np.float32).reshape(-1)
    half = N_FFT // 2
    if x.size <= half:
        raise ValueError(f"audio too short for the Whisper front end ({x.size} samples; need > {half})")
    xp = np.pad(x, (half, half), mode="reflect")
    n = x.size // HOP  # frames kept (the last STFT frame is dropped)
    frames = np.lib.stride_tricks.sliding_window_view(xp, N_FFT)[::HOP][:n]
    out = np.empty((N_MELS, n), np.float32)
    for f0 in range(0, n, chunk_frames):
        f1 = min(n, f0 + chunk_frames)
        out[:, f0:f1] = log10_frames(frames[f0:f1])
    return out


def log10_frames(frames: np.ndarray) -> np.ndarray:
    """(n, N_FFT) windows of the padded signal -> log10 mel power (80, n) (the streaming path computes
    frames as their samples arrive; runtime/streaming.py)."""
    # scipy's rfft keeps float32 (numpy 1.x's computes in float64): 3x faster, within 2e-6 log10 units
    spec = scipy.fft.rfft(frames * _WINDOW32, axis=-1)
    power = spec.real**2 + spec.imag**2
    return np.log10(np.maximum(_FILTERS @ power.T, 1e-10))


def normalise(log_spec: np.ndarray, clip_max: float | None = None) -> np.ndarray:
    """Whisper's floor at (clip max - 8) and (x + 4) / 4; `clip_max` defaults to this array's maximum."""
    m = float(log_spec.max()) if clip_max is None else float(clip_max)
    return ((np.maximum(log_spec, m - DYNAMIC_RANGE) + 4.0) / 4.0).astype(np.float32)


def log_mel(audio: np.ndarray) -> np.ndarray:
    """(S,) 16 kHz float -> Whisper's input (80, S // 160) float32."""
    return normalise(log10_mel(audio))
