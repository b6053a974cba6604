"""Each endpoint as a request description (no I/O), shared by the sync and the async client."""

from __future__ import annotations

import io
import json
import wave
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .types import Animation, Character, Job, Profile

FileLike = str | Path | bytes | np.ndarray
FORMATS = ("glb", "npz", "phones", "arkit", "livelink", "visemes", "vrma")
GESTURE_FIELDS = ("enabled", "seed", "blink_rate", "head", "brows", "gaze")
# gestures: None (the server's default: on), True/False, a dict of GESTURE_FIELDS, or the field's own text
Gestures = bool | dict | str | None
# emotion: None (neutral), "joy" / "joy:0.6", {"emotion", "intensity"} / {"valence", "arousal"}, or keyframes
Emotion = str | dict | list | None


@dataclass(frozen=True)
class Call:
    method: str
    path: str
    expect: tuple[int, ...]
    parse: Callable[[Any], Any] = lambda r: r
    kwargs: dict = field(default_factory=dict)


def wav_bytes(samples: np.ndarray, sr: int = 16000) -> bytes:
    """16-bit PCM mono WAV of float samples in [-1, 1]."""
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes((np.clip(np.asarray(samples, np.float32).reshape(-1), -1, 1) * 32767).astype("<i2").tobytes())
    return buf.getvalue()


def file_part(x: FileLike, default_name: str) -> tuple[str, bytes]:
    """(filename, bytes) of a path, raw bytes, or float audio samples at 16 kHz (sent as WAV)."""
    if isinstance(x, np.ndarray):
        return default_name.rsplit(".", 1)[0] + ".wav", wav_bytes(x)
    if isinstance(x, (bytes, bytearray, memoryview)):
        return default_name, bytes(x)
    p = Path(x)
    return p.name, p.read_bytes()


def _json(r):
    return r.json()


def create_profile(name: str) -> Call:
    return Call("POST", "/v1/profiles", (201,), lambda r: Profile.from_json(r.json()), {"json": {"name": name}})


def list_profiles() -> Call:
    return Call("GET", "/v1/profiles", (200,), lambda r: [Profile.from_json(p) for p in r.json()["profiles"]])


def get_profile(profile_id: str) -> Call:
    return Call("GET", f"/v1/profiles/{profile_id}", (200,), lambda r: Profile.from_json(r.json()))


def delete_profile(profile_id: str) -> Call:
    return Call("DELETE", f"/v1/profiles/{profile_id}", (204,), lambda r: None)


def start_enrolment(
    profile_id: str, clips: Sequence[FileLike], audio: Sequence[FileLike] | None = None, neutral_seconds: float = 0.0
) -> Call:
    if isinstance(clips, (str, Path, bytes, np.ndarray)):
        raise TypeError("clips: a list of clips (paths or bytes), even for one")
    files = [("clip", file_part(c, f"clip{i}.npz")) for i, c in enumerate(clips)]
    files += [("audio", file_part(a, f"audio{i}.wav")) for i, a in enumerate(audio or [])]
    data = {"neutral_seconds": str(neutral_seconds)} if neutral_seconds else {}
    return Call("POST", f"/v1/profiles/{profile_id}/enrolment", (202,), _json, {"files": files, "data": data})


def get_job(job_id: str) -> Call:
    return Call("GET", f"/v1/jobs/{job_id}", (200,), lambda r: Job.from_json(r.json()))


def gestures_field(gestures: Gestures) -> str | None:
    """The `gestures` form field; None sends nothing (the server's default). The server checks the values."""
    if gestures is None or isinstance(gestures, str):
        return gestures
    if isinstance(gestures, bool):
        return "on" if gestures else "off"
    if isinstance(gestures, dict):  # any of GESTURE_FIELDS; an unknown one is the server's 422, naming it
        return json.dumps(gestures)
    raise TypeError(f"gestures: None, a bool, a dict or a str, not {type(gestures).__name__}")


def emotion_field(emotion: Emotion) -> str | None:
    """The `emotion` form field; None sends nothing (neutral). The server checks names and ranges."""
    if emotion is None or isinstance(emotion, str):
        return emotion
    if isinstance(emotion, (dict, list, tuple)):
        return json.dumps(list(emotion) if isinstance(emotion, tuple) else emotion)
    raise TypeError(f"emotion: None, a str, a dict or a list of keyframes, not {type(emotion).__name__}")


def create_animation(
    audio: FileLike,
    profile_id: str | None,
    format: str,
    targets: str,
    text: str | None,
    gestures: Gestures = None,
    emotion: Emotion = None,
    compress: bool = False,
    character_id: str | None = None,
) -> Call:
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, not {format!r}")
    data = {"format": format, "targets": targets}
    if profile_id:
        data["profile_id"] = profile_id
    if text is not None:
        data["text"] = text
    for name, value in (("gestures", gestures_field(gestures)), ("emotion", emotion_field(emotion))):
        if value is not None:
            data[name] = value
    if compress:
        data["compress"] = "true"
    if character_id:
        data["character_id"] = character_id
    return Call(
        "POST",
        "/v1/animations",
        (201,),
        lambda r: Animation.from_json(r.json()),
        {"files": [("audio", file_part(audio, "audio.wav"))], "data": data},
    )


def get_animation(animation_id: str) -> Call:
    return Call("GET", f"/v1/animations/{animation_id}", (200,), lambda r: Animation.from_json(r.json()))


def download(animation: Animation) -> Call:
    return Call("GET", animation.urls[animation.format], (200,), lambda r: r.content)


def delete_animation(animation_id: str) -> Call:
    return Call("DELETE", f"/v1/animations/{animation_id}", (204,), lambda r: None)


def create_character(glb: str | Path | bytes, name: str | None = None) -> Call:
    if isinstance(glb, np.ndarray):
        raise TypeError("glb: a path or the GLB's bytes")
    data = {"name": name} if name is not None else {}
    return Call(
        "POST",
        "/v1/characters",
        (201,),
        lambda r: Character.from_json(r.json()),
        {"files": [("glb", file_part(glb, "character.glb"))], "data": data},
    )


def list_characters() -> Call:
    return Call("GET", "/v1/characters", (200,), lambda r: [Character.from_json(c) for c in r.json()["characters"]])


def get_character(character_id: str) -> Call:
    return Call("GET", f"/v1/characters/{character_id}", (200,), lambda r: Character.from_json(r.json()))


def delete_character(character_id: str) -> Call:
    return Call("DELETE", f"/v1/characters/{character_id}", (204,), lambda r: None)


def ready() -> Call:
    return Call("GET", "/readyz", (200, 503), _json)
