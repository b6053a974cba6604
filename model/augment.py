"""Audio augmentation: what carries transfer from synthesised training speech to real voices
through real microphones (see reference-facts section 5: +11 points frame accuracy, +17 points
bilabial recall from this kind of augmentation).

Waveform level (numpy, per training example, `augment_example`):
  * speed 0.9-1.1 (tempo + pitch, like tape speed) with the motion, lip weights and phone
    labels resampled to the new duration, so audio and motion stay aligned;
  * synthetic reverb (exponentially decaying noise impulse response, RT60 0.1-0.6 s);
  * band limiting (Butterworth low-pass 3-7.5 kHz, high-pass 60-400 Hz: phone / laptop mics);
  * coloured noise (white / pink / brown) at 10-30 dB SNR;
  * gain -12..+6 dB (with clipping at full scale).
Spectrogram level (torch, inside MelEncoder during training, `SpecAugment`):
  * VTLP-style vocal-tract-length / formant warp: the mel axis is rescaled by 0.9-1.1;
  * frequency masking (up to 2 bands of up to 8 mel bins).
Not done: codec round-trips (MP3/Opus); they would need PyAV in the training loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import signal
from imitator.constants import SAMPLE_RATE, FPS


@dataclass
class AugmentConfig:
    p_speed: float = 0.5
    speed_range: tuple[float, float] = (0.9, 1.1)
    p_reverb: float = 0.3
    p_band: float = 0.3
    p_noise: float = 0.5
    snr_db: tuple[float, float] = (10.0, 30.0)
    p_gain: float = 0.5
    p_vtlp: float = 0.5
    vtlp_range: tuple[float, float] = (0.9, 1.1)
    p_freq_mask: float = 0.5
    freq_mask_bins: int = 8


def resample_time(x: np.ndarray, new_len: int) -> np.ndarray:
    """Linear resampling of axis 0 to new_len samples (endpoints aligned)."""
    n = x.shape[0]
    if new_len == n:
        return x
    pos = np.linspace(0, n - 1, new_len)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (pos - i0).reshape(-1, *([1] * (x.ndim - 1)))
    return (x[i0] * (1 - w) + x[i1] * w).astype(x.dtype)


def coloured_noise(n: int, beta: float, rng: np.random.Generator) -> np.ndarray:
    """Noise with power spectrum ~ 1/f^beta (0 white, 1 pink, 2 brown), unit RMS."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n)
    f[0] = f[1] if n > 1 else 1.0
    x = np.fft.irfft(spec / f ** (beta / 2), n)
    return (x / (np.sqrt(np.mean(x ** 2)) + 1e-12)).astype(np.float32)


def add_noise(audio: np.ndarray, snr_db: float, beta: float, rng) -> np.ndarray:
    p = np.mean(audio ** 2) + 1e-10
    return audio + coloured_noise(len(audio), beta, rng) * np.sqrt(p / 10 ** (snr_db / 10))


def reverb(audio: np.ndarray, rt60: float, wet: float, rng, sr: int = SAMPLE_RATE) -> np.ndarray:
    n = max(int(rt60 * sr), 16)
    t = np.arange(n) / sr
    ir = rng.standard_normal(n) * np.exp(-6.9 * t / rt60)
    ir[0] = 0.0
    ir = ir / (np.sqrt(np.sum(ir ** 2)) + 1e-12)
    rev = signal.fftconvolve(audio, ir)[: len(audio)]
    out = (1 - wet) * audio + wet * rev
    peak = np.max(np.abs(audio)) + 1e-9
    return (out * peak / (np.max(np.abs(out)) + 1e-9)).astype(np.float32)


def band_limit(audio: np.ndarray, low_cut: float | None, high_cut: float | None, sr: int = SAMPLE_RATE) -> np.ndarray:
    out = audio
    if high_cut is not None:
        out = signal.sosfilt(signal.butter(6, high_cut, "lowpass", fs=sr, output="sos"), out)
    if low_cut is not None:
        out = signal.sosfilt(signal.butter(2, low_cut, "highpass", fs=sr, output="sos"), out)
    return out.astype(np.float32)


def augment_waveform(audio: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig | None = None,
                     sr: int = SAMPLE_RATE) -> np.ndarray:
    """Everything except speed (which also changes the motion): reverb, band limit, noise, gain."""
    cfg = cfg or AugmentConfig()
    x = audio.astype(np.float32)
    if rng.random() < cfg.p_reverb:
        x = reverb(x, rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.6), rng, sr)
    if rng.random() < cfg.p_band:
        x = band_limit(x, rng.uniform(60, 400) if rng.random() < 0.7 else None,
                       rng.uniform(3000, 7500) if rng.random() < 0.7 else None, sr)
    if rng.random() < cfg.p_noise:
        x = add_noise(x, rng.uniform(*cfg.snr_db), float(rng.choice([0.0, 1.0, 2.0])), rng)
    if rng.random() < cfg.p_gain:
        x = x * 10 ** (rng.uniform(-12, 6) / 20)
    return np.clip(x, -1.0, 1.0).astype(np.float32)


def augment_example(ex: dict, rng: np.random.Generator, cfg: AugmentConfig | None = None,
                    sr: int = SAMPLE_RATE, fps: int = FPS) -> dict:
    """ex: {'audio' (S,), 'vertices' (T,V,3), 'lip_weights' (T,), 'phones' (T,) int, ...} -> augmented copy."""
    cfg = cfg or AugmentConfig()
    ex = dict(ex)
    if rng.random() < cfg.p_speed:
        r = rng.uniform(*cfg.speed_range)                      # r > 1: faster, shorter
        T = ex["vertices"].shape[0]
        T2 = max(2, int(round(T / r)))
        ex["vertices"] = resample_time(ex["vertices"], T2)
        ex["lip_weights"] = resample_time(ex["lip_weights"], T2)
        idx = np.clip(np.round(np.linspace(0, T - 1, T2)).astype(int), 0, T - 1)
        ex["phones"] = ex["phones"][idx]
        ex["audio"] = resample_time(ex["audio"], int(round(T2 * sr / fps)))
    ex["audio"] = augment_waveform(ex["audio"], rng, cfg, sr)
    return ex


class SpecAugment:
    """Training-time augmentation of normalised log-mel (B, n_mels, N): VTLP warp + frequency masks."""

    def __init__(self, cfg: AugmentConfig | None = None, seed: int = 0):
        self.cfg = cfg or AugmentConfig()
        self.gen = torch.Generator().manual_seed(seed)

    def _u(self, n, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(n, generator=self.gen)

    def __call__(self, mel: torch.Tensor) -> torch.Tensor:
        B, M, N = mel.shape
        c = self.cfg
        alpha = torch.where(self._u(B) < c.p_vtlp, self._u(B, *c.vtlp_range), torch.ones(B))
        src = (torch.arange(M, dtype=mel.dtype)[None, :] * alpha[:, None]).clamp(0, M - 1)   # (B,M)
        i0 = src.floor().long()
        i1 = (i0 + 1).clamp(max=M - 1)
        w = (src - i0).unsqueeze(-1)
        g0 = torch.gather(mel, 1, i0.unsqueeze(-1).expand(B, M, N))
        g1 = torch.gather(mel, 1, i1.unsqueeze(-1).expand(B, M, N))
        mel = g0 * (1 - w) + g1 * w
        keep = torch.ones(B, M, 1, dtype=mel.dtype)
        for _ in range(2):
            width = (self._u(B) * c.freq_mask_bins).long()
            start = (self._u(B) * (M - c.freq_mask_bins)).long()
            on = self._u(B) < c.p_freq_mask
            bins = torch.arange(M)[None, :]
            m = (bins >= start[:, None]) & (bins < (start + width)[:, None]) & on[:, None]
            keep = keep * (~m).unsqueeze(-1).to(mel.dtype)
        return mel * keep
