"""The serving runtime (numpy + onnxruntime, no torch). Its public interface is runtime/inference.py:
`Runtime.load(model_dir)`, then `animate(audio, profile, AnimateOptions)` or `open_stream(profile, StreamOptions)`."""

from .inference import (
    AnimateOptions,
    Animation,
    FrameBlock,
    Inference,
    ProfileRef,
    Runtime,
    StreamOptions,
    StreamSession,
    StreamTooLong,
    text_alignment_of,
)

__all__ = [
    "AnimateOptions",
    "Animation",
    "FrameBlock",
    "Inference",
    "ProfileRef",
    "Runtime",
    "StreamOptions",
    "StreamSession",
    "StreamTooLong",
    "text_alignment_of",
]
