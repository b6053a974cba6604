"""Per-frame ARKit weights from our predicted motion (numpy + scipy; the runtime and the service use it).

For each frame t, weights w_t in [0, 1]^K rebuild the motion from the ARKit targets (face/arkit.py):

    minimise  sum_t |S (B^T w_t - d_t)|^2  +  lam * sum_t |w_t - w_{t-1}|^2   subject to  0 <= w <= 1

d_t is the frame's displacement from the template, B the (K,V,3) targets, S the per-vertex weights
(face.arkit.fit_region: the inner-lip midpoints count more, so closures survive). The smoothness term
couples neighbouring frames, so all frames are solved together: ADMM on the box constraint, whose linear
step is diagonal after rotating by G's eigenvectors and a DCT along time (the smoothness term's path
Laplacian is diagonal in the DCT-II basis). 300 s of audio (9000 frames) solves in a fraction of a second.
"""
from __future__ import annotations

import numpy as np
from scipy.fft import dct, idct


def solve_weights(displacements: np.ndarray, basis: np.ndarray, vertex_weights: np.ndarray | None = None,
                  smooth: float = 0.02, iterations: int = 60, rho: float = 1.0) -> np.ndarray:
    """displacements (T,V,3) m, basis (K,V,3) m -> weights (T,K) in [0,1]. Targets that are all zero get 0.
    `smooth` is relative to the data term's scale (the mean diagonal of B S B^T)."""
    d = np.asarray(displacements, np.float64)
    B = np.asarray(basis, np.float64)
    T, K = d.shape[0], B.shape[0]
    active = np.flatnonzero(np.abs(B).reshape(K, -1).max(1) > 0)
    out = np.zeros((T, K), np.float32)
    if T == 0 or active.size == 0:
        return out
    s = np.ones(B.shape[1]) if vertex_weights is None else np.asarray(vertex_weights, np.float64)
    Ba = B[active].reshape(active.size, -1)                              # (k, 3V)
    sw = np.repeat(s, 3)[None, :]
    G = (Ba * sw) @ Ba.T                                                 # (k,k)
    H = d.reshape(T, -1) @ (Ba * sw).T                                   # (T,k)
    scale = float(np.mean(np.diag(G)))
    G, H = G / scale, H / scale                                          # the data term's scale set to ~1
    k = active.size
    lam = float(smooth)
    # The linear step of ADMM solves (I_T (x) G + lam L_T (x) I_k + rho I) x = r. L_T, the path graph's
    # Laplacian (the smoothness term), is diagonalised by the orthonormal DCT-II along time, and G by its
    # eigenvectors Q, so the solve is: rotate by Q, DCT, divide by the eigenvalues, invert both.
    evals, Q = np.linalg.eigh(G)
    mu = 2.0 - 2.0 * np.cos(np.pi * np.arange(T) / T)                     # L_T's eigenvalues
    denom = evals[None, :] + lam * mu[:, None] + rho                     # (T,k)

    def solve(r: np.ndarray) -> np.ndarray:                              # r (T,k)
        return idct(dct(r @ Q, type=2, norm="ortho", axis=0) / denom, type=2, norm="ortho", axis=0) @ Q.T

    z = np.clip(np.linalg.lstsq(G + 1e-6 * np.eye(k), H.T, rcond=None)[0].T, 0.0, 1.0)
    u = np.zeros_like(z)
    for _ in range(iterations):
        x = solve(H + rho * (z - u))
        z_new = np.clip(x + u, 0.0, 1.0)
        u += x - z_new
        done = np.max(np.abs(z_new - z)) < 1e-7
        z = z_new
        if done:
            break
    out[:, active] = z.astype(np.float32)
    return out


def rebuild(weights: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(T,K) weights -> (T,V,3) displacements."""
    K = basis.shape[0]
    return (np.asarray(weights, np.float32) @ np.asarray(basis, np.float32).reshape(K, -1)).reshape(len(weights), -1, 3)
