"""The inference side of the service: the exported model behind runtime.inference.Runtime (numpy +
onnxruntime only), what of its work may run at once, and a request's upload turned into output bytes.

Admission is one path for both kinds of work (`Admission`), with a bound of its own for each:

* an animation (POST /v1/animations) holds one of IMITATOR_MAX_CONCURRENT_ANIMATIONS slots while it computes,
  seconds to minutes; a request waits up to `wait_s` for one, then gets 503 `busy`;
* a stream (GET /v1/stream) holds one of IMITATOR_MAX_STREAMS slots for its whole life, which is mostly spent
  waiting for audio spoken in real time, a few milliseconds of compute per block. Sharing the animations'
  slots would let one long stream shut out every upload (or a few uploads starve every stream's next
  block), so a stream counts against its own bound and is refused at once when it is full (nothing queues:
  a live caller cannot wait), with its compute in the stream pool (service/streams.py).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from imitator.constants import FPS, SAMPLE_RATE

from .problems import ProblemError

if TYPE_CHECKING:
    from imitator.face.emotion import EmotionKey
    from imitator.face.gestures import GestureConfig
    from imitator.runtime.animation import Animation
    from imitator.runtime.animator import Animator, ProfileRef
    from imitator.runtime.inference import Runtime
    from imitator.runtime.streaming import AnimationStream, StreamOptions
    from imitator.runtime.text_alignment import TextAlignment

log = logging.getLogger("imitator.service")

MAX_TEXT_CHARS = 5000


class Busy(ProblemError):
    """No slot for this work now: 503 with Retry-After (a stream turns it into its `busy` close)."""

    def __init__(self, detail: str):
        super().__init__(503, "busy", detail, headers={"Retry-After": "5"})


class Admission:
    """Bounded slots for animations and, separately, for streams (the module docstring says why two bounds).
    `on_streams(n)` hears the running stream count (the metrics gauge)."""

    def __init__(self, max_animations: int, max_streams: int, on_streams: Callable[[int], None] | None = None):
        self.max_animations, self.max_streams = int(max_animations), int(max_streams)
        self._animations = threading.BoundedSemaphore(self.max_animations)
        self._lock = threading.Lock()
        self._streams = 0
        self._on_streams = on_streams

    @contextmanager
    def animation(self, wait_s: float) -> Iterator[None]:
        if not self._animations.acquire(timeout=wait_s):
            raise Busy("all inference slots are busy; retry shortly")
        try:
            yield
        finally:
            self._animations.release()

    def stream(self) -> StreamSlot:
        """A slot for one stream, held until its `release()` (a stream spans many awaits, so not a `with`
        block); Busy at once when every slot is taken."""
        with self._lock:
            if self._streams >= self.max_streams:
                raise Busy(f"{self._streams} streams are running, the most this server takes; retry shortly")
            self._streams += 1
            n = self._streams
        self._streams_changed(n)
        return StreamSlot(self)

    def _release_stream(self) -> None:
        with self._lock:
            self._streams -= 1
            n = self._streams
        self._streams_changed(n)

    @property
    def streams_active(self) -> int:
        return self._streams

    def _streams_changed(self, n: int) -> None:
        if self._on_streams is not None:
            self._on_streams(n)


class StreamSlot:
    """One admitted stream; `release()` gives the slot back (once, however often it is called)."""

    def __init__(self, admission: Admission):
        self._admission: Admission | None = admission

    def release(self) -> None:
        admission, self._admission = self._admission, None
        if admission is not None:
            admission._release_stream()


@dataclass(frozen=True)
class AnimationRequest:
    """POST /v1/animations once its form is parsed: the audio file's bytes and what to make of them."""

    audio: bytes
    profile: ProfileRef = None
    format: str = "glb"  # runtime.outputs.FORMATS
    targets: str = "basis"  # glb morph targets: basis | arkit
    text: str | None = None  # the transcript, if known
    # the living face (runtime/living.py); None: speech only. The API route always sends its parsed fields
    # (default: gestures on, seed 0; neutral emotion)
    gestures: GestureConfig | None = None
    emotion: list[EmotionKey] | None = None
    character: bytes | None = None  # the user's character GLB (routes/characters.py): the output is it, animated
    compress: bool = False  # glb: KHR_mesh_quantization (runtime/compress.py)


@dataclass(frozen=True)
class RenderedAnimation:
    data: bytes  # the file in the requested format
    frames: int
    fps: int
    audio_seconds: float  # of the decoded audio
    alignment: TextAlignment | None  # the transcript's, when one was sent (used or not)
    animate_s: float  # waiting for a slot plus animating (not decoding or rendering)
    living_face: dict | None = None  # what the gesture/emotion layers did (runtime/living.py), None: speech only


class Engine:
    def __init__(
        self,
        model_dir: Path,
        threads: int = 1,
        max_concurrent: int = 1,
        run_dir: Path | None = None,
        max_streams: int = 64,
        on_streams: Callable[[int], None] | None = None,
        aligner: Any = None,
    ):
        self.aligner = aligner  # transcript alignment (service/alignment_pool.py); None: the runtime's own
        self.model_dir = Path(model_dir)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.threads = threads
        self.runtime: Runtime | None = None
        self.num_vertices: int | None = None
        self.fps = FPS
        self.model_version: str | None = None
        self.error: str | None = None
        self.admission = Admission(max_concurrent, max_streams, on_streams)
        from imitator.runtime.blendshapes import ArkitSolver

        self.arkit_solver = ArkitSolver()  # caches the ARKit targets per template

    @property
    def ready(self) -> bool:
        return self.runtime is not None

    @property
    def animator(self) -> Animator | None:
        """The runtime's Animator: its profile-decoder cache (evict_profile) and model facts."""
        return self.runtime.animator if self.runtime is not None else None

    def load(self) -> None:
        try:
            if not (self.model_dir / "metadata.json").exists():
                raise FileNotFoundError(
                    f"no exported model at {self.model_dir} (metadata.json missing); "
                    "set IMITATOR_MODEL_DIR or run `imitator export`"
                )
            meta = json.loads((self.model_dir / "metadata.json").read_text())
            self.fps = int(meta.get("fps", 30))
            self.model_version = str(meta.get("model_version", "unknown"))
            from imitator.face.topology import Topology

            self.num_vertices = Topology.load(self.model_dir / "topology.npz").num_vertices
        except Exception as e:
            self.runtime, self.num_vertices = None, None
            self.error = f"{type(e).__name__}: {e}"
            log.error("model not loaded: %s", self.error)
            return
        try:
            from imitator.runtime.inference import Runtime

            self.runtime = Runtime.load(self.model_dir, threads=self.threads, aligner=self.aligner)
            self.error = None
            log.info("model %s loaded from %s (%d vertices)", self.model_version, self.model_dir, self.num_vertices)
        except Exception as e:  # the API still starts; /readyz says why it is not ready
            self.runtime = None
            self.error = f"{type(e).__name__}: {e}"
            log.error("model not loaded: %s", self.error)

    @property
    def enrolment_available(self) -> bool:
        """Adaptation needs the training run (torch checkpoint) the exported model came from."""
        return self.run_dir is not None and (self.run_dir / "config.json").exists()

    def require_enrolment(self) -> int:
        """Enrolment validation needs the model's vertex count; the worker needs the training run."""
        if self.num_vertices is None:
            raise ProblemError(
                503, "model-not-loaded", f"the model is not loaded: {self.error}", headers={"Retry-After": "30"}
            )
        if not self.enrolment_available:
            raise ProblemError(
                503,
                "enrolment-unavailable",
                f"enrolment is not available: no training run at {self.run_dir} "
                "(set IMITATOR_RUN_DIR to the run the model was exported from)",
            )
        return self.num_vertices

    def require_ready(self) -> Runtime:
        if self.runtime is None:
            raise ProblemError(
                503,
                "model-not-loaded",
                f"the animation model is not loaded: {self.error}",
                headers={"Retry-After": "30"},
            )
        return self.runtime

    # -- offline animations ----------------------------------------------------------------------
    def render(self, request: AnimationRequest, max_seconds: float, wait_s: float = 120.0) -> RenderedAnimation:
        """The request's output file: decode (4xx for unusable audio), animate in an admitted slot, render."""
        from .validation import decode_audio_checked

        if request.text is not None and len(request.text) > MAX_TEXT_CHARS:  # before the audio is decoded
            raise ProblemError(
                422,
                "invalid-text",
                f"text: the transcript has {len(request.text)} characters; at most {MAX_TEXT_CHARS} are accepted",
                "Unusable transcript",
            )
        samples = decode_audio_checked(request.audio, max_seconds)
        self.require_ready()
        t0 = time.perf_counter()
        anim, alignment = self.animate(
            samples, request.profile, wait_s, text=request.text, gestures=request.gestures, emotion=request.emotion
        )
        animate_s = time.perf_counter() - t0
        from imitator.runtime.outputs import FormatUnavailable, render

        try:
            if request.character is not None:
                from imitator.runtime.character import render_character

                data = render_character(request.character, anim, self.arkit_solver)
            else:
                data = render(request.format, anim, alignment, self.arkit_solver, request.targets, request.compress)
        except FormatUnavailable as e:
            raise ProblemError(422, "format-unavailable", str(e), "Format unavailable for this model") from None
        return RenderedAnimation(
            data=data,
            frames=int(anim.vertices.shape[0]),
            fps=int(anim.fps),
            audio_seconds=samples.size / SAMPLE_RATE,
            alignment=alignment,
            animate_s=animate_s,
            living_face=anim.info.get("living_face"),
        )

    def animate(
        self,
        audio: np.ndarray,
        profile_dir: ProfileRef,
        wait_s: float = 120.0,
        text: str | None = None,
        gestures: GestureConfig | None = None,
        emotion: list[EmotionKey] | None = None,
    ) -> tuple[Animation, TextAlignment | None]:
        """-> (Animation, TextAlignment or None). With `text`, the transcript is aligned and, when it fits the
        audio, guides the lips (runtime/text_alignment.py); an unusable transcript is a 422."""
        runtime = self.require_ready()
        transcript_errors: tuple[type[Exception], ...] = ()
        if text is not None:
            from imitator.runtime.text_alignment import TranscriptError, transcript_words

            transcript_errors = (TranscriptError,)
            try:
                transcript_words(text)  # before waiting for a slot
            except TranscriptError as e:
                raise ProblemError(422, "invalid-text", f"text: {e}", "Unusable transcript") from None
        from imitator.runtime.inference import AnimateOptions, text_alignment_of

        with self.admission.animation(wait_s):
            try:
                anim = runtime.animate(
                    audio, profile_dir, AnimateOptions(text=text, gestures=gestures, emotion=emotion)
                )
            except transcript_errors as e:
                raise ProblemError(422, "invalid-text", f"text: {e}", "Unusable transcript") from None
            except FileNotFoundError:
                if profile_dir is not None and not Path(profile_dir).exists():
                    # the profile (or this version of it) was deleted after the request looked it up
                    raise ProblemError(
                        404,
                        "unknown-profile",
                        "the profile was deleted while this animation was being prepared",
                        "Unknown profile",
                    ) from None
                raise
        return anim, text_alignment_of(anim)

    # -- streams ---------------------------------------------------------------------------------
    def open_stream(self, profile_dir: ProfileRef, options: StreamOptions) -> AnimationStream:
        """A stream session on the loaded model; the caller holds an `admission.stream()` slot around its life."""
        return self.require_ready().open_stream(profile_dir, options)
