"""What the command groups share: option defaults read from the typed configs."""

from __future__ import annotations

import dataclasses


def config_default(config_cls, name: str):
    """A config dataclass's default, so an option's default is never a copy that can drift."""
    f = next(f for f in dataclasses.fields(config_cls) if f.name == name)
    return f.default_factory() if f.default is dataclasses.MISSING else f.default
