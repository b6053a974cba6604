"""benchmarks/lift_flow.py's oracle: the true motion of the texture under a point, carried by its triangle."""

import numpy as np

from imitator.face import mediapipe_mesh as mm
from imitator.face.topology import default_topology


def test_texture_motion_is_carried_by_the_containing_triangle():
    """On the frontal projection of the face mesh. Where the face's sides fold over, or the closed lips touch, a
    point lies in several triangles; the outer lips are checked (flow points; the inner lip is never tracked)."""
    from benchmarks.lift_flow import texture_motion

    faces = default_topology().faces
    rng = np.random.default_rng(0)
    ref = default_topology().template[:, :2].astype(np.float64) * 1000.0  # mm
    moved = ref + rng.normal(0, 0.2, ref.shape)
    true_pts = np.stack([ref, moved])
    lips = np.unique(mm.OUTER_UPPER + mm.OUTER_LOWER)
    at_lips = texture_motion(ref[lips], true_pts, 0)
    np.testing.assert_allclose(at_lips[1], (moved - ref)[lips], atol=1e-9)  # a vertex moves as itself
    np.testing.assert_allclose(at_lips[0], 0.0, atol=1e-12)
    inner = np.unique(mm.INNER_UPPER + mm.INNER_LOWER)
    tri = faces[np.flatnonzero(np.isin(faces, lips).any(1) & ~np.isin(faces, inner).any(1))[0]]  # on the lips
    got = texture_motion(ref[tri].mean(0, keepdims=True), true_pts, 0)
    np.testing.assert_allclose(got[1, 0], (moved - ref)[tri].mean(0), atol=1e-9)  # its centroid, as their mean
