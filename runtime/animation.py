"""The runtime's output: a mesh animation expressed both as per-frame vertices and as morph weights."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Animation:
    vertices: np.ndarray  # (T,V,3) float32 metres = base + weights @ basis
    weights: np.ndarray  # (T,K) float32 basis coefficients = morph-target weights (K = 64)
    basis: np.ndarray  # (K,V,3) float32 morph-target displacements
    base: np.ndarray  # (V,3) float32 template + basis bias (the GLB base mesh)
    template: np.ndarray  # (V,3) float32 neutral face
    faces: np.ndarray  # (F,3) int32
    inner_lip_pair: np.ndarray  # (2,) int32 [upper, lower] inner-lip midpoints
    fps: int = 30
    info: dict = field(default_factory=dict)  # timings and provenance (not serialised into the GLB geometry)
    phone_probs: np.ndarray | None = None  # (T,P) the audio encoder's phone probabilities, when it has a head
    phone_names: tuple[str, ...] = ()  # their columns (corpus.phones.PHONES)
    # the living face (runtime/living.py), all None for a speech-only animation, so its outputs are today's bytes:
    layer: np.ndarray | None = None  # (T,52) ARKit weights added to the speech (gestures + emotion), in the vertices
    speech_vertices: np.ndarray | None = None  # (T,V,3) the vertices before `layer` (the ARKit solve reads them)
    head_pose: np.ndarray | None = None  # (T,3) float32 degrees [yaw, pitch, roll] (docs/gestures.md), not in vertices
    gaze: np.ndarray | None = None  # (T,4) float32 degrees [left yaw, left pitch, right yaw, right pitch]
    blinks: list | None = None  # face.gestures.Blink events (first frame of each close)
    emotion: list | None = None  # face.emotion.EmotionKey keyframes of the emotion layer (VRMA's expression tracks)

    @property
    def num_frames(self) -> int:
        return int(self.weights.shape[0])

    @property
    def duration(self) -> float:
        return self.num_frames / float(self.fps)

    def reconstruct(self) -> np.ndarray:
        """base + weights @ basis, (T,V,3) float32: what a morph-target player shows."""
        K = self.basis.shape[0]
        d = self.weights.astype(np.float32) @ self.basis.reshape(K, -1).astype(np.float32)
        return (self.base.reshape(1, -1) + d).reshape(self.weights.shape[0], -1, 3).astype(np.float32)

    def validate(self) -> None:
        T, K = self.weights.shape
        V = self.base.shape[0]
        assert self.basis.shape == (K, V, 3), self.basis.shape
        assert self.vertices.shape == (T, V, 3), self.vertices.shape
        assert self.template.shape == (V, 3)
        assert self.faces.ndim == 2 and self.faces.shape[1] == 3
        assert int(self.faces.max(initial=0)) < V
