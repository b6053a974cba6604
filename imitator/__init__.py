"""Imitator: personalised speech-driven 3D facial animation.

One installed namespace. The source folders stay at the top of the repository (`model/`,
`service/`, `export/`, ...) and are mapped into it by pyproject.toml's `package-dir`, so
`imitator.model` is `model/` and `imitator.service` is `service/`. This module itself stays
tiny: the API process imports it, and it must never pull in torch.
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("imitator")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
