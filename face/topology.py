"""Face topology: the mesh a model animates, plus the vertex sets the rest of the code needs.

Everything downstream is topology-agnostic: a VOCASET/FLAME user builds a Topology with
5023 vertices and FLAME's lip mask, and the same code runs. Axes: metres, +x towards the
subject's left (viewer's right in a frontal view), +y up, +z out of the face towards the viewer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Topology:
    name: str
    template: np.ndarray  # (V, 3) float32, metres, neutral face
    faces: np.ndarray  # (F, 3) int32 triangles
    lip_vertices: np.ndarray  # (L,) int32
    inner_lip_pair: np.ndarray  # (2,) int32: [upper inner-lip midpoint, lower inner-lip midpoint]
    mouth_corners: np.ndarray  # (2,) int32: [subject's right corner, subject's left corner]
    rigid_vertices: np.ndarray  # (R,) int32: points that do not move with speech (pose alignment)

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp,
            name=np.array(self.name),
            template=self.template.astype(np.float32),
            faces=self.faces.astype(np.int32),
            lip_vertices=self.lip_vertices.astype(np.int32),
            inner_lip_pair=self.inner_lip_pair.astype(np.int32),
            mouth_corners=self.mouth_corners.astype(np.int32),
            rigid_vertices=self.rigid_vertices.astype(np.int32),
        )
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> Topology:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                name=str(z["name"]) if "name" in z else Path(path).stem,
                template=z["template"].astype(np.float32),
                faces=z["faces"].astype(np.int32),
                lip_vertices=z["lip_vertices"].astype(np.int32),
                inner_lip_pair=z["inner_lip_pair"].astype(np.int32),
                mouth_corners=z["mouth_corners"].astype(np.int32) if "mouth_corners" in z else np.zeros(2, np.int32),
                rigid_vertices=z["rigid_vertices"].astype(np.int32) if "rigid_vertices" in z else np.zeros(0, np.int32),
            )


def default_topology() -> Topology:
    """The shipped MediaPipe-topology template (468 vertices), built by `imitator build-template`."""
    from imitator.assets import default_topology_path

    path = default_topology_path()
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; run `imitator build-template`.")
    return Topology.load(path)


def lip_distance(vertices: np.ndarray, inner_lip_pair) -> np.ndarray:
    """Distance (metres) between the upper and lower inner-lip midpoints, per frame. (T,V,3) -> (T,)."""
    upper, lower = int(inner_lip_pair[0]), int(inner_lip_pair[1])
    return np.linalg.norm(vertices[..., upper, :] - vertices[..., lower, :], axis=-1)
