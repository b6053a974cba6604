"""The error vocabulary for a client's input: every code the runtime raises (AudioError.code) and the
service answers (the problem document's type, urn:imitator:problem:<slug>), with the HTTP status and title
the API gives it. One list, so a new check cannot invent a second name for the same failure.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ErrorCode:
    slug: str
    status: int
    title: str


def _codes(*codes: ErrorCode) -> dict[str, ErrorCode]:
    return {c.slug: c for c in codes}


# audio (runtime/audio.py raises them; service/validation.py adds its own checks with the same codes)
EMPTY_AUDIO = ErrorCode("empty-audio", 422, "Empty audio")
SILENT_AUDIO = ErrorCode("silent-audio", 422, "Silent audio")
NON_FINITE_AUDIO = ErrorCode("non-finite-audio", 422, "Invalid audio samples")
AUDIO_TOO_LONG = ErrorCode("audio-too-long", 422, "Audio too long")
UNSUPPORTED_AUDIO = ErrorCode("unsupported-audio", 422, "Unreadable audio")

# reference clips (service/validation.py)
EMPTY_CLIP = ErrorCode("empty-clip", 422, "Empty clip")
INVALID_CLIP = ErrorCode("invalid-clip", 422, "Invalid reference clip")
CLIP_TOO_LARGE = ErrorCode("clip-too-large", 422, "Clip too large")
CLIP_TOO_SHORT = ErrorCode("clip-too-short", 422, "Clip too short")
CLIP_TOO_LONG = ErrorCode("clip-too-long", 422, "Clip too long")
WRONG_TOPOLOGY = ErrorCode("wrong-topology", 422, "Wrong topology")
NON_FINITE_CLIP = ErrorCode("non-finite-clip", 422, "Invalid reference clip")
INVALID_UNITS = ErrorCode("invalid-units", 422, "Invalid reference clip")
CLIP_AUDIO_MISMATCH = ErrorCode("clip-audio-mismatch", 422, "Clip and audio disagree")

# the living face's request fields (runtime/living.py parses them; the detail names the field, e.g. gestures.head)
INVALID_GESTURES = ErrorCode("invalid-gestures", 422, "Invalid gestures")
INVALID_EMOTION = ErrorCode("invalid-emotion", 422, "Invalid emotion")

ERRORS: dict[str, ErrorCode] = _codes(
    EMPTY_AUDIO,
    SILENT_AUDIO,
    NON_FINITE_AUDIO,
    AUDIO_TOO_LONG,
    UNSUPPORTED_AUDIO,
    EMPTY_CLIP,
    INVALID_CLIP,
    CLIP_TOO_LARGE,
    CLIP_TOO_SHORT,
    CLIP_TOO_LONG,
    WRONG_TOPOLOGY,
    NON_FINITE_CLIP,
    INVALID_UNITS,
    CLIP_AUDIO_MISMATCH,
    INVALID_GESTURES,
    INVALID_EMOTION,
)
