"""Typed results: the service's JSON answers as dataclasses, and each animation format parsed.

Every `from_json` keeps the fields it knows and puts the rest in `extra`, so a newer server's added fields
do not break an older client."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


def _split(cls, d: dict) -> tuple[dict, dict]:
    names = {f.name for f in fields(cls)} - {"extra"}
    return {k: v for k, v in d.items() if k in names}, {k: v for k, v in d.items() if k not in names}


class _FromJson:
    @classmethod
    def from_json(cls, d: dict):
        known, extra = _split(cls, d)
        return cls(**known, extra=extra)


@dataclass(frozen=True)
class Profile(_FromJson):
    id: str
    name: str
    status: str  # generic | enrolling | ready | failed
    version: int
    created_at: str
    updated_at: str
    last_enrolment: dict | None = None
    gain: dict | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Job(_FromJson):
    id: str
    profile_id: str
    kind: str
    status: str  # queued | running | succeeded | failed
    progress: float
    stage: str
    created_at: str
    updated_at: str
    error: str | None = None
    problem: dict | None = None
    result: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.status in ("succeeded", "failed")


@dataclass(frozen=True)
class Animation(_FromJson):
    id: str
    profile_id: str | None
    profile_version: int
    format: str
    frames: int
    fps: int
    duration_s: float
    urls: dict
    created_at: str
    text_alignment: dict | None = None
    # {"gestures": bool, "seed": int, "emotion": bool, "blinks": int}: what the living face did; None: speech only
    living_face: dict | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Character(_FromJson):
    """One of your characters (POST /v1/characters): its morph targets and which rig table drives each."""

    id: str
    name: str
    size_bytes: int
    created_at: str
    meshes: int = 0  # nodes whose mesh has morph targets
    targets: list = field(default_factory=list)
    driven: dict = field(default_factory=dict)  # target -> the table that matched it (arkit, cc4, ...)
    unmatched: list = field(default_factory=list)  # targets nothing drives
    head_node: str | None = None  # the node that takes the head rotation
    vertices: int = 0
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ArkitAnimation:
    """`format=arkit`: the 52 ARKit weights per frame (T, 52), in [0, 1], in `names`' order."""

    names: tuple[str, ...]
    fps: int
    frames: np.ndarray
    times: np.ndarray
    timecodes: tuple[str, ...]

    def weight(self, name: str) -> np.ndarray:
        """One blendshape's curve, by its ARKit name (case-insensitive)."""
        low = [n.lower() for n in self.names]
        return self.frames[:, low.index(name.lower())]


@dataclass(frozen=True)
class VisemeAnimation:
    """`format=visemes`: 15 Oculus viseme weights per frame (T, 15) and the dominant viseme's segments."""

    names: tuple[str, ...]
    fps: int
    frames: np.ndarray
    segments: list
    source: str


@dataclass(frozen=True)
class LiveLinkTable:
    """`format=livelink`: Live Link Face's CSV as columns (`names`, after Timecode and BlendShapeCount) and values."""

    names: tuple[str, ...]
    timecodes: tuple[str, ...]
    values: np.ndarray


Output = ArkitAnimation | VisemeAnimation | LiveLinkTable | dict | bytes


@dataclass(frozen=True)
class AnimationResult:
    """`animate()`'s answer: the stored animation's metadata, the file's bytes and the file parsed (`output`:
    ArkitAnimation for arkit, a dict of arrays for npz, bytes for glb and vrma, VisemeAnimation, LiveLinkTable, or the
    JSON document for phones)."""

    animation: Animation
    data: bytes
    output: Output


def parse_output(fmt: str, data: bytes) -> Output:
    if fmt in ("glb", "vrma"):  # binary glTF both (a VRMA is a GLB with VRMC_vrm_animation)
        return data
    if fmt == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if fmt == "livelink":
        rows = list(csv.reader(io.StringIO(data.decode("utf-8"))))
        head, body = rows[0], [r for r in rows[1:] if r]
        return LiveLinkTable(
            tuple(head[2:]),
            tuple(r[0] for r in body),
            np.asarray([[float(v) for v in r[2:]] for r in body], np.float32).reshape(len(body), -1),
        )
    doc: dict[str, Any] = json.loads(data)
    if fmt == "arkit":
        return ArkitAnimation(
            tuple(doc["names"]),
            int(doc["fps"]),
            np.asarray(doc["frames"], np.float32).reshape(-1, len(doc["names"])),
            np.asarray(doc.get("times", []), np.float64),
            tuple(doc.get("timecodes", [])),
        )
    if fmt == "visemes":
        return VisemeAnimation(
            tuple(doc["names"]),
            int(doc["fps"]),
            np.asarray(doc["frames"], np.float32).reshape(-1, len(doc["names"])),
            list(doc.get("segments", [])),
            str(doc.get("source", "")),
        )
    return doc  # phones, and any format this client does not know yet
