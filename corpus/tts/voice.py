"""Voice and Utterance: the TTS contract (docs/contracts.md, section TTS)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imitator.constants import SAMPLE_RATE

FAMILIES = ("espeak", "festival", "flite", "kokoro")


@dataclass(frozen=True)
class Voice:
    """One synthetic speaker's voice configuration."""

    family: str  # "espeak" | "festival" | "flite" | "kokoro"
    name: str  # e.g. "en-us+m3", "kal_diphone", "slt"
    rate: float = 1.0  # speaking-rate factor (1.0 = synthesiser default; >1 is faster)
    pitch: float = 0.0  # pitch shift in semitones

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown TTS family {self.family!r}; expected one of {FAMILIES}")
        if not (0.3 <= float(self.rate) <= 3.0):
            raise ValueError(f"rate {self.rate} out of range [0.3, 3.0]")
        if abs(float(self.pitch)) > 12:
            raise ValueError(f"pitch shift {self.pitch} semitones out of range [-12, 12]")

    @property
    def id(self) -> str:
        return f"{self.family}:{self.name}:r{self.rate:.2f}:p{self.pitch:+.1f}"

    @classmethod
    def from_id(cls, voice_id: str) -> Voice:
        family, rest = voice_id.split(":", 1)
        name, r, p = rest.rsplit(":", 2)
        if not (r.startswith("r") and p.startswith("p")):
            raise ValueError(f"malformed voice id {voice_id!r}")
        return cls(family, name, float(r[1:]), float(p[1:]))


@dataclass
class Utterance:
    audio: np.ndarray  # float32 mono, 16 kHz, peak-normalised to ~0.9
    phones: list[str]  # ARPAbet, 'sil' for silence
    phone_times: np.ndarray  # (N,2) seconds, contiguous, covering the whole audio
    timing: str = "synthesiser"  # where phone_times come from: "synthesiser" | "pocketsphinx" | "kokoro-shifted"

    @property
    def duration(self) -> float:
        return len(self.audio) / SAMPLE_RATE


class TTSError(RuntimeError):
    """A synthesiser failed; the message names the synthesiser."""


@dataclass
class RawSynthesis:
    """What a family backend returns before resampling / normalisation (native sample rate)."""

    audio: np.ndarray  # float32 mono at sample_rate
    sample_rate: int
    phones: list[str]  # ARPAbet
    phone_times: np.ndarray  # (N,2) s, contiguous, covering audio
    pitch_applied: bool  # True when the backend applied voice.pitch natively
    timing: str = "synthesiser"  # see Utterance.timing


def intervals_from_ends(phones: list[str], ends: list[float], total: float) -> tuple[list[str], np.ndarray]:
    """Contiguous (N,2) intervals from segment end times; the last phone is stretched (or a 'sil' added)
    so the intervals cover exactly [0, total]. Consecutive 'sil' are merged; zero-length phones dropped."""
    out_p: list[str] = []
    out_t: list[list[float]] = []
    start = 0.0
    for p, e in zip(phones, ends, strict=True):
        e = min(float(e), total)
        if e <= start + 1e-9:
            continue
        if out_p and p == "sil" and out_p[-1] == "sil":
            out_t[-1][1] = e
        else:
            out_p.append(p)
            out_t.append([start, e])
        start = e
    if total - start > 1e-9:
        if out_p and (out_p[-1] == "sil" or total - start < 0.005):
            out_t[-1][1] = total
        else:
            out_p.append("sil")
            out_t.append([start, total])
    if not out_p:
        out_p, out_t = ["sil"], [[0.0, total]]
    out_t[-1][1] = total
    return out_p, np.asarray(out_t, dtype=np.float64).reshape(-1, 2)
