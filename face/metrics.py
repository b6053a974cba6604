"""Numpy evaluation metrics shared by every benchmark (no torch).

Inputs are vertex sequences ``pred`` / ``gt`` of shape (T, V, 3) in **metres**; every
metric returns **millimetres** (except ``closure_recall``, a share in [0, 1]).

Definitions (the field is inconsistent, so these are fixed here and used everywhere):

* ``l2_face_mm``   mean over frames and vertices of the per-vertex Euclidean (L2) distance.
* ``l2_lip_mm``    the same, averaged over the lip vertices only (the *true* lip mean; the
                   Imitator reference code divides the lip sum by all V vertices, which
                   dilutes it by L/V; we do not).
* ``lipsync_mm``   LVE (MeshTalk / FaceFormer): per frame the *maximum* L2 error over the lip
                   vertices, averaged over frames. Not squared (some codebases report the
                   squared max; ours is a distance in mm).
* ``dtw_mm``       dynamic time warping between the two sequences. Per-frame-pair cost
                   c(i, j) = mean over the vertex set of ||pred_i,v - gt_j,v|| (mm). Steps
                   (1,1), (1,0), (0,1); the path runs from (0,0) to (T1-1, T2-1); the optimal
                   path is the one of minimal *summed* cost (ties prefer the diagonal), and the
                   reported value is that sum divided by the path's length (number of cells).
                   Unit mm; identical sequences give exactly 0; always <= the frame-wise L2
                   when T1 == T2 (the diagonal is one admissible path).
  ``f_dtw_mm`` is dtw over all vertices, ``lip_dtw_mm`` over the lip vertices.
* ``fdd_mm``       upper-face dynamics deviation (CodeTalker): per vertex, the std over time of
                   the motion magnitude ||x_t,v - template_v||; averaged over the upper-face
                   vertices; FDD = mean_std(gt) - mean_std(pred) (signed, as in CodeTalker:
                   positive = prediction too static). CodeTalker uses the *squared* magnitude;
                   we use the plain magnitude so the unit is mm.
* ``lip_distance_curve_mm`` distance between upper and lower inner-lip midpoints per frame.
* ``closure_recall`` share of labelled bilabial closures (frame indices) where the predicted
                   lip distance, minimum over the label frame +-2 frames, is <= ``threshold_mm``
                   (default 2 mm: on both our rig and FLAME a closed mouth sits well below
                   1 mm and a just-open one above 3 mm).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

MM = 1000.0
CLOSURE_THRESHOLD_MM = 2.0
CLOSURE_TOLERANCE_FRAMES = 2

__all__ = [
    "l2_face_mm",
    "l2_lip_mm",
    "lipsync_mm",
    "dtw_mm",
    "f_dtw_mm",
    "lip_dtw_mm",
    "fdd_mm",
    "lip_distance_curve_mm",
    "lip_distance_error_mm",
    "closure_recall",
    "evaluate_sequence",
    "upper_face_vertices",
    "CLOSURE_THRESHOLD_MM",
]


def _check(pred: np.ndarray, gt: np.ndarray, same_length: bool = True) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 3 or gt.ndim != 3 or pred.shape[-1] != 3 or gt.shape[-1] != 3:
        raise ValueError(f"expected (T,V,3) arrays, got {pred.shape} and {gt.shape}")
    if pred.shape[1] != gt.shape[1]:
        raise ValueError(f"vertex counts differ: {pred.shape[1]} vs {gt.shape[1]}")
    if same_length and pred.shape[0] != gt.shape[0]:
        raise ValueError(f"frame counts differ: {pred.shape[0]} vs {gt.shape[0]} (trim before evaluating)")
    return pred, gt


def _idx(vertices) -> np.ndarray | slice:
    if vertices is None:
        return slice(None)
    v = np.asarray(vertices, dtype=np.int64).reshape(-1)
    if v.size == 0:
        raise ValueError("empty vertex set")
    return v


def _per_vertex_err_mm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred - gt, axis=-1) * MM  # (T, V)


def l2_face_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean over frames and all vertices of the L2 vertex error, mm."""
    pred, gt = _check(pred, gt)
    return float(_per_vertex_err_mm(pred, gt).mean())


def l2_lip_mm(pred: np.ndarray, gt: np.ndarray, lip_vertices) -> float:
    """Mean over frames and lip vertices of the L2 vertex error, mm (true lip mean, not divided by V)."""
    pred, gt = _check(pred, gt)
    idx = _idx(lip_vertices)
    return float(_per_vertex_err_mm(pred[:, idx], gt[:, idx]).mean())


def lipsync_mm(pred: np.ndarray, gt: np.ndarray, lip_vertices) -> float:
    """Lip-sync / LVE: mean over frames of the per-frame max L2 lip-vertex error, mm (NOT squared)."""
    pred, gt = _check(pred, gt)
    idx = _idx(lip_vertices)
    return float(_per_vertex_err_mm(pred[:, idx], gt[:, idx]).max(axis=1).mean())


def _dtw_cost_matrix_mm(a: np.ndarray, b: np.ndarray, max_bytes: int = 64 << 20) -> np.ndarray:
    """C[i, j] = mean_v ||a_i,v - b_j,v|| in mm, computed in row chunks to bound memory."""
    # float32 mm values, coordinates split into contiguous (T, V) planes: ~1e-7 relative error, ~2x faster
    pa = [np.ascontiguousarray(a[..., k] * MM, dtype=np.float32) for k in range(3)]
    pb = [np.ascontiguousarray(b[..., k] * MM, dtype=np.float32) for k in range(3)]
    t1, v = pa[0].shape
    t2 = pb[0].shape[0]
    cost = np.empty((t1, t2), dtype=np.float64)
    rows = max(1, int(max_bytes // max(1, t2 * v * 4 * 2)))
    for s in range(0, t1, rows):
        sq = None
        for k in range(3):
            d = pa[k][s : s + rows, None, :] - pb[k][None, :, :]  # (r, T2, V)
            np.square(d, out=d)
            sq = d if sq is None else np.add(sq, d, out=sq)
        assert sq is not None  # the three planes were summed
        np.sqrt(sq, out=sq)
        cost[s : s + rows] = sq.mean(axis=2, dtype=np.float64)
    return cost


def dtw_path_cost(cost: np.ndarray) -> float:
    """Length-normalised DTW over a (T1, T2) cost matrix: min summed cost / number of path cells.

    Dynamic programme over anti-diagonals (vectorised per diagonal, O(T1*T2) work, T1+T2 numpy steps).
    """
    cost = np.asarray(cost, dtype=np.float64)
    t1, t2 = cost.shape
    if t1 == 0 or t2 == 0:
        raise ValueError("empty sequence")
    acc = np.full((t1 + 1, t2 + 1), np.inf)
    length = np.zeros((t1 + 1, t2 + 1), dtype=np.int64)
    acc[0, 0] = 0.0
    for k in range(2, t1 + t2 + 1):  # k = i + j in 1-based indices
        i = np.arange(max(1, k - t2), min(t1, k - 1) + 1)
        j = k - i
        cand = np.stack([acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]])  # diag first: wins ties
        lens = np.stack([length[i - 1, j - 1], length[i - 1, j], length[i, j - 1]])
        choice = np.argmin(cand, axis=0)
        cols = np.arange(i.size)
        acc[i, j] = cand[choice, cols] + cost[i - 1, j - 1]
        length[i, j] = lens[choice, cols] + 1
    return float(acc[t1, t2] / length[t1, t2])


def dtw_mm(pred: np.ndarray, gt: np.ndarray, vertices=None) -> float:
    """DTW distance (mm) over ``vertices`` (all if None); see the module docstring for the definition.

    Sequences may differ in length. Cost: O(T1*T2*|vertices|) for the cost matrix.
    """
    pred, gt = _check(pred, gt, same_length=False)
    idx = _idx(vertices)
    return dtw_path_cost(_dtw_cost_matrix_mm(pred[:, idx], gt[:, idx]))


def f_dtw_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Face DTW: ``dtw_mm`` over all vertices."""
    return dtw_mm(pred, gt, None)


def lip_dtw_mm(pred: np.ndarray, gt: np.ndarray, lip_vertices) -> float:
    """Lip DTW: ``dtw_mm`` over the lip vertices."""
    return dtw_mm(pred, gt, lip_vertices)


def fdd_mm(pred: np.ndarray, gt: np.ndarray, vertices=None, template: np.ndarray | None = None) -> float:
    """Upper-face dynamics deviation (CodeTalker), mm, signed: mean_v std_t|gt - tpl| - mean_v std_t|pred - tpl|.

    ``vertices``: the upper-face set (all vertices if None). ``template``: (V,3) neutral face; if None the
    ground truth's temporal mean is used as the reference for both sequences.
    """
    pred, gt = _check(pred, gt, same_length=False)
    idx = _idx(vertices)
    ref = gt.mean(axis=0) if template is None else np.asarray(template, dtype=np.float64)
    ref = ref[idx]

    def dyn(x: np.ndarray) -> float:
        mag = np.linalg.norm(x[:, idx] - ref[None], axis=-1) * MM  # (T, |S|)
        return float(mag.std(axis=0).mean())

    return dyn(gt) - dyn(pred)


def lip_distance_curve_mm(verts: np.ndarray, inner_lip_pair) -> np.ndarray:
    """(T,V,3) m -> (T,) mm: distance between the upper and lower inner-lip midpoints per frame."""
    verts = np.asarray(verts, dtype=np.float64)
    up, low = int(inner_lip_pair[0]), int(inner_lip_pair[1])
    return np.linalg.norm(verts[..., up, :] - verts[..., low, :], axis=-1) * MM


def lip_distance_error_mm(pred: np.ndarray, gt: np.ndarray, inner_lip_pair) -> float:
    """Mean absolute difference of the predicted and true lip distance curves, mm (common prefix)."""
    a, b = lip_distance_curve_mm(pred, inner_lip_pair), lip_distance_curve_mm(gt, inner_lip_pair)
    t = min(a.shape[0], b.shape[0])
    return float(np.abs(a[:t] - b[:t]).mean())


def closure_recall(
    pred_verts: np.ndarray,
    closure_frames,
    inner_lip_pair,
    threshold_mm: float = CLOSURE_THRESHOLD_MM,
    tolerance_frames: int = CLOSURE_TOLERANCE_FRAMES,
) -> float:
    """Share of labelled closures reproduced by the prediction.

    A closure at frame c counts when min(lip distance of ``pred_verts`` over frames
    [c - tolerance, c + tolerance], clipped to the sequence) <= ``threshold_mm``. Closure frames
    outside the sequence are ignored. Returns NaN when there is no closure to score.

    Caveat: a mouth that never opens scores 1.0 (our neutral template's lips are 0.16 mm apart), so report it
    next to a metric that punishes a static mouth, e.g. ``lip_distance_error_mm`` or Lip-DTW.
    """
    curve = lip_distance_curve_mm(pred_verts, inner_lip_pair)
    t = curve.shape[0]
    frames = [int(c) for c in np.asarray(closure_frames).reshape(-1) if 0 <= int(c) < t]
    if not frames:
        return float("nan")
    hits = 0
    for c in frames:
        lo, hi = max(0, c - tolerance_frames), min(t, c + tolerance_frames + 1)
        hits += bool(curve[lo:hi].min() <= threshold_mm)
    return hits / len(frames)


def _get(obj: Any, name: str, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def upper_face_vertices(template: np.ndarray, lip_vertices) -> np.ndarray:
    """Default upper-face set: template vertices strictly above (+y) the highest lip vertex."""
    template = np.asarray(template)
    lips = np.asarray(lip_vertices, dtype=np.int64).reshape(-1)
    top = template[lips, 1].max()
    return np.flatnonzero(template[:, 1] > top).astype(np.int64)


def evaluate_sequence(
    pred: np.ndarray,
    gt: np.ndarray,
    topo_like: Any,
    closure_frames: Sequence[int] | np.ndarray | None = None,
    threshold_mm: float = CLOSURE_THRESHOLD_MM,
) -> dict[str, float]:
    """All metrics for one sequence.

    ``topo_like``: a face.topology.Topology or any object/dict with ``lip_vertices`` and ``inner_lip_pair``
    (optional ``template`` (V,3) and ``upper_face_vertices``). If lengths differ, the frame-wise metrics use
    the common prefix; DTW uses the full sequences. FDD uses ``upper_face_vertices`` if given, else the
    vertices above the lips in ``template`` (all vertices when there is no template).
    """
    pred, gt = _check(pred, gt, same_length=False)
    lips = np.asarray(_get(topo_like, "lip_vertices"), dtype=np.int64)
    pair = np.asarray(_get(topo_like, "inner_lip_pair"), dtype=np.int64)
    template = _get(topo_like, "template")
    upper = _get(topo_like, "upper_face_vertices")
    if upper is None and template is not None:
        upper = upper_face_vertices(template, lips)
        if upper.size == 0:
            upper = None
    t = min(pred.shape[0], gt.shape[0])
    p, g = pred[:t], gt[:t]
    return {
        "l2_face_mm": l2_face_mm(p, g),
        "l2_lip_mm": l2_lip_mm(p, g, lips),
        "f_dtw_mm": f_dtw_mm(pred, gt),
        "lip_dtw_mm": lip_dtw_mm(pred, gt, lips),
        "lipsync_mm": lipsync_mm(p, g, lips),
        "fdd_mm": fdd_mm(pred, gt, upper, template),
        "closure_recall": (
            closure_recall(pred, closure_frames, pair, threshold_mm) if closure_frames is not None else float("nan")
        ),
    }
