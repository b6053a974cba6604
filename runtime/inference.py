"""The runtime's one public interface: a clip in, an Animation out; or a stream, audio pushed in as it is
spoken and final frames out.

    rt = Runtime.load(model_dir)
    anim = rt.animate(audio, profile, AnimateOptions(text="..."))            # -> Animation
    session = rt.open_stream(profile, StreamOptions(lookahead_ms=300))    # -> StreamSession
    frames = session.push(pcm) + session.push(pcm) + session.finish()    # -> [FrameBlock, ...]

`Inference` and `StreamSession` are the typed Protocols callers depend on; `Runtime` implements them on one
`Animator` (runtime/animator.py), whose shared steps (encoder, viseme decoder with its rolling cache, motion
decoder, lip closures) make both the offline clip and each stream block, so the two cannot drift apart.
`profile` is a profile's exported directory, a `VersionedProfile`, or None for the generic style.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from .animation import Animation
from .animator import Animator, ProfileRef
from .living import FaceLayers, layers_on
from .streaming import AnimationStream, FrameBlock, StreamOptions, StreamTooLong

if TYPE_CHECKING:
    from imitator.face.emotion import EmotionKey
    from imitator.face.gestures import GestureConfig

    from .text_alignment import TextAlignment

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

# Animation.info key under which `animate` leaves the transcript's TextAlignment (used or not): the renderers
# need its phones and words, and the API reports its summary
ALIGNMENT_INFO = "transcript_alignment"


@dataclass(frozen=True)
class AnimateOptions:
    """text: the transcript, if known. It is force-aligned to the audio and, when it fits what the audio model
    hears, every m/b/p closes on its aligned phones (runtime/text_alignment.py); an unusable transcript raises
    runtime.text_alignment.TranscriptError before any work. progress: optional callable(stage, fraction), stage
    "encoder" | "decoder" | "motion"."""

    text: str | None = None
    progress: Callable[[str, float], None] | None = None
    # The living face (runtime/living.py, docs/gestures.md). gestures: blinks, gaze, brows and head motion timed to
    # the speech, deterministic under its seed; with a profile its measured non-verbal style (face/nonverbal.py)
    # replaces the generic one unless the config names a style. emotion: face.emotion.parse_emotion's keyframes.
    # None (the library default) and a disabled config / [] give today's speech-only animation, byte for byte;
    # the API and the CLI default to gestures on (seed 0) and a neutral emotion.
    gestures: GestureConfig | None = None
    emotion: list[EmotionKey] | None = None


@runtime_checkable
class StreamSession(Protocol):
    """One live stream. `push` takes float32 mono 16 kHz samples of any length and returns the frames they made
    final; `finish` ends the audio and returns the rest. Not thread-safe: one caller at a time."""

    @property
    def template(self) -> np.ndarray: ...  # (V,3) the style's neutral face

    @property
    def num_weights(self) -> int: ...  # K, columns of each block's `weights`

    def push(self, pcm: np.ndarray, /) -> list[FrameBlock]: ...

    def finish(self) -> list[FrameBlock]: ...


@runtime_checkable
class Inference(Protocol):
    """What serving code needs from the runtime (the service's Engine and the CLI's `animate` call only this)."""

    def animate(self, audio: np.ndarray, profile: ProfileRef, options: AnimateOptions, /) -> Animation: ...

    def open_stream(self, profile: ProfileRef, options: StreamOptions, /) -> StreamSession: ...


def text_alignment_of(anim: Animation) -> TextAlignment | None:
    """The transcript's alignment `animate` made (None without a transcript)."""
    return anim.info.get(ALIGNMENT_INFO)


class Runtime:
    """`Inference` on one Animator. Thread-safe: clips and streams may run in parallel (ORT sessions allow
    concurrent runs; each stream holds its own state)."""

    def __init__(self, animator: Animator, aligner: Any = None):
        self.animator = animator  # its profile cache (evict_profile, cached_profiles) and model facts
        self.layers = FaceLayers()  # the living face's gestures and emotion (runtime/living.py)
        # the transcript aligner (align(audio, text) -> TextAlignment): the caller's (the service runs it in worker
        # processes, service/alignment_pool.py), else a TranscriptAligner made on first use
        self._aligner: Any = aligner
        self._lock = threading.Lock()

    @property
    def fps(self) -> int:
        """Frames per second of every animation and stream."""
        return self.animator.fps

    @classmethod
    def load(cls, model_dir: Path, threads: int = 1, aligner: Any = None, **animator_options: Any) -> Runtime:
        return cls(Animator(model_dir, threads=threads, **animator_options), aligner=aligner)

    def animate(
        self, audio: np.ndarray, profile: ProfileRef = None, options: AnimateOptions | None = None
    ) -> Animation:
        """audio: float32 mono 16 kHz (runtime.audio.decode_audio), any length."""
        options = options if options is not None else AnimateOptions()
        if options.text is None:
            anim = self.animator.animate(audio, profile_dir=profile, progress=options.progress)
        else:
            from .text_alignment import animate_with_text

            anim, alignment = animate_with_text(
                self.animator,
                self._transcript_aligner(),
                audio,
                options.text,
                profile_dir=profile,
                progress=options.progress,
            )
            anim.info[ALIGNMENT_INFO] = alignment
        if not layers_on(options.gestures, options.emotion):
            return anim
        t0 = time.perf_counter()
        anim = self.layers.apply(anim, audio, options.gestures, options.emotion, profile)
        timings = anim.info.get("timings")
        if isinstance(timings, dict):
            timings["living_face_ms"] = (time.perf_counter() - t0) * 1e3
        return anim

    def open_stream(self, profile: ProfileRef = None, options: StreamOptions | None = None) -> AnimationStream:
        """A stream in `profile`'s style, fixed for its whole length. ModelFileMissing when the model directory
        lacks the streaming encoder; ValueError for a model that cannot stream."""
        return AnimationStream(self.animator, profile, options if options is not None else StreamOptions())

    def _transcript_aligner(self):
        with self._lock:
            if self._aligner is None:
                from .text_alignment import TranscriptAligner

                self._aligner = TranscriptAligner()
            return self._aligner


if TYPE_CHECKING:  # mypy checks that Runtime and AnimationStream implement the Protocols

    def _implements(rt: Runtime, st: AnimationStream) -> tuple[Inference, StreamSession]:
        return rt, st
