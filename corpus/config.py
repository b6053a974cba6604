"""Configuration of the corpus tools, kept apart from their code so the CLI reads the defaults cheaply."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from imitator.constants import FPS


@dataclass
class SynthConfig:
    """`imitator synth`: the synthetic talking-face corpus (corpus/synth.py)."""

    out: Path
    speakers: int = 24  # espeak/flite/festival speakers: 2/3 train, 1/6 val, 1/6 test (at least 2)
    sequences: int = 40  # per speaker
    seed: int = 0  # the same seed gives the same corpus
    workers: int = 2  # parallel worker processes
    fps: int = FPS
    # Kokoro neural voices, added after the speakers above (which stay exactly as they would be without
    # them, so the festival test speakers match a corpus made with kokoro_speakers=0): this many train
    # speakers on the training voices and kokoro_val_speakers on held-out voices.
    kokoro_speakers: int = 16
    kokoro_val_speakers: int = 2
    # Speaking rate of every training sequence: log-uniform in this range (the synthesisers' own rate
    # controls, so phone timings stay exact); (1, 1) keeps each speaker's base rate.
    train_rate_range: tuple[float, float] = (0.6, 1.5)
