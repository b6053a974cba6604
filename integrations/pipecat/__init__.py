"""Imitator in a Pipecat (pipecat-ai 1.14) voice-agent pipeline: `ImitatorAnimator` turns the TTS audio into
animation frames over `/v1/stream`. See docs/integrations.md."""

from .processor import ImitatorAnimationFrame, ImitatorAnimator

__all__ = ["ImitatorAnimator", "ImitatorAnimationFrame"]
