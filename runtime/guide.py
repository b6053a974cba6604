"""Phone-guided lips: with the phone timing of a known transcript, every m/b/p closes on time.

The mechanism is a constraint on the motion coefficients, in the person's own motion basis: at each
frame of a bilabial phone, the coefficients are moved by the smallest change of the lip region that
brings the inner-lip midpoints to where they are in the person's own neutral face (closed, relaxed
lips), blended in and out over a few frames. Because the change is made of that profile's basis
vectors (its adapted final Linear), the closure is the person's own way of closing: their lip shapes
and their jaw, not a generic closed mouth pasted in. Frames that already close are left as they are.

Only the core of each aligned phone is constrained (the middle of an M, the early closure of a B/P), with
no ramp: forced alignment is off by a frame or two at phone edges, and on synthetic speech, where the true
closure is known, 18 % of the frames inside the aligned bilabials were open in the ground truth. Forcing
whole phones plus a one-frame ramp raised the test speakers' L2 lip by 0.16 %; the core only, by 0.01 %,
with closure recall with text still 1.000 on the real dev set (docs/transcripts.md).

    d_t(w) = (base_u - base_l) + A w,      A = (basis[:, u] - basis[:, l])^T          (3 x K)
    minimise  |L dw|^2 + eps |dw|^2   subject to   A (w + dw) + c = g_rest           (L: the lip vertices)
    dw = M^-1 A^T (A M^-1 A^T)^-1 r,   M = L^T L + eps I,   r = g_rest - d_t(w)
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .animation import Animation

BILABIALS = frozenset({"M", "B", "P"})
STOPS = frozenset({"B", "P"})
M_CORE = (0.2, 0.8)       # share of an M's aligned span that is constrained
STOP_CORE = (0.1, 0.6)    # a B/P: its lips part at the release (the rig closes the first 75 %); the core of that
RAMP_FRAMES = 0           # blended in and out over this many frames on each side
CLOSED_MM = 0.6           # a frame with the inner lips within this of the rest gap counts as closed already
CLOSED_WINDOW_S = (0.04, 0.02)   # a bilabial the face already closes within [start - 40 ms, end + 20 ms] is left alone


def bilabial_weights(phones, phone_times: np.ndarray, num_frames: int, fps: int,
                     closed: np.ndarray | None = None) -> np.ndarray:
    """(T,) in [0,1]: 1 on the frames inside the core of an M or a B/P (M_CORE, STOP_CORE), at least the
    nearest frame, raised-cosine ramps of RAMP_FRAMES on each side. With `closed` ((T,) bool: frames whose
    lips are closed already), a bilabial with a closed frame within CLOSED_WINDOW_S of it is skipped."""
    w = np.zeros(num_frames)
    t = np.arange(num_frames) / fps
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, RAMP_FRAMES + 1) / (RAMP_FRAMES + 1))
    for p, (a, b) in zip(phones, np.asarray(phone_times).reshape(-1, 2)):
        if str(p) not in BILABIALS:
            continue
        if closed is not None:
            near = (t >= a - CLOSED_WINDOW_S[0]) & (t <= b + CLOSED_WINDOW_S[1])
            if closed[near].any():
                continue
        lo_share, hi_share = STOP_CORE if str(p) in STOPS else M_CORE
        a, b = a + lo_share * (b - a), a + hi_share * (b - a)
        inside = np.flatnonzero((t >= a) & (t <= b))
        if inside.size == 0:
            inside = np.array([int(np.clip(round((a + b) / 2 * fps), 0, num_frames - 1))])
        lo, hi = int(inside[0]), int(inside[-1])
        w[lo:hi + 1] = 1.0
        for k, r in enumerate(ramp[::-1]):
            for i in (lo - 1 - k, hi + 1 + k):
                if 0 <= i < num_frames:
                    w[i] = max(w[i], r)
    return w


def close_bilabials(anim: Animation, phones, phone_times: np.ndarray, lip_vertices: np.ndarray,
                    eps: float = 1e-6) -> Animation:
    """A copy of `anim` whose lips close at every M/B/P of the given phone timing (see the module docstring)."""
    u, lo = (int(i) for i in anim.inner_lip_pair)
    K = anim.basis.shape[0]
    basis = anim.basis.astype(np.float64)
    A = (basis[:, u] - basis[:, lo]).T                                    # (3,K)
    L = basis[:, np.asarray(lip_vertices, int)].reshape(K, -1)             # (K, 3*lips)
    M = L @ L.T + eps * np.trace(L @ L.T) / K * np.eye(K)
    Minv_At = np.linalg.solve(M, A.T)                                      # (K,3)
    gain = Minv_At @ np.linalg.inv(A @ Minv_At)                            # (K,3): dw = gain @ r
    base = anim.base.astype(np.float64)
    g_rest = anim.template[u].astype(np.float64) - anim.template[lo].astype(np.float64)
    w = anim.weights.astype(np.float64)
    d = (base[u] - base[lo])[None, :] + w @ A.T                            # (T,3) current lip-pair offsets
    open_mm = (np.linalg.norm(d, axis=1) - np.linalg.norm(g_rest)) * 1000.0
    alpha = bilabial_weights(phones, phone_times, anim.num_frames, anim.fps, closed=open_mm <= CLOSED_MM)
    alpha[open_mm <= CLOSED_MM] = 0.0                                      # already closed: untouched
    dw = ((g_rest[None, :] - d) @ gain.T) * alpha[:, None]
    weights = (w + dw).astype(np.float32)
    out = replace(anim, weights=weights, info={**anim.info, "guided_frames": int((alpha > 0).sum())})
    out.vertices = out.reconstruct()
    return out
