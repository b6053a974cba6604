"""Hand-computed checks for face/metrics.py (inputs metres, outputs mm)."""

import numpy as np
import pytest

from imitator.face import metrics as M

MMt = 1e-3  # one millimetre in metres


def _pair():
    gt = np.zeros((2, 3, 3))
    pred = np.zeros((2, 3, 3))
    pred[0, 0] = [1 * MMt, 0, 0]  # 1 mm
    pred[0, 1] = [0, 2 * MMt, 0]  # 2 mm
    pred[1, 0] = [3 * MMt, 4 * MMt, 0]  # 5 mm
    return pred, gt  # per-vertex errors: [[1,2,0],[5,0,0]] mm


def test_l2_face_and_lip_not_diluted():
    pred, gt = _pair()
    assert M.l2_face_mm(pred, gt) == pytest.approx(8 / 6)
    # true lip mean over lip vertices {0,1}: (1+2+5+0)/4; the diluted version would be 8/6
    assert M.l2_lip_mm(pred, gt, [0, 1]) == pytest.approx(2.0)
    assert M.l2_lip_mm(pred, gt, [2]) == pytest.approx(0.0)


def test_lipsync_is_mean_of_per_frame_max_not_squared():
    pred, gt = _pair()
    assert M.lipsync_mm(pred, gt, [0, 1]) == pytest.approx((2 + 5) / 2)


def _x_seq(xs_mm):
    a = np.zeros((len(xs_mm), 1, 3))
    a[:, 0, 0] = np.asarray(xs_mm) * MMt
    return a


def test_dtw_hand_computed():
    # C = |a_i - b_j| = [[0,0,1],[1,1,0],[2,2,1]]; best path (0,0)(0,1)(1,2)(2,2): sum 1, length 4
    a, b = _x_seq([0, 1, 2]), _x_seq([0, 0, 1])
    assert M.dtw_mm(a, b) == pytest.approx(0.25)
    assert M.l2_face_mm(a, b) == pytest.approx(2 / 3)


def test_dtw_identical_is_zero_and_cost_matrix():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 4, 3)) * MMt
    assert M.f_dtw_mm(x, x) == pytest.approx(0.0, abs=1e-12)
    assert M.lip_dtw_mm(x, x, [1, 2]) == pytest.approx(0.0, abs=1e-12)
    c = M._dtw_cost_matrix_mm(x, x[::-1].copy(), max_bytes=1)  # forces 1-row chunks
    ref = np.linalg.norm(x[:, None] - x[::-1][None], axis=-1).mean(-1) * 1000
    np.testing.assert_allclose(c, ref)


def test_dtw_time_shift_smaller_than_framewise():
    t = np.arange(60)
    xs = 5 * np.sin(2 * np.pi * t / 20)
    gt = _x_seq(xs)
    pred = _x_seq(np.roll(xs, 3))
    framewise = M.l2_face_mm(pred, gt)
    dtw = M.f_dtw_mm(pred, gt)
    assert dtw < 0.5 * framewise
    assert dtw >= 0


def test_dtw_unequal_lengths_and_speed():
    import time

    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 20, 3)) * MMt
    b = rng.normal(size=(280, 20, 3)) * MMt
    t0 = time.perf_counter()
    v = M.dtw_mm(a, b)
    assert np.isfinite(v) and v > 0
    assert time.perf_counter() - t0 < 5.0


def test_fdd_hand_computed():
    gt = _x_seq([0, 2])  # magnitudes 0, 2 mm -> std 1
    pred = _x_seq([0, 0])  # static -> std 0
    tpl = np.zeros((1, 3))
    assert M.fdd_mm(pred, gt, template=tpl) == pytest.approx(1.0)
    assert M.fdd_mm(gt, gt, template=tpl) == pytest.approx(0.0)


def _lips(dist_mm):
    v = np.zeros((len(dist_mm), 2, 3))
    v[:, 1, 1] = -np.asarray(dist_mm) * MMt
    return v


def test_lip_distance_curve_and_closure_recall():
    d = [10, 10, 10, 1.5, 10, 10, 10, 10, 10, 3.0]
    v = _lips(d)
    np.testing.assert_allclose(M.lip_distance_curve_mm(v, [0, 1]), d)
    # closure at 5: min over 3..7 = 1.5 -> hit; closure at 0: min over 0..2 = 10 -> miss; at 9: 3.0 -> miss
    assert M.closure_recall(v, [5, 0, 9], [0, 1]) == pytest.approx(1 / 3)
    assert M.closure_recall(v, [5, 0, 9], [0, 1], threshold_mm=3.0) == pytest.approx(2 / 3)
    assert np.isnan(M.closure_recall(v, [], [0, 1]))


def test_evaluate_sequence_keys():
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(12, 5, 3)) * MMt
    gt[:, 4, 1] += 0.05  # an "upper face" vertex above the lips
    pred = gt + rng.normal(size=gt.shape) * 0.1 * MMt
    topo = {"lip_vertices": np.array([0, 1]), "inner_lip_pair": np.array([0, 1]), "template": gt.mean(0)}
    out = M.evaluate_sequence(pred, gt, topo, closure_frames=[3, 8])
    assert set(out) == {"l2_face_mm", "l2_lip_mm", "f_dtw_mm", "lip_dtw_mm", "lipsync_mm", "fdd_mm", "closure_recall"}
    assert out["f_dtw_mm"] <= out["l2_face_mm"] + 1e-12
    assert out["lip_dtw_mm"] <= out["l2_lip_mm"] + 1e-12
    assert out["l2_lip_mm"] <= out["lipsync_mm"] + 1e-12
    assert 0.0 <= out["closure_recall"] <= 1.0


def test_lip_distance_error():
    a, b = _lips([1, 2, 3]), _lips([1, 4, 0])
    assert M.lip_distance_error_mm(a, b, [0, 1]) == pytest.approx((0 + 2 + 3) / 3)
