"""Model-based lift of 2-D face landmarks to 3-D motion (the video enrolment's geometry step).

mediapipe's landmarks are good in the image plane and poor in depth, and even in the image plane they
follow the mouth's motion only partly (on the benchmark fixture its right mouth corner moves 0.14 of
the true distance). Reading 3-D vertices straight off mediapipe therefore hands the adaptation the
tracker's errors as "style". This module treats the video the way a 3DMM face tracker does:

1. **Head pose from 2-D only.** A weak-perspective pose (rotation, scale, 2-D shift) fitted to the
   upper face (everything above the nose base), with depth taken from the model's template, not from
   mediapipe's z. Initialised from the 3-D similarity fit.
2. **Neutral face.** x/y of the back-projected landmarks in the most-closed frames, depth from the
   template (monocular video carries no usable depth for it).
3. **Photometric motion (optical flow).** Pyramidal Lucas-Kanade from one closed-mouth reference
   frame to every frame, forward-backward checked, at the landmark positions; the inner-lip contour
   (its texture vanishes when the mouth opens) and the face's outline (the window straddles the
   silhouette) are left out. Flow measures where texture moved, which the landmark regressor does not.
   The head pose is refitted to the flow-tracked upper face (mediapipe's upper-face landmarks shift a
   little with the jaw).
4. **Expression fit.** Per frame, the coefficients of a linear expression basis (PCA of the training
   corpus's motion, shipped with the model as ``expression_basis.npz``) are the MAP fit to both the
   landmarks (loose, sigma ~9 mm) and the accepted flow points (tight, ~0.18 mm) under a Gaussian
   prior with the basis's variances. The output is template + basis motion: depth and the untracked
   inner lip come from what the basis has learned goes with the observed motion.
5. **The lips' flow again, against the fit.** Each frame's lips are warped back to the reference by the fitted
   mesh's motion and the dense flow measures only what is left (FlowTracker.refine_lips); the fit runs again on
   those tracks. Flow smooths a large motion into its surroundings and under-reads it; a small residual's
   under-read is small.

Honest limits: the basis spans the *synthetic* corpus's rig motion. On the fixture (also rig motion)
that is a perfect fit; a real person's motion outside that span is lost, and a FLAME-based model would
ship FLAME's expression basis instead. Flow on the fixture (a pure image warp) is close to ideal; on
real skin and lips (shading, lip rolling) it is noisier, and the forward-backward check drops what it
cannot follow. The fixture is itself a piecewise-affine warp of one photo by a mesh, so step 5's warp-back (over
mediapipe's triangles, not the fixture's) suits it better than it suits real lips, which roll, show teeth and
shade: there the residual is larger and the gain likely smaller (unmeasured: no real talking video with 3-D truth).
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imitator.face import mediapipe_mesh as mm

BASIS_FILE = "expression_basis.npz"
POSE_CHUNK = 1024  # frames per batched pose fit


@dataclass(frozen=True)
class LiftConfig:
    components: int = 20  # expression components used (99.99% of the corpus's motion variance)
    landmark_sigma_mm: float = 9.0  # mediapipe landmarks: loose (systematic errors of several mm)
    # accepted flow points: tight. With the lips' dense flow at full resolution, tighter than the 0.35 mm that suited
    # half-resolution flow (bench-enrol's 8 hold videos, video profiles: 0.35 / 0.25 / 0.18 / 0.12 mm gave 0.889 /
    # 0.881 / 0.874 / 0.870 mm; docs/results/enrolment-history.md, "Full-resolution lip flow").
    flow_sigma_mm: float = 0.18
    flow_window_px: int = 11  # LK's window (15 before: 0.897 -> 0.889 mm, same measurement)
    flow_max_fb_px: float = 1.0  # forward-backward disagreement above this: the point is not used
    flow_min_eigen: float = 1e-3  # LK's texture test (cv2 minEigThreshold): flat skin is not tracked
    # Dense (DIS, OpenCV's medium preset) flow on a box around the lips, forward-backward checked like LK's, in
    # place of LK's tracks there. LK's 15 px windows straddle the opening mouth and are refused in most frames
    # of speech; measured on bench-enrol's 8 fixture videos (docs/results/enrolment-history.md,
    # "Dense flow on the lips").
    lip_dense_flow: bool = True
    # the dense box: the lips' extent plus this share of the mouth's width (0.45 before the full-resolution flow;
    # then 0.3 measured better and cheaper: video profiles 0.857 -> 0.852 mm on seed 7717, 1.028 -> 1.022 on 4242;
    # 0.2: 0.866)
    lip_box_margin: float = 0.3
    # The dense flow's finest pyramid level (DIS's finest scale): 0 is the image's own resolution; the medium
    # preset's 1 (half resolution) smoothed the lips' motion into the skin's and under-read it (same measurement:
    # video profiles 0.943 -> 0.897 mm, tracked motion 0.700 -> 0.665 mm; tracking takes 1.1-1.25x as long with
    # the 0.3 box, 1.4-1.6x with the 0.45 one).
    lip_flow_finest_scale: int = 0
    # Second passes of the lips' dense flow (FlowTracker.refine_lips): each frame's lips warped back to the reference
    # by the first lift's fitted motion, DIS on what motion is left, the lift run again. Flow smooths a large motion
    # into its surroundings and under-reads it; what is left after the model's warp is small. Measured in
    # docs/results/enrolment-history.md ("Lip flow refined against the fitted motion"); 0: one pass, as before
    # 2026-12-24.
    lip_refine_passes: int = 1
    neutral_share: float = 0.15  # share of most-closed frames that make the neutral face
    reference_window: int = 30  # the flow reference is the most closed frame among the first ones
    pose_from_flow: bool = True  # head pose from the flow-tracked upper face where enough of it is tracked
    min_pose_flow_points: int = 30
    # Where zero displacement is: a speaking video never shows the neutral face, so how much of the face's
    # constant posture is "neutral" and how much is motion is not observable. "closed": the most closed
    # frames' face is the neutral (they then have no motion; but pressed lips, a resting jaw and a habitual
    # smile are motion). "prior": the clip's mean expression is the prior's mean (the MAP level).
    neutral_level: str = "prior"
    # Share of that level then taken from what the generic style does on the clip's own speech instead
    # (blend_neutral_level; the enrolment worker applies it): two estimates of an unobservable quantity with
    # different errors. Measured in docs/results/enrolment-history.md ("The neutral level of a video").
    generic_level_share: float = 0.5
    # With a neutral hold, the motion's depth is predicted again from its x/y (depth_from_image_motion) under the
    # expression prior at this x/y noise; 0: the lift's own depth is kept. Measured in docs/results/enrolment-history.md
    # ("Depth from the image motion").
    depth_from_xy_sigma_mm: float = 0.7
    # Flow points are weighted robustly (Cauchy, iteratively reweighted): a point whose track disagrees with the
    # expression that the others agree on (a window straddling the opening mouth, skin without texture, a track
    # that slipped) is down-weighted, at this many flow sigmas of disagreement, over this many refits (0: every
    # accepted point counts fully). Measured in docs/results/enrolment-history.md ("Robust flow weights").
    flow_robust_scale: float = 2.0
    flow_robust_iterations: int = 3

    def __post_init__(self):
        if self.neutral_level not in ("closed", "prior"):
            raise ValueError(f"neutral_level must be 'closed' or 'prior', not {self.neutral_level!r}")
        if self.lip_refine_passes < 0:
            raise ValueError(f"lip_refine_passes must be >= 0, not {self.lip_refine_passes}")
        if self.lip_flow_finest_scale < 0:
            raise ValueError(f"lip_flow_finest_scale must be >= 0, not {self.lip_flow_finest_scale}")
        if self.flow_robust_iterations < 0 or not self.flow_robust_scale > 0:
            raise ValueError("flow_robust_iterations must be >= 0 and flow_robust_scale > 0")
        if not 0.0 <= self.generic_level_share <= 1.0:
            raise ValueError(f"generic_level_share must be within [0, 1], not {self.generic_level_share}")
        if self.depth_from_xy_sigma_mm < 0:
            raise ValueError(f"depth_from_xy_sigma_mm must be >= 0, not {self.depth_from_xy_sigma_mm}")


@dataclass
class ExpressionBasis:
    mean: np.ndarray  # (V,3) mean displacement from the neutral template, metres
    components: np.ndarray  # (K,V,3) orthonormal (flattened) directions
    std: np.ndarray  # (K,) standard deviation of each coefficient, metres
    source: str = ""

    @property
    def num_vertices(self) -> int:
        return self.mean.shape[0]

    def save(self, path: Path) -> None:
        np.savez(
            path,
            mean=self.mean.astype(np.float32),
            components=self.components.astype(np.float32),
            std=self.std.astype(np.float32),
            source=np.array(self.source),
        )

    @classmethod
    def load(cls, path: Path) -> ExpressionBasis:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                z["mean"].astype(np.float64),
                z["components"].astype(np.float64),
                z["std"].astype(np.float64),
                str(z["source"]) if "source" in z.files else "",
            )


def fit_expression_basis(displacements: np.ndarray, components: int = 40, source: str = "") -> ExpressionBasis:
    """PCA of (N,V,3) displacements (frames minus their speaker's neutral template)."""
    d = np.asarray(displacements, np.float64)
    n, V = d.shape[:2]
    flat = d.reshape(n, -1)
    mean = flat.mean(0)
    _, S, Vt = np.linalg.svd(flat - mean, full_matrices=False)
    k = min(components, len(S))
    return ExpressionBasis(mean.reshape(V, 3), Vt[:k].reshape(k, V, 3), S[:k] / np.sqrt(n), source)


def corpus_expression_basis(corpus: Path, components: int = 40, stride: int = 3) -> ExpressionBasis:
    """The expression basis of a corpus's *training* speakers (every ``stride``-th frame)."""
    from imitator.corpus import format as cf

    parts = [
        seq.vertices[::stride] - seq.template
        for seq in cf.iter_sequences(Path(corpus), split="train", load_audio=False)
    ]
    if not parts:
        raise ValueError(f"{corpus} has no training sequences to build an expression basis from")
    return fit_expression_basis(np.concatenate(parts), components, source=f"{Path(corpus).name}: train split, PCA")


def load_basis(model_dir: Path) -> ExpressionBasis | None:
    path = Path(model_dir) / BASIS_FILE
    return ExpressionBasis.load(path) if path.exists() else None


# ---------------------------------------------------------------- pose
def upper_face_vertices(template: np.ndarray) -> np.ndarray:
    """Vertices above the nose base (mediapipe vertex 2): rigid while speaking, and many of them."""
    return np.flatnonzero(template[:, 1] > template[2, 1])


def fit_poses_2d(
    points_2d: np.ndarray,
    model_points: np.ndarray,
    init: np.ndarray,
    weights: np.ndarray | None = None,
    iterations: int = 10,
) -> np.ndarray:
    """Weak-perspective head poses fitted to 2-D points only, all frames at once (damped Gauss-Newton).

    points_2d (K,N,2) image points (model axes); model_points (N,3) or (K,N,3) template-space points;
    init (K,3,4) image->template similarities (the 3-D fits); weights (K,N) (0 = unused point).
    Returns (K,3,4) image->template similarities whose projection of the model points fits best."""
    from scipy.spatial.transform import Rotation

    p = np.asarray(points_2d, np.float64)
    K, N = p.shape[:2]
    if K > POSE_CHUNK:  # bounded memory for long clips (the Jacobian is K x 2N x 6)
        X_all = np.asarray(model_points, np.float64)
        return np.concatenate(
            [
                fit_poses_2d(
                    p[i : i + POSE_CHUNK],
                    X_all if X_all.ndim == 2 else X_all[i : i + POSE_CHUNK],
                    init[i : i + POSE_CHUNK],
                    None if weights is None else weights[i : i + POSE_CHUNK],
                    iterations,
                )
                for i in range(0, K, POSE_CHUNK)
            ]
        )
    X = np.broadcast_to(np.asarray(model_points, np.float64), (K, N, 3))
    w = np.ones((K, N)) if weights is None else np.asarray(weights, np.float64)
    w2 = np.repeat(w, 2, axis=1)  # (K,2N)
    Ai = np.linalg.inv(init[:, :, :3])  # template -> image
    s0 = np.cbrt(np.linalg.det(Ai))
    t0 = -np.einsum("kij,kj->ki", Ai, init[:, :, 3])
    x = np.concatenate(
        [Rotation.from_matrix(Ai / s0[:, None, None]).as_rotvec(), np.log(s0)[:, None], t0[:, :2]], axis=1
    )  # (K,6)

    def residual(x):
        R = Rotation.from_rotvec(x[:, :3]).as_matrix()
        q = np.exp(x[:, 3])[:, None, None] * (X @ R[:, :2].transpose(0, 2, 1))
        return (q + x[:, None, 4:6] - p).reshape(K, -1)

    eps = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-3, 1e-3])
    lam = np.full(K, 1e-3)
    r = residual(x)
    cost = (w2 * r**2).sum(1)
    total = float(cost.sum())
    for _ in range(iterations):
        J = np.stack([(residual(x + np.eye(6)[j] * eps[j]) - r) / eps[j] for j in range(6)], axis=-1)
        Jw = J * w2[:, :, None]
        H = Jw.transpose(0, 2, 1) @ J
        g = (Jw.transpose(0, 2, 1) @ r[:, :, None])[..., 0]
        H = H + lam[:, None, None] * np.diagonal(H, axis1=1, axis2=2)[:, :, None] * np.eye(6) + 1e-12 * np.eye(6)
        x_new = x - np.linalg.solve(H, g[..., None])[..., 0]
        r_new = residual(x_new)
        c_new = (w2 * r_new**2).sum(1)
        better = c_new < cost
        x[better], r[better], cost[better] = x_new[better], r_new[better], c_new[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
        # converged (measured: 3-4 iterations on a 17 s clip; the rest moved the cost by < 1e-12 relative, half
        # of the lift's time)
        previous, total = total, float(cost.sum())
        if previous - total <= 1e-10 * total:
            break
    R = Rotation.from_rotvec(x[:, :3]).as_matrix()
    M = np.exp(x[:, 3])[:, None, None] * R
    t = np.concatenate([x[:, 4:6], t0[:, 2:]], axis=1)  # depth offset: unobservable, kept
    Minv = np.linalg.inv(M)
    return np.concatenate([Minv, -np.einsum("kij,kj->ki", Minv, t)[:, :, None]], axis=2)


def _projection(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(2,3) matrix and (2,) offset taking template points to image points for an image->template pose."""
    Ai = np.linalg.inv(pose[:, :3])
    return Ai[:2], -(Ai @ pose[:, 3])[:2]


def back_project(points_2d: np.ndarray, pose: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Template-space x/y of image points given their template-space depth."""
    M, o = _projection(pose)
    rhs = points_2d - np.outer(depth, M[:, 2]) - o
    return np.linalg.solve(M[:, :2], rhs.T).T


# ---------------------------------------------------------------- optical flow
FLOW_LEVELS = 3  # Lucas-Kanade pyramid levels above the image
DENSE_REFINEMENT_ITERATIONS = 2


class FlowTracker:
    """Lucas-Kanade from one reference frame to every frame, at that frame's landmark positions.

    Streaming: the first ``reference_window`` frames with a face are buffered, the most closed one
    becomes the reference, then each frame is tracked as it arrives (nothing else is kept but, for the lips' second pass
    (refine_lips), each frame's grey lip crop).

    With ``background=True`` the tracking runs in a thread of its own, beside the caller's face detection
    (OpenCV releases the GIL): each frame's flow depends only on that frame and the reference, so the result is
    the same, in about half the time on two cores (measured: a 24 s clip tracked in 23.8 s, 8.4 s of them
    mediapipe and 8.0 s flow). At most ``max_pending`` frames wait for it (whole frames are never kept; the lip
    crops are ~35 KB each). ``finish`` waits for them (and raises what the thread raised); ``close`` stops the
    thread without waiting."""

    def __init__(self, config: LiftConfig, background: bool = False, max_pending: int = 16):
        self.cfg = config
        self._buffer: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.reference: tuple[int, np.ndarray, np.ndarray] | None = None
        self.points: dict[int, np.ndarray] = {}  # frame index -> (468,2) tracked positions
        self.ok: dict[int, np.ndarray] = {}  # frame index -> (468,) accepted
        self._max_pending = max(1, int(max_pending))
        self._pending: deque = deque()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="imitator-flow") if background else None
        self._dense = None  # the DIS object, made on first use (one thread uses it)
        # each frame's grey lips (offset, crop), for the second passes (refine_lips); the reference keeps its frame
        self.crops: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._keep_crops = config.lip_dense_flow and config.lip_refine_passes > 0

    def push(self, index: int, gray: np.ndarray, landmarks: np.ndarray | None) -> None:
        if landmarks is None:
            return
        lm = np.asarray(landmarks[: mm.NUM_VERTICES, :2], np.float32)
        if self.reference is None:
            self._buffer.append((index, gray, lm))
            if len(self._buffer) >= self.cfg.reference_window:
                self._start()
            return
        self._submit(index, gray, lm)

    def finish(self) -> None:
        if self.reference is None and self._buffer:
            self._start()
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def _submit(self, index: int, gray: np.ndarray, lm: np.ndarray) -> None:
        if self._pool is None:
            self._track(index, gray, lm)
            return
        while len(self._pending) >= self._max_pending:
            self._pending.popleft().result()
        self._pending.append(self._pool.submit(self._track, index, gray, lm))

    def _start(self) -> None:
        def gap(item):
            lm = item[2]
            width = np.linalg.norm(lm[mm.MOUTH_CORNERS[0]] - lm[mm.MOUTH_CORNERS[1]]) + 1e-6
            return float(np.linalg.norm(lm[mm.INNER_LIP_PAIR[0]] - lm[mm.INNER_LIP_PAIR[1]]) / width)

        self.reference = min(self._buffer, key=gap)
        for index, gray, lm in self._buffer:
            self._submit(index, gray, lm)
        self._buffer = []

    def _track(self, index: int, gray: np.ndarray, lm: np.ndarray) -> None:
        import cv2

        _, ref_gray, ref_lm = self.reference
        if gray.shape != ref_gray.shape:
            raise ValueError(
                f"frame {index} is {gray.shape[1]}x{gray.shape[0]}, the flow reference "
                f"{ref_gray.shape[1]}x{ref_gray.shape[0]}: every frame must have one size"
            )
        w = self.cfg.flow_window_px
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        # Both images cut to the face (both frames' landmarks, plus the coarsest pyramid level's window): the
        # four image pyramids each call pair builds are most of the flow's time, and the rest of the frame is
        # background the points never reach.
        margin = (w // 2 + 1) * 2**FLOW_LEVELS
        both = np.concatenate([ref_lm, lm])
        x0, y0 = np.maximum(np.floor(both.min(0)).astype(int) - margin, 0)
        x1, y1 = np.minimum(np.ceil(both.max(0)).astype(int) + margin + 1, gray.shape[::-1])
        off = np.array([x0, y0], np.float32)
        ref_c, cur_c = ref_gray[y0:y1, x0:x1], gray[y0:y1, x0:x1]
        tracked = FLOW_POINTS  # the NO_FLOW points' tracks would be thrown away
        p0 = (ref_lm[tracked] - off).reshape(-1, 1, 2)
        # the frame's own landmarks are the initial guess: head motion and large openings stay in reach
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(
            ref_c,
            cur_c,
            p0,
            (lm[tracked] - off).reshape(-1, 1, 2),
            winSize=(w, w),
            maxLevel=FLOW_LEVELS,
            criteria=crit,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            minEigThreshold=self.cfg.flow_min_eigen,
        )
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(
            cur_c,
            ref_c,
            p1,
            p0.copy(),
            winSize=(w, w),
            maxLevel=FLOW_LEVELS,
            criteria=crit,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            minEigThreshold=self.cfg.flow_min_eigen,
        )
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=-1)
        ok = np.zeros(len(lm), bool)
        ok[tracked] = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.cfg.flow_max_fb_px)
        points = lm.copy()  # untracked points: the landmarks (never used: not ok)
        points[tracked] = p1.reshape(-1, 2) + off
        if self.cfg.lip_dense_flow:
            self._track_lips_densely(ref_gray, ref_lm, gray, lm, points, ok)
        if self._keep_crops:
            self.crops[index] = _lip_crop(gray, lm, self.cfg)
        self.points[index] = points
        self.ok[index] = ok

    def _track_lips_densely(self, ref_gray, ref_lm, gray, lm, points, ok) -> None:
        """DIS flow from the reference to this frame on a box around both frames' lips; its forward-backward
        checked tracks replace LK's at the flow points around the reference's lips."""
        if self._dense is None:
            self._dense = _dense_flow(self.cfg)
        lips = LIP_CONTOUR
        margin = self.cfg.lip_box_margin * _mouth_width(ref_lm)
        both = np.concatenate([ref_lm[lips], lm[lips]])
        x0, y0 = np.maximum(np.floor(both.min(0) - margin).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(both.max(0) + margin).astype(int) + 1, gray.shape[::-1])
        if x1 - x0 < 16 or y1 - y0 < 16:
            return
        ref_c = np.ascontiguousarray(ref_gray[y0:y1, x0:x1])
        cur_c = np.ascontiguousarray(gray[y0:y1, x0:x1])
        off = np.array([x0, y0], np.float32)
        p0 = ref_lm - off
        near = _near_lips(ref_lm, margin) & (p0 >= 0).all(1) & (p0[:, 0] < x1 - x0 - 1) & (p0[:, 1] < y1 - y0 - 1)
        sel = np.intersect1d(np.flatnonzero(near), FLOW_POINTS)
        if len(sel) == 0:
            return

        start = np.ascontiguousarray(p0[sel], np.float32)
        moved = start + _sample(self._dense.calc(ref_c, cur_c, None), start)
        back = _sample(self._dense.calc(cur_c, ref_c, None), np.ascontiguousarray(moved, np.float32))
        inside = (moved >= 0).all(1) & (moved[:, 0] < x1 - x0 - 1) & (moved[:, 1] < y1 - y0 - 1)
        good = inside & (np.linalg.norm(moved + back - start, axis=1) < self.cfg.flow_max_fb_px)
        points[sel[good]] = moved[good] + off  # where DIS is refused, LK's track (if accepted) stays
        ok[sel[good]] = True

    def refine_lips(self, predicted: dict[int, np.ndarray], threads: int = 2) -> dict:
        """A second pass of the lips' dense flow, against the fitted motion. ``predicted``: frame index -> (468,2)
        image pixels (x right, y down) of the first lift's fitted mesh in that frame (the reference's included).

        Each frame's lips are warped back to the reference by the fitted mesh's motion (piecewise affine over the
        reference's landmark triangles), and DIS measures the motion left between the reference and that warped
        frame; a lip point's track is the model's motion plus that residual, forward-backward checked on the
        residual. A point whose residual fails the check is no longer used (its first-pass track was no better).
        Why: flow smooths a large motion into its surroundings and under-reads it (the lips' horizontal motion
        most); the residual is small, so what it under-reads is small too. Frames are split between ``threads``
        threads (OpenCV releases the GIL), each with its own DIS. Returns counts for the tracking's info."""
        if self.reference is None or not self._keep_crops:
            return {"frames": 0}
        ref_index, ref_gray, ref_lm = self.reference
        if ref_index not in predicted:
            return {"frames": 0}
        warp = _LipWarp(ref_gray, ref_lm, self.cfg)
        if warp.points.size == 0:
            return {"frames": 0}
        frames = [i for i in self.crops if i in predicted and i in self.points]
        base = np.asarray(predicted[ref_index], np.float64)

        def run(chunk):
            dis = _dense_flow(self.cfg)
            accepted = 0
            for i in chunk:
                moved, good = warp.track(dis, self.crops[i], np.asarray(predicted[i], np.float64) - base)
                self.points[i][warp.points[good]] = moved[good]
                self.ok[i][warp.points] = good
                accepted += int(good.sum())
            return accepted

        chunks = [frames[t :: max(1, threads)] for t in range(max(1, threads))]
        if threads > 1 and len(frames) > 1:
            with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="imitator-refine") as pool:
                accepted = sum(pool.map(run, chunks))
        else:
            accepted = sum(run(c) for c in chunks)
        return {
            "frames": len(frames),
            "points": int(warp.points.size),
            "accepted_share": accepted / max(1, len(frames) * warp.points.size),
        }


def _dense_flow(cfg: LiftConfig):
    """The lips' DIS: OpenCV's medium preset at the configured finest scale, with fewer refinement passes."""
    import cv2

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    # the preset's 5 variational refinement passes are most of its time; 2 track as well here (bench-enrol's
    # 8 videos: time-varying lip error 0.652 / 0.650 / 0.659 / 0.721 mm with 5 / 2 / 1 / 0; 4.7 -> 3.4 ms a call)
    dis.setVariationalRefinementIterations(DENSE_REFINEMENT_ITERATIONS)
    dis.setFinestScale(cfg.lip_flow_finest_scale)
    return dis


def _lip_box(lm: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) pixel corners of the lips' extent plus ``margin`` pixels."""
    return lm[LIP_CONTOUR].min(0) - margin, lm[LIP_CONTOUR].max(0) + margin


def _near_lips(ref_lm: np.ndarray, margin: float) -> np.ndarray:
    """(468,) the points within the reference's lips plus half the dense box's margin: those the dense flow tracks."""
    lo, hi = _lip_box(ref_lm, margin / 2)
    return ((ref_lm >= lo) & (ref_lm <= hi)).all(1)


def _mouth_width(lm: np.ndarray) -> float:
    return float(np.linalg.norm(lm[mm.MOUTH_CORNERS[0]] - lm[mm.MOUTH_CORNERS[1]]))


LIP_CROP_EXTRA = 0.25  # of the mouth's width, beyond the dense box: where a frame's warp-back may sample


def _lip_crop(gray: np.ndarray, lm: np.ndarray, cfg: LiftConfig) -> tuple[np.ndarray, np.ndarray]:
    """(offset (2,), grey crop) around a frame's own lips: what the second pass warps back."""
    lo, hi = _lip_box(lm, (cfg.lip_box_margin + LIP_CROP_EXTRA) * _mouth_width(lm) + 8)
    x0, y0 = np.maximum(np.floor(lo).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(hi).astype(int) + 1, gray.shape[::-1])
    return np.array([x0, y0], np.float32), np.ascontiguousarray(gray[y0:y1, x0:x1])


class _LipWarp:
    """The reference's lip box, with each pixel's triangle and barycentric weights in the reference's landmark mesh:
    a displacement per vertex becomes a displacement field over the box (piecewise affine, as the mesh moves)."""

    def __init__(self, ref_gray: np.ndarray, ref_lm: np.ndarray, cfg: LiftConfig):
        import cv2

        self.cfg = cfg
        width = _mouth_width(ref_lm)
        margin = cfg.lip_box_margin * width
        lo, hi = _lip_box(ref_lm, margin)
        x0, y0 = np.maximum(np.floor(lo).astype(int) - 8, 0)
        x1, y1 = np.minimum(np.ceil(hi).astype(int) + 9, ref_gray.shape[::-1])
        self.offset = np.array([x0, y0], np.float64)
        self.ref = np.ascontiguousarray(ref_gray[y0:y1, x0:x1])
        if x1 - x0 < 16 or y1 - y0 < 16:  # a face too small for the dense flow (the first pass skipped it too)
            self.points = np.zeros(0, int)
            return
        # the lip points the first pass's dense flow tracked (FlowTracker._track_lips_densely's selection)
        self.points = np.intersect1d(np.flatnonzero(_near_lips(ref_lm, margin)), FLOW_POINTS)
        self.start = np.ascontiguousarray(ref_lm[self.points] - self.offset, np.float32)
        faces = mm.tessellation_triangles()
        h, w = self.ref.shape
        ids = np.zeros((h, w), np.int32)
        corners = np.round((ref_lm[faces] - self.offset) * 16).astype(np.int32)
        for k in range(len(faces)):
            cv2.fillConvexPoly(ids, corners[k], k + 1, lineType=cv2.LINE_8, shift=4)
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        self.grid = np.stack([gx, gy], -1) + self.offset  # (h,w,2) image pixels
        self.inside = ids > 0
        self.corner_ids = faces[np.maximum(ids - 1, 0)]  # (h,w,3)
        A, B, C = (ref_lm[self.corner_ids[..., j]].astype(np.float64) for j in range(3))
        v0, v1, v2 = B - A, C - A, self.grid - A
        den = v0[..., 0] * v1[..., 1] - v1[..., 0] * v0[..., 1]
        thin = np.abs(den) < 1.0  # under half a pixel's area: a closed mouth's triangles between the lips
        den = np.where(thin, 1.0, den)
        a = (v2[..., 0] * v1[..., 1] - v1[..., 0] * v2[..., 1]) / den
        b = (v0[..., 0] * v2[..., 1] - v2[..., 0] * v0[..., 1]) / den
        # Rasterised pixels lie a little outside their triangle, and in a thin one the weights then explode: kept
        # within the triangle, so a pixel's displacement stays between its corners'; a thin triangle's is their mean.
        w = np.clip(np.stack([1 - a - b, a, b], -1), 0.0, None)
        w = w / np.maximum(w.sum(-1, keepdims=True), 1e-12)
        w[thin] = 1.0 / 3.0
        self.weights = w  # (h,w,3)

    def field(self, displacement: np.ndarray) -> np.ndarray:
        """(h,w,2) the mesh's displacement over the box; outside the mesh (the mouth's opening), the lip points'
        mean."""
        d = np.einsum("hwj,hwjc->hwc", self.weights, displacement[self.corner_ids])
        d[~self.inside] = displacement[self.points].mean(0)
        return d.astype(np.float32)

    def track(
        self, dis, crop: tuple[np.ndarray, np.ndarray], displacement: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One frame: (tracked pixels (P,2) of self.points, accepted (P,)) given its crop and the fitted mesh's
        displacement (468,2) from the reference."""
        import cv2

        offset, image = crop
        d = self.field(displacement)
        at = self.grid.astype(np.float32) + d - offset
        warped = cv2.remap(image, at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        forward, backward = dis.calc(self.ref, warped, None), dis.calc(warped, self.ref, None)
        residual = _sample(forward, self.start)
        moved = self.start + residual
        back = _sample(backward, np.ascontiguousarray(moved, np.float32))
        h, w = self.ref.shape
        inside = (moved >= 0).all(1) & (moved[:, 0] < w - 1) & (moved[:, 1] < h - 1)
        good = inside & (np.linalg.norm(moved + back - self.start, axis=1) < self.cfg.flow_max_fb_px)
        # the residual's end point, carried on by the model's motion there
        carried = _sample(d, np.ascontiguousarray(moved, np.float32))
        return (moved + carried + self.offset).astype(np.float32), good


def _sample(field: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(P,2) bilinear samples of an (h,w,2) field at (P,2) pixel positions."""
    import cv2

    return np.stack(
        [
            cv2.remap(np.ascontiguousarray(field[..., c]), at[:, :1], at[:, 1:], cv2.INTER_LINEAR).ravel()
            for c in (0, 1)
        ],
        axis=1,
    )


def predicted_image_points(result: LiftResult) -> np.ndarray:
    """(K,468,2) the lift's fitted mesh in each frame's image, pixels in model axes (x right, y up)."""
    out = np.empty(result.vertices.shape[:2] + (2,))
    for k, (v, pose) in enumerate(zip(result.vertices, result.poses, strict=True)):
        M, o = _projection(pose)
        out[k] = v.astype(np.float64) @ M.T + o
    return out


def _mesh_outline() -> np.ndarray:
    from collections import Counter

    tris = mm.tessellation_triangles()
    edges = Counter(tuple(sorted(e)) for t in tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])))
    return np.array(sorted({v for e, c in edges.items() if c == 1 for v in e}))


INNER_LIP = np.array(sorted(set(mm.INNER_UPPER + mm.INNER_LOWER)))
LIP_CONTOUR = mm.lip_contour_vertices()
# Not flow-tracked: the inner-lip contour (its texture vanishes when the mouth opens) and the mesh's
# outline (a window there straddles the face's silhouette and follows the background half-way).
NO_FLOW = np.union1d(INNER_LIP, _mesh_outline())
FLOW_POINTS = np.setdiff1d(np.arange(mm.NUM_VERTICES), NO_FLOW)


def neutral_at_prior_level(
    vertices: np.ndarray, template: np.ndarray, basis: ExpressionBasis, components: int
) -> np.ndarray:
    """The neutral face moved, within the span of the first ``components`` basis directions, to where the clip's
    mean displacement is the basis mean (the prior's mean expression). The vertices stay; only the split into
    neutral face and motion moves."""
    V = template.shape[0]
    B = basis.components[:components].reshape(components, -1)  # orthonormal rows
    offset = ((np.asarray(vertices, np.float64) - template).mean(0) - basis.mean).reshape(-1)
    return template + (B.T @ (B @ offset)).reshape(V, 3)


def blend_neutral_level(vertices: np.ndarray, template: np.ndarray, expected: np.ndarray, share: float) -> np.ndarray:
    """A new neutral face for tracked ``vertices`` (T,V,3): moved so that the clip's mean displacement goes
    ``share`` of the way from its current value to the mean of ``expected`` (T',V,3) displacements (the generic
    style's animation of the clip's speech). The vertices stay; only the split into neutral and motion moves."""
    n = min(len(vertices), len(expected))
    if n == 0 or share == 0:
        return np.asarray(template, np.float32)
    now = (np.asarray(vertices[:n], np.float64) - template).mean(0)
    return (template + share * (now - np.asarray(expected[:n], np.float64).mean(0))).astype(np.float32)


def depth_from_image_motion(
    vertices: np.ndarray, neutral: np.ndarray, basis: ExpressionBasis, components: int, sigma_mm: float
) -> np.ndarray:
    """Tracked ``vertices`` (T,V,3) with each frame's depth predicted again from its x/y motion against
    ``neutral`` (V,3): the MAP expression (first ``components`` basis directions, the basis prior) that explains
    the x/y displacement at ``sigma_mm`` noise, whose depth replaces the lift's. x/y stay as tracked.

    Why: a frontal camera does not see depth, so the lift's depth is whatever its expression coefficients imply;
    they are fitted tightly to flow and landmarks, and the directions that move depth much but x/y little pick up
    the tracking noise. Their depth error was the larger part of a held-neutral clip's motion error (bench-enrol's
    8 videos: 0.83 mm with true x/y and tracked depth, 0.47 mm with tracked x/y and true depth). Predicted from
    the true x/y motion, the same basis puts depth within 0.26 mm."""
    n = min(components, len(basis.std))
    C = basis.components[:n]  # (n,V,3)
    B_xy = C[:, :, :2].reshape(n, -1).T  # (2V,n)
    inv_noise = 1.0 / (sigma_mm * 1e-3) ** 2
    A = inv_noise * (B_xy.T @ B_xy) + np.diag(1.0 / basis.std[:n] ** 2)
    neutral = np.asarray(neutral, np.float64)
    motion = np.asarray(vertices, np.float64) - neutral[None]
    rhs = inv_noise * ((motion - basis.mean[None])[:, :, :2].reshape(len(motion), -1) @ B_xy)  # (T,n)
    coeffs = np.linalg.solve(A, rhs.T).T
    out = np.array(vertices, np.float32, copy=True)
    out[:, :, 2] = neutral[None, :, 2] + (basis.mean[None, :, 2] + coeffs @ C[:, :, 2])
    return out


# ---------------------------------------------------------------- the fit
@dataclass
class LiftResult:
    vertices: np.ndarray  # (K,V,3) per tracked frame, template space, metres
    template: np.ndarray  # (V,3) neutral face
    poses: np.ndarray  # (K,3,4) image->template similarity per frame
    info: dict


def lift(
    points: np.ndarray,
    init_poses: np.ndarray,
    prior_template: np.ndarray,
    basis: ExpressionBasis,
    flow_points: np.ndarray | None = None,
    flow_ok: np.ndarray | None = None,
    reference: int | None = None,
    config: LiftConfig = LiftConfig(),
) -> LiftResult:
    """points (K,V,2) landmark pixels in model axes (+y up) per tracked frame; init_poses (K,3,4) 3-D
    similarity fits; flow_points/flow_ok (K,V,2)/(K,V) the flow tracks (same axes) from frame
    ``reference`` (an index into the K frames)."""
    cfg = config
    T0 = np.asarray(prior_template, np.float64)
    K, V = points.shape[:2]
    if basis.num_vertices != V:
        raise ValueError(f"expression basis has {basis.num_vertices} vertices, the landmarks {V}")
    upper = upper_face_vertices(T0)
    poses = fit_poses_2d(points[:, upper], T0[upper], np.asarray(init_poses, np.float64))
    use_flow = flow_points is not None and flow_ok is not None and reference is not None
    if use_flow and cfg.pose_from_flow:
        # mediapipe's upper-face landmarks shift a little with the jaw, and a pose fitted to them soaks
        # up part of the mouth's motion; the texture there (flow) moves with the head only.
        ref_points = np.concatenate([back_project(points[reference], poses[reference], T0[:, 2]), T0[:, 2:]], axis=1)
        ok = flow_ok[:, upper]
        enough = ok.sum(1) >= cfg.min_pose_flow_points
        if enough.any():
            poses[enough] = fit_poses_2d(
                flow_points[enough][:, upper], ref_points[upper], poses[enough], weights=ok[enough].astype(np.float64)
            )
    proj = [_projection(p) for p in poses]
    px_per_m = np.array([np.sqrt(abs(np.linalg.det(M[:, :2]))) for M, _ in proj])

    # neutral face: x/y from the most closed frames, depth from the template
    depth = T0[:, 2]
    xy = np.stack([back_project(points[k], poses[k], depth) for k in range(K)])
    gap = np.linalg.norm(xy[:, mm.INNER_LIP_PAIR[0]] - xy[:, mm.INNER_LIP_PAIR[1]], axis=-1)
    closed = np.argsort(gap, kind="stable")[: max(1, int(round(cfg.neutral_share * K)))]
    template = np.concatenate([np.median(xy[closed], axis=0), depth[:, None]], axis=1)

    n = min(cfg.components, len(basis.std))
    B = np.moveaxis(basis.components[:n], 0, -1)  # (V,3,n)
    prior = np.diag(1.0 / basis.std[:n] ** 2)
    base = template + basis.mean

    if not use_flow:
        coeffs = np.zeros((K, n))
        for k in range(K):  # landmarks (loose) and the prior only
            M, o = proj[k]
            J = np.einsum("ij,vjn->vin", M, B)  # (V,2,n) pixels per unit coefficient
            s2 = (cfg.landmark_sigma_mm * 1e-3 * px_per_m[k]) ** 2
            r = points[k] - (base @ M.T + o)
            coeffs[k] = np.linalg.solve(np.einsum("vin,vim->nm", J, J) / s2 + prior, np.einsum("vin,vi->n", J, r) / s2)
    else:
        anchor = np.concatenate([back_project(points[reference], poses[reference], depth), depth[:, None]], 1)
        coeffs = _flow_fit(proj, px_per_m, points, flow_points, flow_ok, anchor, base, B, prior, closed, cfg)
    verts = base[None] + np.einsum("vjn,kn->kvj", B, coeffs)
    if cfg.neutral_level == "prior":
        template = neutral_at_prior_level(verts, template, basis, n)
    info = {
        "method": "2-D pose + expression-basis fit" + (" + optical flow" if use_flow else ""),
        "components": n,
        "neutral_level": cfg.neutral_level,
        "flow_accepted_share": float(np.mean(flow_ok)) if use_flow else 0.0,
        "basis_source": basis.source,
    }
    return LiftResult(verts.astype(np.float32), template.astype(np.float32), poses, info)


FLOW_FIT_CHUNK = 256  # frames per batched solve: bounded memory (each frame's Jacobian is V x 2 x components)


def _flow_fit(proj, px_per_m, points, flow_points, flow_ok, anchor, base, B, prior, closed, cfg) -> np.ndarray:
    """Per-frame expression coefficients (K,n) from landmarks (loose), accepted flow points (tight) and the prior.

    A flow point is the texture under the reference frame's landmark: it starts where that landmark back-projects
    and moves by B (c_k - c_ref). c_ref (the reference frame's own expression) is solved jointly with the most
    closed frames (those the neutral face is made of) rather than from the reference's landmarks alone: one
    frame's landmark error would otherwise shift every frame's motion (measured: a bilabial-closure reference
    made the lip motion error 2.2x worse). Not from all frames either: mediapipe under-reads large motion, which
    would bias c_ref by the mean motion; near-closed frames have little motion to under-read.

    Then the flow points are reweighted (Cauchy at ``cfg.flow_robust_scale`` flow sigmas of residual) and the fit
    is solved again, ``cfg.flow_robust_iterations`` times. Frames are solved in batches (numpy, no Python loop per
    frame)."""
    K, V = points.shape[:2]
    n = B.shape[-1]
    M_all = np.stack([M for M, _ in proj])  # (K,2,3)
    o_all = np.stack([o for _, o in proj])  # (K,2)
    s2 = (cfg.landmark_sigma_mm * 1e-3 * px_per_m) ** 2  # (K,) pixels^2
    f2 = (cfg.flow_sigma_mm * 1e-3 * px_per_m) ** 2
    is_closed = np.zeros(K, bool)
    is_closed[closed] = True
    eye = np.eye(n)

    def chunk_systems(ks):
        M, o = M_all[ks], o_all[ks]
        J = np.einsum("kij,vjn->kvin", M, B).reshape(len(ks), 2 * V, n)  # pixels per unit coefficient
        rf = (flow_points[ks] - (np.einsum("vj,kij->kvi", anchor, M) + o[:, None])).reshape(len(ks), -1)
        return J, rf

    weights = flow_ok.astype(np.float64)
    A_all, a_all = np.zeros((K, n, n)), np.zeros((K, n))  # landmarks + prior: the same in every refit
    for iteration in range(cfg.flow_robust_iterations + 1):
        U, G = np.zeros((K, n)), np.zeros((K, n, n))
        lhs, rhs = np.zeros((n, n)), np.zeros(n)
        for c0 in range(0, K, FLOW_FIT_CHUNK):
            ks = np.arange(c0, min(K, c0 + FLOW_FIT_CHUNK))
            J, rf = chunk_systems(ks)
            w = np.repeat(weights[ks], 2, axis=1)  # (c,2V)
            Jt = J.transpose(0, 2, 1)
            if iteration == 0:
                M, o = M_all[ks], o_all[ks]
                r = (points[ks] - (np.einsum("vj,kij->kvi", base, M) + o[:, None])).reshape(len(ks), -1)
                A_all[ks] = Jt @ J / s2[ks, None, None] + prior
                a_all[ks] = np.einsum("kpn,kp->kn", J, r) / s2[ks, None]
            A, a = A_all[ks], a_all[ks]
            F = (Jt * w[:, None, :]) @ J / f2[ks, None, None]
            b = np.einsum("kpn,kp->kn", J, rf * w) / f2[ks, None]
            H = A + F
            U[ks] = np.linalg.solve(H, (a + b)[..., None])[..., 0]  # c_k = U_k + G_k c_ref
            G[ks] = np.linalg.solve(H, F)
            cl = is_closed[ks]
            if cl.any():
                lhs += np.einsum("knm,kml->nl", F[cl], G[ks][cl] - eye)
                rhs += (b[cl] - np.einsum("knm,km->kn", F[cl], U[ks][cl])).sum(0)
        c_ref = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        coeffs = U + np.einsum("knm,m->kn", G, c_ref)
        if iteration == cfg.flow_robust_iterations:
            return coeffs
        for c0 in range(0, K, FLOW_FIT_CHUNK):
            ks = np.arange(c0, min(K, c0 + FLOW_FIT_CHUNK))
            J, rf = chunk_systems(ks)
            res = (rf - np.einsum("kpn,kn->kp", J, coeffs[ks] - c_ref)).reshape(len(ks), V, 2)
            scaled = np.linalg.norm(res, axis=-1) / np.sqrt(f2[ks])[:, None] / cfg.flow_robust_scale
            weights[ks] = flow_ok[ks] / (1.0 + scaled**2)
    return coeffs
