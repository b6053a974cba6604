"""The inference side of the service: loads the exported model with runtime.Animator (numpy +
onnxruntime only) and runs animations with bounded concurrency."""
from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Optional

import numpy as np

from .problems import ProblemError
from imitator.constants import FPS

log = logging.getLogger("imitator.service")


class Engine:
    def __init__(self, model_dir: Path, threads: int = 1, max_concurrent: int = 1, run_dir: Optional[Path] = None):
        self.model_dir = Path(model_dir)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.threads = threads
        self.animator = None
        self.num_vertices: Optional[int] = None
        self.fps = FPS
        self.model_version: Optional[str] = None
        self.error: Optional[str] = None
        self._slots = threading.BoundedSemaphore(max_concurrent)
        self._aligner = None          # the transcript aligner (pocketsphinx), made on first use
        from imitator.runtime.blendshapes import ArkitSolver
        self.arkit_solver = ArkitSolver()   # caches the ARKit targets per template

    @property
    def ready(self) -> bool:
        return self.animator is not None

    def load(self) -> None:
        try:
            if not (self.model_dir / "metadata.json").exists():
                raise FileNotFoundError(f"no exported model at {self.model_dir} (metadata.json missing); "
                                        "set IMITATOR_MODEL_DIR or run `imitator export`")
            meta = json.loads((self.model_dir / "metadata.json").read_text())
            self.fps = int(meta.get("fps", 30))
            self.model_version = str(meta.get("model_version", "unknown"))
            from imitator.face.topology import Topology
            self.num_vertices = Topology.load(self.model_dir / "topology.npz").num_vertices
        except Exception as e:
            self.animator, self.num_vertices = None, None
            self.error = f"{type(e).__name__}: {e}"
            log.error("model not loaded: %s", self.error)
            return
        try:
            from imitator.runtime.animator import Animator
            self.animator = Animator(self.model_dir, threads=self.threads)
            self.error = None
            log.info("model %s loaded from %s (%d vertices)", self.model_version, self.model_dir, self.num_vertices)
        except Exception as e:  # the API still starts; /readyz says why it is not ready
            self.animator = None
            self.error = f"{type(e).__name__}: {e}"
            log.error("model not loaded: %s", self.error)

    @property
    def enrolment_available(self) -> bool:
        """Adaptation needs the training run (torch checkpoint) the exported model came from."""
        return self.run_dir is not None and (self.run_dir / "config.json").exists()

    def require_enrolment(self) -> int:
        """Enrolment validation needs the model's vertex count; the worker needs the training run."""
        if self.num_vertices is None:
            raise ProblemError(503, "model-not-loaded", f"the model is not loaded: {self.error}",
                               headers={"Retry-After": "30"})
        if not self.enrolment_available:
            raise ProblemError(503, "enrolment-unavailable",
                               f"enrolment is not available: no training run at {self.run_dir} "
                               "(set IMITATOR_RUN_DIR to the run the model was exported from)")
        return self.num_vertices

    def require_ready(self) -> None:
        if not self.ready:
            raise ProblemError(503, "model-not-loaded", f"the animation model is not loaded: {self.error}",
                               headers={"Retry-After": "30"})

    def animate(self, audio: np.ndarray, profile_dir: Optional[Path], wait_s: float = 120.0, text: Optional[str] = None):
        """-> (Animation, TextAlignment or None). With `text`, the transcript is aligned and, when it fits the
        audio, guides the lips (runtime/text_alignment.py); an unusable transcript is a 422."""
        self.require_ready()
        if text is not None:
            from imitator.runtime.text_alignment import TranscriptError, transcript_words
            try:
                transcript_words(text)
            except TranscriptError as e:
                raise ProblemError(422, "invalid-text", f"text: {e}", "Unusable transcript")
        if not self._slots.acquire(timeout=wait_s):
            raise ProblemError(503, "busy", "all inference slots are busy; retry shortly",
                               headers={"Retry-After": "5"})
        try:
            if text is None:
                return self.animator.animate(audio, profile_dir=profile_dir), None
            from imitator.runtime.text_alignment import TranscriptAligner, TranscriptError, animate_with_text
            if self._aligner is None:
                self._aligner = TranscriptAligner()
            try:
                return animate_with_text(self.animator, self._aligner, audio, text, profile_dir=profile_dir)
            except TranscriptError as e:
                raise ProblemError(422, "invalid-text", f"text: {e}", "Unusable transcript")
        except FileNotFoundError:
            if profile_dir is not None and not Path(profile_dir).exists():
                # the profile (or this version of it) was deleted after the request looked it up
                raise ProblemError(404, "unknown-profile", "the profile was deleted while this animation was "
                                   "being prepared", "Unknown profile") from None
            raise
        finally:
            self._slots.release()
