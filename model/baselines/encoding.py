"""The baselines' audio features, computed as Imitator computes its own (`Imitator.encode`): from the
waveform, or, with the frozen Whisper encoder, by the trainable adapter alone from the features cached
once per corpus (model/features.py), so a baseline trains at the adapter's cost per step."""

from __future__ import annotations

import torch


def encode(
    audio_encoder: torch.nn.Module,
    audio: torch.Tensor | None,
    num_frames: int,
    audio_lengths: torch.Tensor | None = None,
    features: torch.Tensor | None = None,
    feature_lengths: torch.Tensor | None = None,
) -> torch.Tensor:
    """(B,T,d) motion-rate features. `features` (B,N,384): cached frozen-Whisper features (the encoder
    itself is then never built); without them the encoder runs on `audio` (B,S)."""
    if features is None:
        return audio_encoder(audio, num_frames, audio_lengths)
    if not hasattr(audio_encoder, "adapt"):
        raise ValueError(f"cached encoder features need the Whisper encoder, not {type(audio_encoder).__name__}")
    return audio_encoder.adapt(features, num_frames, feature_lengths)
