"""The on-disk style profile: one person's motion decoder state, numpy only.

A profile directory (written by adaptation, read by export, the runtime, the service and the
benchmarks) holds:

    style.npy      (64,) the style code
    template.npy   (V,3) the person's neutral face, metres
    basis.npz      basis (64,V,3) = the final Linear's weight reshaped (the glTF morph targets),
                   bias (V,3), template (V,3), weight (V*3,64) (the Linear's own layout), style (64,)
    profile.json   how it was made (source model, clips, losses, timings, files' sha256, ...)
    motion_decoder.onnx  once exported (export/profile.py): the runtime's per-user motion decoder

An exported model directory's basis.npz has the same keys (its style is the generic one), so
`Profile.load` reads both. This is the only module that knows these file names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STYLE_FILE, TEMPLATE_FILE, BASIS_FILE, INFO_FILE = "style.npy", "template.npy", "basis.npz", "profile.json"
MOTION_FILE = "motion_decoder.onnx"  # the exported motion decoder beside them (export/profile.py)


@dataclass
class Profile:
    style: np.ndarray  # (K,) float32
    weight: np.ndarray  # (V*3, K) float32
    bias: np.ndarray  # (V, 3) float32
    template: np.ndarray  # (V, 3) float32
    info: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def basis(self) -> np.ndarray:
        """(K,V,3): coefficient k displaces the mesh by basis[k] (glTF morph target k)."""
        return np.ascontiguousarray(self.weight.T.reshape(self.weight.shape[1], -1, 3))

    @staticmethod
    def is_profile_dir(directory: Path) -> bool:
        return (Path(directory) / STYLE_FILE).exists()

    @classmethod
    def load(cls, directory: Path) -> Profile:
        d = Path(directory)
        path = d / BASIS_FILE
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: {d} is not a profile or exported model directory")
        with np.load(path, allow_pickle=False) as z:
            if "weight" in z:
                weight = z["weight"].astype(np.float32)
            else:
                b = z["basis"].astype(np.float32)
                weight = np.ascontiguousarray(b.reshape(b.shape[0], -1).T)
            bias = z["bias"].astype(np.float32).reshape(-1, 3)
            template = z["template"].astype(np.float32) if "template" in z else None
            style = z["style"].astype(np.float32).reshape(-1) if "style" in z else None
        if (d / STYLE_FILE).exists():
            style = np.load(d / STYLE_FILE).astype(np.float32).reshape(-1)
        if (d / TEMPLATE_FILE).exists():
            template = np.load(d / TEMPLATE_FILE).astype(np.float32)
        if style is None or template is None:
            raise ValueError(f"{path} has no style or template: not a profile written by Imitator")
        info = json.loads((d / INFO_FILE).read_text()) if (d / INFO_FILE).exists() else {}
        return cls(style=style, weight=weight, bias=bias, template=template, info=info)

    def save(self, directory: Path) -> Path:
        """Write every file of a profile directory, each atomically (it lands whole, or not at all)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        _atomic_npy(d / STYLE_FILE, np.asarray(self.style, np.float32).reshape(-1))
        _atomic_npy(d / TEMPLATE_FILE, np.asarray(self.template, np.float32).reshape(-1, 3))
        self.save_basis(d)
        self.save_info(d)
        return d

    def save_basis(self, directory: Path) -> Path:
        """basis.npz alone: what an exported model directory and the runtime need."""
        path = Path(directory) / BASIS_FILE
        tmp = path.with_name(BASIS_FILE + ".tmp.npz")
        np.savez(
            tmp,
            basis=self.basis,
            bias=np.asarray(self.bias, np.float32).reshape(-1, 3),
            template=np.asarray(self.template, np.float32).reshape(-1, 3),
            style=np.asarray(self.style, np.float32).reshape(-1),
            weight=np.asarray(self.weight, np.float32),
        )
        tmp.replace(path)
        return path

    def save_info(self, directory: Path) -> None:
        path = Path(directory) / INFO_FILE
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.info, indent=2))
        tmp.replace(path)


def _atomic_npy(path: Path, array: np.ndarray) -> None:
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, array)
    tmp.replace(path)
