"""A person's non-verbal style in their profile: `nonverbal.json` (NonverbalStyle + where each value came from).

Storage contract (the runtime reads it, enrolment writes it; pure numpy/stdlib, torch-free):

    save_style(profile_dir, style, provenance) -> None
    load_style(profile_dir) -> NonverbalStyle | None

`nonverbal.json`:

    {"format": "imitator.nonverbal", "version": 1,
     "style": {"blink_rate_per_min": 14.2, "blink_duration_s": 0.31, "head_rms_deg": 2.1,
               "head_frequency_hz": 0.4, "brow_activity": 0.5},
     "provenance": {"blink_rate_per_min": {"source": "measured", "method": "eyelid gap", ...details},
                    "brow_activity": {"source": "generic", "reason": "the clip is 4.0 s, under 8 s"}, ...}}

Every NonverbalStyle field has a provenance entry: {"source": "measured", ...the measurement's details} or
{"source": "generic", "reason": "..."}. A field missing from `provenance` is written as generic with the reason
"not measured".

A missing file means "no measured style" (None: the runtime uses the generic NonverbalStyle()). A file that is
present but unreadable (bad JSON, wrong format, a value outside NonverbalStyle's bounds) raises
NonverbalStyleError: a profile version is written once and atomically, so a corrupt one is a real fault that
should surface, not silently animate with someone else's (generic) style.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, fields
from pathlib import Path

from imitator.face.gestures import GestureConfigError, NonverbalStyle

FILENAME = "nonverbal.json"
FORMAT = "imitator.nonverbal"
VERSION = 1
STYLE_FIELDS = tuple(f.name for f in fields(NonverbalStyle))


class NonverbalStyleError(ValueError):
    """nonverbal.json is present but cannot be read as a NonverbalStyle."""


def _clean(value):
    """JSON-safe provenance details: numpy scalars/arrays to Python, non-finite floats to None."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def normalise_provenance(provenance: dict) -> dict:
    """One entry per style field, each with a valid `source` ("measured" or "generic", the latter with a reason)."""
    out = {}
    for name in STYLE_FIELDS:
        entry = dict(provenance.get(name) or {"source": "generic", "reason": "not measured"})
        source = entry.get("source")
        if source not in ("measured", "generic"):
            raise ValueError(f"provenance[{name!r}].source must be 'measured' or 'generic', got {source!r}")
        if source == "generic" and not entry.get("reason"):
            raise ValueError(f"provenance[{name!r}]: a generic value needs a reason")
        out[name] = _clean(entry)
    unknown = set(provenance) - set(STYLE_FIELDS)
    if unknown:
        raise ValueError(f"provenance names unknown fields: {sorted(unknown)}")
    return out


def style_document(style: NonverbalStyle, provenance: dict) -> dict:
    """The JSON document save_style writes (also what the enrolment job reports as `nonverbal`)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "style": {k: float(v) for k, v in asdict(style).items()},
        "provenance": normalise_provenance(provenance),
    }


def save_style(profile_dir, style: NonverbalStyle, provenance: dict) -> None:
    """Write profile_dir/nonverbal.json (through a temporary file and a rename, so a reader never sees half)."""
    if not isinstance(style, NonverbalStyle):
        raise TypeError(f"style must be a NonverbalStyle, got {type(style).__name__}")
    doc = style_document(style, provenance)
    path = Path(profile_dir) / FILENAME
    tmp = path.with_name(FILENAME + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n")
    os.replace(tmp, path)


def load_document(profile_dir) -> dict | None:
    """The validated nonverbal.json document, or None when the profile has none."""
    path = Path(profile_dir) / FILENAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        doc = json.loads(text)
    except ValueError as e:
        raise NonverbalStyleError(f"{path}: not JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise NonverbalStyleError(f"{path}: not an {FORMAT} document")
    if doc.get("version") != VERSION:
        raise NonverbalStyleError(f"{path}: version {doc.get('version')!r}, this build reads {VERSION}")
    values = doc.get("style")
    if not isinstance(values, dict) or set(values) - set(STYLE_FIELDS):
        raise NonverbalStyleError(f"{path}: 'style' must be an object with fields among {list(STYLE_FIELDS)}")
    try:
        NonverbalStyle(**values)
    except (GestureConfigError, TypeError) as e:
        raise NonverbalStyleError(f"{path}: {e}") from e
    return doc


def load_style(profile_dir) -> NonverbalStyle | None:
    """The profile's NonverbalStyle; None when it has no nonverbal.json; NonverbalStyleError when it is corrupt.

    Fields absent from the file keep NonverbalStyle's generic defaults (a later version may add fields).
    """
    doc = load_document(profile_dir)
    if doc is None:
        return None
    return NonverbalStyle(**doc["style"])
