"""Configuration of the baseline decoders (the audio encoder is configured by `ModelConfig`)."""

from __future__ import annotations

from dataclasses import dataclass

from imitator.model.config_io import JsonConfig

KINDS = ("faceformer", "voca")


@dataclass
class BaselineConfig(JsonConfig):
    kind: str = "faceformer"  # "faceformer" | "voca"
    # FaceFormer (d, heads, ff and dropout come from ModelConfig: d 64, 4 heads, ff 128 = 2d, dropout 0.1)
    period: int = 30  # periodic positional encoding and ALiBi period (FaceFormer: 30 on VOCASET)
    # VOCA
    window: int = 16  # audio-feature frames around each motion frame (t-8 .. t+7)
    voca_channels: tuple[int, ...] = (32, 32, 64, 64)  # Conv1d(k3, stride 2) over the window: 16 -> 8 -> 4 -> 2 -> 1
    voca_fc: int = 128  # fc1 (tanh), as in VOCA
    voca_bottleneck: int = 50  # fc2 (linear), VOCA's 50-d expression space, then the vertex decoder

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown baseline kind {self.kind!r} (expected one of {KINDS})")
        self.voca_channels = tuple(self.voca_channels)
