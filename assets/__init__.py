"""Shipped assets (the template topology and the default model), installed as `imitator.assets`.

Everything finds them here, through importlib.resources, so an installed wheel serves from outside
the checkout exactly as the source tree does.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def asset_path(*parts: str) -> Path:
    # wheels install unzipped, so the resource is a real file on disk
    return Path(str(files(__name__).joinpath(*parts)))


def default_topology_path() -> Path:
    return asset_path("topology_mediapipe.npz")


def default_run_dir() -> Path:
    """The shipped training run (slim checkpoint + config), which enrolment adapts."""
    return asset_path("default_model")


def default_model_dir() -> Path:
    """The shipped exported model (ONNX + metadata), which the runtime and the service load."""
    return asset_path("default_model", "export")
