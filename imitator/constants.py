"""The project's fixed rates and the one frame-count formula, shared by training, the runtime, the
service and the corpus tools (numpy-free, so anything may import it)."""

from __future__ import annotations

SAMPLE_RATE = 16000  # Hz: every waveform inside Imitator (decoders resample to it)
FPS = 30  # motion frames per second (VOCASET at 30 fps, the corpus, every output)


def num_frames_for(num_samples: int, sample_rate: int = SAMPLE_RATE, fps: int = FPS) -> int:
    """Motion frames for an audio clip: T = round(S / sr * fps), at least 1 (the runtime contract)."""
    return max(1, int(round(num_samples / sample_rate * fps)))
