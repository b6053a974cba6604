"""Configuration of the corpus tools, kept apart from their code so the CLI reads the defaults cheaply."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from imitator.constants import FPS


@dataclass
class SynthConfig:
    """`imitator synth`: the synthetic talking-face corpus (corpus/synth.py)."""
    out: Path
    speakers: int = 24      # split 2/3 train, 1/6 val, 1/6 test; at least 2 (one train, one test)
    sequences: int = 40     # per speaker
    seed: int = 0           # the same seed gives the same corpus
    workers: int = 2        # parallel worker processes
    fps: int = FPS
