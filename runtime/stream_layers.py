"""The living face of a stream: the gesture layer (blinks, gaze, brows, head) and the emotion layer over a stream's
frame blocks, causal and equal to the offline layers (runtime/living.py) for the same audio and seed.

    face = StreamFace(StreamFaceConfig(gestures=GestureConfig(seed=0)), fps=30, lookahead_ms=300, template=tpl,
                      inner_lip_pair=pair)
    face.feed(samples)                      # with every audio message, beside the animation stream's
    for out in face.release(blocks, w):     # the model's final blocks (and their speech ARKit solve, or None)
        out.block, out.arkit, out.basis, out.head

A frame's gestures read the prosody up to `lookahead_frames` frames past it (face/gestures.py): the stream's
lookahead, at most the offline default's 9 frames (300 ms), so with a lookahead of 300 ms or more a stream's
gestures are the offline ones (`FaceLayers.apply`) exactly. A frame's prosody window reaches about 32 ms past
its centre, a little past the model's lookahead: a block whose gesture rows are not decided yet is held until
the audio that decides them arrives (or the stream ends), so frames leave in order, at most one audio
message later. ARKit weights: the speech solve plus the layer through `guard_closures`, as offline; basis
weights: the speech coefficients plus the layer's channels on lip-protected targets (`basis_channels`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from imitator.face.arkit import ARKIT_NAMES
from imitator.face.emotion import EmotionKey, combine_arkit, emotion_weights
from imitator.face.gestures import Blink, GestureConfig, Gestures, GestureStream
from imitator.face.prosody import ProsodyStream

from .living import guard_closures, layers_on
from .streaming import FrameBlock

# the ARKit channels the gesture layer moves (face/gestures.py writes no others)
GESTURE_CHANNELS = tuple(
    n for n in ARKIT_NAMES if n.startswith(("eyeBlink", "eyeWide", "eyeLook", "browDown", "browInnerUp", "browOuterUp"))
)


@dataclass(frozen=True)
class StreamFaceConfig:
    gestures: GestureConfig | None = None  # None or disabled: no gestures
    emotion: tuple[EmotionKey, ...] = ()  # () or all neutral: no emotion

    @property
    def on(self) -> bool:
        return layers_on(self.gestures, list(self.emotion))


@dataclass
class FaceBlock:
    """A block ready to send: its frames, the ARKit weights with the layer (None without the ARKit output), the
    basis weights with the layer's channels appended, and the head pose (n,3) degrees (None without gestures)."""

    block: FrameBlock
    arkit: np.ndarray | None
    basis: np.ndarray
    head: np.ndarray | None


def gesture_lookahead(config: GestureConfig, lookahead_ms: int, fps: int) -> int:
    """The stream's gesture lookahead in frames: its own lookahead, at most the configured (offline) one."""
    return max(0, min(int(config.lookahead_frames), int(lookahead_ms * fps // 1000)))


class StreamFace:
    """One stream's layers. `feed(samples)` / `end()` follow the audio; `release(blocks, arkit)` takes the model's
    final blocks (with their speech ARKit solve, or None) and returns the blocks whose layer rows are decided."""

    def __init__(
        self,
        config: StreamFaceConfig,
        fps: int,
        lookahead_ms: int,
        template: np.ndarray,
        inner_lip_pair: np.ndarray | tuple[int, int],
        gesture_basis: np.ndarray | None = None,
        protected: np.ndarray | None = None,
    ):
        """`gesture_basis`: (52,V,3) the ARKit output's targets (ArkitSolver.gesture_basis), needed for the ARKit
        output's closure guard; `protected`: (52,V,3) lip-protected targets (FaceLayers.targets), needed to
        choose the basis channels (the channels without a mesh target are left out)."""
        self.config, self.fps = config, int(fps)
        g = config.gestures
        self.gestures_on = g is not None and g.enabled
        self.emotion = list(config.emotion) if any(k.mix for k in config.emotion) else []
        self._prosody = ProsodyStream(self.fps) if self.gestures_on else None
        self._gestures = None
        if self.gestures_on:
            assert g is not None
            self._gestures = GestureStream(replace(g, lookahead_frames=gesture_lookahead(g, lookahead_ms, fps)), fps)
        self._tpl = np.asarray(template, np.float32)
        self._up, self._lo = (int(i) for i in inner_lip_pair)
        self._effects = None
        if gesture_basis is not None:
            B = np.asarray(gesture_basis, np.float64)
            self._effects = (B[:, self._up, 1] - B[:, self._lo, 1]) * 1e3  # mm of inner-lip gap per unit weight
        self.channels = self._channels(protected)
        self._rows = np.zeros((0, len(ARKIT_NAMES)), np.float32)  # decided gesture rows [_row0, _row0 + len)
        self._head = np.zeros((0, 3), np.float32)
        self._row0 = 0
        self._held: list[tuple[FrameBlock, np.ndarray | None]] = []
        self.ended = False
        self.blinks: list[Blink] = []  # the blinks decided so far

    def _channels(self, protected: np.ndarray | None) -> list[int]:
        """The ARKit channels appended to the basis weights: the gesture channels (with gestures) and the emotion's
        (with an emotion), those with a mesh target, in ARKIT_NAMES order."""
        want = set()
        if self.gestures_on:
            want |= {ARKIT_NAMES.index(n) for n in GESTURE_CHANNELS}
        if self.emotion:
            w = emotion_weights(self.emotion, 1, self.fps)  # any frame: the channels a keyframe's mix uses
            for k in self.emotion:
                w = np.maximum(w, emotion_weights([EmotionKey(0.0, k.mix)], 1, self.fps))
            want |= set(np.flatnonzero(w[0] > 0).tolist())
        if protected is not None:
            P = np.asarray(protected)
            want = {i for i in want if np.abs(P[i]).max() > 0}
        return sorted(want)

    @property
    def channel_names(self) -> list[str]:
        return [ARKIT_NAMES[i] for i in self.channels]

    # -- audio --------------------------------------------------------------------------------------
    def feed(self, samples: np.ndarray) -> None:
        if self._prosody is not None and self._gestures is not None:
            self._prosody.push(samples)
            self._take(self._gestures.push(self._prosody.prosody()))

    def end(self) -> None:
        self.ended = True

    def _take(self, g: Gestures) -> None:
        self._rows = np.concatenate([self._rows, g.arkit])
        self._head = np.concatenate([self._head, g.head_pose])
        self.blinks += g.blinks

    @property
    def decided(self) -> int:
        """Frames whose layer rows are known (every frame without gestures)."""
        return self._row0 + len(self._rows) if self.gestures_on else 1 << 62

    # -- blocks -------------------------------------------------------------------------------------
    def release(self, blocks: list[FrameBlock], arkit: list[np.ndarray] | None = None) -> list[FaceBlock]:
        for i, b in enumerate(blocks):
            self._held.append((b, arkit[i] if arkit is not None else None))
        if self.ended and self.gestures_on and self._held and self._prosody is not None:
            total = self._held[-1][0].start + self._held[-1][0].count
            if total > self.decided:  # the audio has ended: the last frames need no lookahead
                self._prosody.finish(total)
                assert self._gestures is not None
                self._take(self._gestures.finish(self._prosody.prosody()))
        out = []
        while self._held and self._held[0][0].start + self._held[0][0].count <= self.decided:
            b, w = self._held.pop(0)
            out.append(self._layered(b, w))
        return out

    def _layered(self, b: FrameBlock, w_speech: np.ndarray | None) -> FaceBlock:
        n = b.count
        layer = np.zeros((n, len(ARKIT_NAMES)), np.float32)
        head = None
        if self.gestures_on:
            k0 = b.start - self._row0
            layer += self._rows[k0 : k0 + n]
            head = self._head[k0 : k0 + n]
            # rows before the next held block are no longer needed
            keep = (self._held[0][0].start if self._held else b.start + n) - self._row0
            if keep > 0:
                self._rows, self._head, self._row0 = self._rows[keep:], self._head[keep:], self._row0 + keep
        if self.emotion:
            layer += emotion_weights(self.emotion, n, self.fps, start=b.start)
        layer = np.clip(layer, 0.0, 1.0).astype(np.float32)
        arkit = None
        if w_speech is not None:
            if self._effects is None:
                raise ValueError("the ARKit output's layer needs the gesture basis (ArkitSolver.gesture_basis)")
            v = np.asarray(b.vertices, np.float32)
            speech_gap = np.linalg.norm(v[:, self._up] - v[:, self._lo], axis=-1) * 1e3
            rig_gap = (float(self._tpl[self._up, 1]) - float(self._tpl[self._lo, 1])) * 1e3 + np.asarray(
                w_speech, np.float64
            ) @ self._effects
            arkit = combine_arkit(w_speech, guard_closures(layer, speech_gap, rig_gap, self._effects))
        basis = np.concatenate([np.asarray(b.weights, np.float32), layer[:, self.channels]], axis=1)
        return FaceBlock(b, arkit, basis, head)
