"""Static facts about the MediaPipe face-mesh topology (468 vertices).

The triangles are parsed from the *source text* of mediapipe's `face_mesh_connections.py`:
FACEMESH_TESSELATION is written there as consecutive edge triplets (a,b),(b,c),(c,a), an
order the frozenset itself loses. We read the source with `ast`, so nothing is imported
from mediapipe (and no protobuf) just to get the faces.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import numpy as np

NUM_VERTICES = 468

# Lip contours, in order from the subject's right corner (image left) to the left corner.
OUTER_UPPER = [61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291]
OUTER_LOWER = [61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291]
INNER_UPPER = [78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308]
INNER_LOWER = [78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308]
INNER_LIP_PAIR = (13, 14)
MOUTH_CORNERS = (61, 291)
INNER_CORNERS = (78, 308)
# Points that stay put while speaking: forehead, nose bridge, temples, upper eye sockets.
RIGID_VERTICES = [
    10,
    151,
    9,
    8,
    168,
    6,
    197,
    109,
    338,
    67,
    297,
    103,
    332,
    54,
    284,
    21,
    251,
    71,
    301,
    139,
    368,
    162,
    389,
    127,
    356,
]
IRIS_CENTRES = (468, 473)  # with refine_landmarks=True: subject's right, subject's left


def _connections_source() -> str:
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("mediapipe is not installed; the shipped assets/topology_mediapipe.npz has the faces.")
    path = Path(list(spec.submodule_search_locations)[0]) / "python" / "solutions" / "face_mesh_connections.py"
    return path.read_text()


def tessellation_triangles() -> np.ndarray:
    """(F,3) int32 triangles of the face mesh (holes at mouth and eyes), consistently wound."""
    tree = ast.parse(_connections_source())
    edges = None
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "FACEMESH_TESSELATION":
            call = node.value  # frozenset([(a, b), ...])
            assert isinstance(call, ast.Call) and isinstance(call.args[0], (ast.List, ast.Tuple, ast.Set))
            edges = [tuple(ast.literal_eval(e)) for e in call.args[0].elts]
    if edges is None:
        raise RuntimeError("FACEMESH_TESSELATION not found in mediapipe source")
    if len(edges) % 3:
        raise RuntimeError(f"unexpected edge count {len(edges)} in FACEMESH_TESSELATION")
    tris = []
    for k in range(0, len(edges), 3):
        (a, b), (b2, c), (c2, a2) = edges[k : k + 3]
        if not (b == b2 and c == c2 and a == a2):
            raise RuntimeError(f"edges {k}..{k + 2} are not a triangle: {edges[k : k + 3]}")
        tris.append((a, b, c))
    return np.asarray(tris, dtype=np.int32)


def lip_contour_vertices() -> np.ndarray:
    return np.unique(np.array(OUTER_UPPER + OUTER_LOWER + INNER_UPPER + INNER_LOWER, dtype=np.int32))


def one_ring(faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Vertices sharing a triangle with any of `vertices` (including them)."""
    vs = set(int(v) for v in vertices)
    mask = np.isin(faces, list(vs)).any(axis=1)
    return np.unique(np.concatenate([faces[mask].ravel(), np.asarray(list(vs))])).astype(np.int32)


# Eyelid contours (MediaPipe's FACEMESH_LEFT_EYE / RIGHT_EYE), outer corner to inner corner; "RIGHT" = the
# subject's right eye (image left, -x). The contours share their corners.
RIGHT_EYE_UPPER = [33, 246, 161, 160, 159, 158, 157, 173, 133]
RIGHT_EYE_LOWER = [33, 7, 163, 144, 145, 153, 154, 155, 133]
LEFT_EYE_UPPER = [263, 466, 388, 387, 386, 385, 384, 398, 362]
LEFT_EYE_LOWER = [263, 249, 390, 373, 374, 380, 381, 382, 362]
RIGHT_EYELID_PAIR = (159, 145)  # upper / lower lid midpoints: the eyelid gap
LEFT_EYELID_PAIR = (386, 374)
# Brows (FACEMESH_RIGHT_EYEBROW / LEFT_EYEBROW), outer end to inner end: the upper and lower edge.
RIGHT_BROW_UPPER = [70, 63, 105, 66, 107]
RIGHT_BROW_LOWER = [46, 53, 52, 65, 55]
LEFT_BROW_UPPER = [300, 293, 334, 296, 336]
LEFT_BROW_LOWER = [276, 283, 282, 295, 285]
# The nose wings (alae), subject's right then left.
RIGHT_NOSE_WING = [48, 115, 220, 64, 98]
LEFT_NOSE_WING = [278, 344, 440, 294, 327]
