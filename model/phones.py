"""Phone inventory for the auxiliary phone-classification head: the 39 CMU/ARPAbet phones + sil."""
from __future__ import annotations

import numpy as np

PHONES = ["sil", "AA", "AE", "AH", "AO", "AW", "AY", "B", "CH", "D", "DH", "EH", "ER", "EY", "F", "G",
          "HH", "IH", "IY", "JH", "K", "L", "M", "N", "NG", "OW", "OY", "P", "R", "S", "SH", "T", "TH",
          "UH", "UW", "V", "W", "Y", "Z", "ZH"]
PHONE_INDEX = {p: i for i, p in enumerate(PHONES)}
IGNORE = -100   # torch cross-entropy ignore_index


def phone_id(p: str) -> int:
    p = str(p).strip().rstrip("012")
    if p in ("", "sp", "spn", "pau", "SIL", "h#"):
        return PHONE_INDEX["sil"]
    return PHONE_INDEX.get(p.upper(), IGNORE)


def frame_phones(phones, phone_times, num_frames: int, fps: int = 30) -> np.ndarray:
    """Phone id per motion frame (frame t at t/fps seconds); IGNORE where no phone covers the frame."""
    out = np.full(num_frames, IGNORE, np.int64)
    phone_times = np.asarray(phone_times, dtype=np.float64).reshape(-1, 2)
    if len(phones) == 0:
        return out
    t = np.arange(num_frames) / fps
    for p, (a, b) in zip(phones, phone_times):
        out[(t >= a) & (t < b)] = phone_id(p)
    return out
