"""Build the default template: mediapipe face mesh on a real photo, frontalised, metric, neutral.

`imitator build-template` runs this. Steps:
1. mediapipe 0.10.14 FaceMesh(refine_landmarks=True) on `skimage.data.astronaut()` (offline,
   models bundled) gives 478 landmarks; we keep the 468 mesh points.
2. Image coordinates -> our axes (+x subject's left, +y up, +z towards the viewer), with z
   in the same pixel units as x (mediapipe's relative depth).
3. Pose: the mesh is bilaterally symmetric, so we find mirror pairs and take the symmetry
   plane's normal as +x, the chin->forehead direction (orthogonalised) as +y.
4. Metric scale: inter-pupillary distance (iris centres) = 63 mm.
5. Neutralise: the photo smiles with teeth showing, so we run our own rig backwards: remove
   the smile, narrow the corners, close the jaw and the lips, leaving a ~0.4 mm inner gap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from imitator.face import mediapipe_mesh as mm
from imitator.face.topology import Topology

INTERPUPILLARY_M = 0.063


def detect_landmarks(image: np.ndarray) -> np.ndarray:
    """(478,3) landmarks in pixel units (x right, y down, z depth in x units)."""
    import mediapipe as mp  # heavy; only needed to rebuild the asset

    h, w = image.shape[:2]
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True, max_num_faces=2) as fm:
        res = fm.process(image)
    if not res.multi_face_landmarks:
        raise RuntimeError("no face found in the template photo")
    return np.array([[p.x * w, p.y * h, p.z * w] for p in res.multi_face_landmarks[0].landmark])


def mirror_pairs(points: np.ndarray) -> np.ndarray:
    """perm[i] = index of vertex i's mirror image across the x=0 plane (points roughly frontal)."""
    mirrored = points * np.array([-1.0, 1.0, 1.0])
    cost = np.linalg.norm(points[:, None, :] - mirrored[None, :, :], axis=-1)
    _, perm = linear_sum_assignment(cost)
    return perm


def frontalise(points: np.ndarray) -> np.ndarray:
    """Rotate/translate so the face is upright, frontal and centred on the nose tip."""
    p = points - points[1]
    for _ in range(3):  # symmetry pairs get better as the frame does
        perm = mirror_pairs(p)
        d = p - p[perm]
        d = d[np.linalg.norm(d, axis=1) > 1e-6 * np.abs(p).max()]
        d *= np.sign(d[:, 0])[:, None]
        x_axis = d.sum(0) / np.linalg.norm(d.sum(0))
        up = p[10] - p[152]
        y_axis = up - up.dot(x_axis) * x_axis
        y_axis /= np.linalg.norm(y_axis)
        z_axis = np.cross(x_axis, y_axis)
        R = np.stack([x_axis, y_axis, z_axis])
        p = p @ R.T
        mid = 0.5 * (p + p[perm] * np.array([-1.0, 1.0, 1.0]))  # symmetric part
        p = p - np.array([np.median(mid[:, 0] - p[:, 0]) * 0 + np.mean(p[:, 0] + p[perm, 0]) / 2, 0, 0])
    return p - p[1]


def neutralise(template: np.ndarray) -> np.ndarray:
    from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig

    out = template.astype(np.float64)
    for _ in range(3):  # the rig's fields depend on the shape; iterate to a fixed point
        rig = Rig(out)
        c = np.zeros(len(CONTROLS))
        # Corners: bring the smiling mouth width (~63 mm) towards a resting ~52 mm and down.
        half_w = 0.5 * abs(out[mm.MOUTH_CORNERS[1], 0] - out[mm.MOUTH_CORNERS[0], 0])
        corner_lift = 0.5 * (out[mm.MOUTH_CORNERS[0], 1] + out[mm.MOUTH_CORNERS[1], 1]) - 0.5 * (
            out[mm.INNER_LIP_PAIR[0], 1] + out[mm.INNER_LIP_PAIR[1], 1]
        )
        c[CONTROL_INDEX["smile_l"]] = c[CONTROL_INDEX["smile_r"]] = -np.clip(corner_lift / 4.5e-3, 0, 1.2) * 0.6
        c[CONTROL_INDEX["spread_l"]] = c[CONTROL_INDEX["spread_r"]] = -np.clip((half_w - 0.026) / 5.5e-3, 0, 1.5)
        gap = np.linalg.norm(out[mm.INNER_LIP_PAIR[0]] - out[mm.INNER_LIP_PAIR[1]])
        c[CONTROL_INDEX["jaw"]] = -min(float(gap) * 0.5 / (0.22 * 0.08), 0.45)
        c[CONTROL_INDEX["close"]] = 1.0
        out = rig.deform(c[None], residual_gap=0.4e-3, upper_share=0.4)[0].astype(np.float64)
    return out.astype(np.float32)


def build_topology(image: np.ndarray | None = None) -> Topology:
    if image is None:
        import skimage.data

        image = skimage.data.astronaut()
    lm = detect_landmarks(image)
    pts = np.stack([lm[:, 0], -lm[:, 1], -lm[:, 2]], axis=1)  # -> +x right of image, +y up, +z to camera
    iris = pts[list(mm.IRIS_CENTRES)]
    pts = pts[: mm.NUM_VERTICES]
    # Frontalise with the iris points carried along for the metric scale.
    allp = frontalise(np.concatenate([pts, iris]))
    pts, iris = allp[: mm.NUM_VERTICES], allp[mm.NUM_VERTICES :]
    pts = pts * (INTERPUPILLARY_M / np.linalg.norm(iris[0] - iris[1]))
    template = neutralise(pts)
    return Topology(
        name="mediapipe468",
        template=template.astype(np.float32),
        faces=mm.tessellation_triangles(),
        lip_vertices=mm.lip_contour_vertices(),
        inner_lip_pair=np.array(mm.INNER_LIP_PAIR, dtype=np.int32),
        mouth_corners=np.array(mm.MOUTH_CORNERS, dtype=np.int32),
        rigid_vertices=np.array(mm.RIGID_VERTICES, dtype=np.int32),
    )


def build_and_save(out: Path) -> Topology:
    topo = build_topology()
    topo.save(out)
    t = topo.template
    print(
        f"wrote {out}: {t.shape[0]} vertices, {topo.faces.shape[0]} triangles, "
        f"mouth width {1000 * abs(t[291, 0] - t[61, 0]):.1f} mm, inner-lip gap "
        f"{1000 * np.linalg.norm(t[13] - t[14]):.2f} mm"
    )
    return topo
