"""Live Link Face's UDP packet, written from the layout Unreal's Apple ARKit Face Support reads (network byte
order, as FNboSerializeToBuffer writes it):

    uint8   packet version (6)
    int32   length, then the UTF-8 device id (a UUID string, 36 characters)
    int32   length, then the UTF-8 subject name
    int32   frame number, float32 sub-frame, int32 frame-rate numerator, int32 denominator  (FQualifiedFrameTime)
    uint8   blendshape count (61), then 61 float32: the 52 ARKit shapes in Unreal's EARFaceBlendShape order,
            then head yaw/pitch/roll and each eye's yaw/pitch/roll
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from imitator.face.arkit import ARKIT_NAMES, LIVE_LINK_EXTRA, pascal

PACKET_VERSION = 6
# Unreal's EARFaceBlendShape order is Apple's (face/arkit.py's ARKIT_NAMES, PascalCase; unlike Live Link's CSV, its
# jaw/mouth left-right pairs are not swapped), then the head and eye rotations in the CSV's order.
ARKIT_ORDER = tuple(pascal(n) for n in ARKIT_NAMES)
ROTATIONS = LIVE_LINK_EXTRA
SLOTS = ARKIT_ORDER + ROTATIONS  # 61


@dataclass(frozen=True)
class FrameTime:
    frame: int
    fps: int
    subframe: float = 0.0
    denominator: int = 1


def new_device_id() -> str:
    return str(uuid.uuid4())


def slot_map(names: Sequence[str]) -> np.ndarray:
    """For each incoming name (ARKit camelCase or PascalCase, any case) its slot in the packet, -1 if none."""
    index = {n.lower(): i for i, n in enumerate(SLOTS)}
    return np.asarray([index.get(n.lower(), -1) for n in names], np.int64)


def to_slots(values: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """The 61 packet values from one frame's named values (unknown names dropped, missing slots 0)."""
    out = np.zeros(len(SLOTS), np.float32)
    keep = slots >= 0
    out[slots[keep]] = np.asarray(values, np.float32)[keep]
    return out


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("!i", len(b)) + b


def encode(device_id: str, subject: str, time: FrameTime, values: Sequence[float]) -> bytes:
    v = np.asarray(values, np.float32).reshape(-1)
    if v.size != len(SLOTS):
        raise ValueError(f"a Live Link Face packet carries {len(SLOTS)} values, got {v.size}")
    if len(device_id) != 36:  # Live Link Face's ids are UUID strings; receivers rely on the length
        raise ValueError(f"device_id must be a 36-character UUID string, got {device_id!r}")
    if not subject:
        raise ValueError("the subject name must not be empty")
    return (
        struct.pack("!B", PACKET_VERSION)
        + _string(device_id)
        + _string(subject)
        + struct.pack("!ifii", int(time.frame), float(time.subframe), int(time.fps), int(time.denominator))
        + struct.pack("!B", len(SLOTS))
        + v.astype(">f4").tobytes()
    )
