"""The articulatory rig and the shipped template."""

import numpy as np
import pytest

from imitator.corpus.style import animate, identity_template, sample_identity, sample_style
from imitator.face import mediapipe_mesh as mm
from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig
from imitator.face.topology import default_topology


@pytest.fixture(scope="module")
def topo():
    return default_topology()


@pytest.fixture(scope="module")
def rig(topo):
    return Rig(topo.template)


def test_template_is_metric_frontal_and_neutral(topo):
    t = topo.template
    assert t.shape == (468, 3) and topo.faces.shape == (852, 3)
    # Inter-ocular (eye centres from the eye-corner midpoints) about 63 mm.
    right_eye = 0.5 * (t[33] + t[133])
    left_eye = 0.5 * (t[263] + t[362])
    assert 0.055 < np.linalg.norm(left_eye - right_eye) < 0.07
    assert abs(right_eye[1] - left_eye[1]) < 1.5e-3  # upright
    assert left_eye[0] > right_eye[0]  # +x is the subject's left
    assert np.linalg.norm(t[13] - t[14]) < 1e-3  # lips closed
    width = abs(t[291, 0] - t[61, 0])
    assert 0.045 < width < 0.056  # corners at rest, not smiling
    corners_y = 0.5 * (t[61, 1] + t[291, 1])
    assert abs(corners_y - 0.5 * (t[13, 1] + t[14, 1])) < 2.5e-3


def test_controls_move_the_right_places(rig, topo):
    def pose(**kw):
        c = np.zeros(len(CONTROLS))
        for k, v in kw.items():
            c[CONTROL_INDEX[k]] = v
        return rig.deform(c[None])[0]

    rest = pose()
    np.testing.assert_allclose(rest, topo.template, atol=1e-7)
    opened = pose(jaw=1.0)
    assert rig.inner_gap(opened) > 0.012
    rigid = list(mm.RIGID_VERTICES)
    assert np.abs(opened[rigid] - rest[rigid]).max() < 1e-4  # the upper face does not move
    assert opened[152, 1] < rest[152, 1] - 0.008  # the chin drops
    sealed = pose(jaw=0.9, close=1.0)
    assert rig.inner_gap(sealed) <= 0.5e-3
    rounded = pose(round_l=1.0, round_r=1.0)
    assert abs(rounded[291, 0] - rounded[61, 0]) < abs(rest[291, 0] - rest[61, 0]) - 0.01
    assert rounded[0, 2] > rest[0, 2] + 0.004  # protrusion
    left_only = pose(smile_l=1.0)
    assert left_only[291, 1] - rest[291, 1] > 0.003 and abs(left_only[61, 1] - rest[61, 1]) < 0.001


def test_bilabials_close_and_open_vowels_open_in_every_style(rig, topo):
    # "a map by Bob": hand-timed phones, many random styles/identities.
    phones = ["sil", "AH", "M", "AE", "P", "B", "AY", "B", "AA", "B", "sil"]
    d = [0.15, 0.08, 0.07, 0.09, 0.08, 0.07, 0.12, 0.06, 0.1, 0.09, 0.2]
    ends = np.cumsum(d)
    times = np.stack([ends - d, ends], 1)
    T = int(round(ends[-1] * 30))
    rng = np.random.default_rng(3)
    for _ in range(25):
        style = sample_style(rng)
        tpl = identity_template(topo.template, sample_identity(rng))
        gap = rig.inner_gap(animate(rig, tpl, phones, times, T, 30, style))
        for p, (a, b) in zip(phones, times, strict=True):
            frames = np.arange(int(np.ceil(a * 30)), int(np.floor(b * 30)) + 1)
            if p in ("M", "B", "P"):
                end = b if p == "M" else a + 0.75 * (b - a)
                fr = np.arange(int(np.ceil(a * 30)), int(np.floor(end * 30)) + 1)
                fr = fr if len(fr) else np.array([int(round(a * 30))])
                assert gap[fr].max() <= 1e-3, (p, a, gap[fr])
            if p in ("AA", "AE", "AH", "AY") and len(frames):
                assert gap[frames].max() > 5e-3, (p, a, gap[frames].max())
