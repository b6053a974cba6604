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

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

import numpy as np
from scipy.fft import dct, idct

if TYPE_CHECKING:
    from .animation import Animation

# ADMM's linear step: r (T,k), or a stack (N,T,k), -> x of the same shape
LinearStep = Callable[[np.ndarray], np.ndarray]


def solve_weights(
    displacements: np.ndarray,
    basis: np.ndarray,
    vertex_weights: np.ndarray | None = None,
    smooth: float = 0.02,
    iterations: int = 60,
    rho: float = 1.0,
) -> np.ndarray:
    """displacements (T,V,3) m, basis (K,V,3) m -> weights (T,K) in [0,1]. Targets that are all zero get 0.
    `smooth` is relative to the data term's scale (the mean diagonal of B S B^T)."""
    return WeightFit(basis, vertex_weights, smooth).solve(displacements, iterations, rho)


# Up to this many frames the DCT along time is a matrix product: a stream solves a block of 3-30 frames
# 60 times over, where scipy's per-call overhead is most of the cost.
DENSE_DCT_MAX = 64


class WeightFit:
    """The part of the solve that depends only on the targets, done once: a stream solves every block against
    the same targets, and G, its eigenvectors and the initial least squares' inverse are the same each time."""

    def __init__(self, basis: np.ndarray, vertex_weights: np.ndarray | None = None, smooth: float = 0.02):
        B = np.asarray(basis, np.float64)
        self.K = B.shape[0]
        self.active = np.flatnonzero(np.abs(B).reshape(self.K, -1).max(1) > 0)
        self.smooth = float(smooth)
        if self.active.size == 0:
            return
        s = np.ones(B.shape[1]) if vertex_weights is None else np.asarray(vertex_weights, np.float64)
        Ba = B[self.active].reshape(self.active.size, -1)  # (k, 3V)
        sw = np.repeat(s, 3)[None, :]
        G = (Ba * sw) @ Ba.T  # (k,k)
        scale = float(np.mean(np.diag(G)))
        self.G = G / scale  # the data term's scale set to ~1
        self.project = (Ba * sw).T / scale  # (3V,k): displacements -> H
        self.evals, self.Q = np.linalg.eigh(self.G)
        k = self.active.size
        self.G_inv = np.linalg.lstsq(self.G + 1e-6 * np.eye(k), np.eye(k), rcond=None)[0]
        self._steps: dict[tuple[int, float], LinearStep] = {}

    def _linear_step(self, T: int, rho: float) -> LinearStep:
        """ADMM's linear step for T frames, r (T,k) -> x (T,k). Short ones (a stream's blocks, all of one
        length) are kept per (T, rho); long clips' are not (each would keep a (T,k) array).

        It solves (I_T (x) G + lam L_T (x) I_k + rho I) x = r. L_T, the path graph's Laplacian (the
        smoothness term), is diagonalised by the orthonormal DCT-II along time, and G by its eigenvectors Q,
        so the solve is: rotate by Q, DCT, divide by the eigenvalues, invert both."""
        cached = self._steps.get((T, rho))
        if cached is not None:
            return cached
        Q = self.Q
        mu = 2.0 - 2.0 * np.cos(np.pi * np.arange(T) / T)  # L_T's eigenvalues
        denom = self.evals[None, :] + self.smooth * mu[:, None] + rho  # (T,k)
        if T <= DENSE_DCT_MAX:
            n = np.arange(T)
            C = np.cos(np.pi * (n[None, :] + 0.5) * n[:, None] / T) * np.sqrt(2.0 / T)  # the DCT as a matrix
            C[0] /= np.sqrt(2.0)
            inv_denom = 1.0 / denom

            # r may be a stack (N,T,k) of blocks: matmul broadcasts C over them
            def dense_step(r: np.ndarray) -> np.ndarray:
                return C.T @ ((C @ (r @ Q)) * inv_denom) @ Q.T

            self._steps[(T, rho)] = dense_step
            return dense_step

        def dct_step(r: np.ndarray) -> np.ndarray:
            ax = r.ndim - 2  # time
            return idct(dct(r @ Q, type=2, norm="ortho", axis=ax) / denom, type=2, norm="ortho", axis=ax) @ Q.T

        return dct_step

    def solve(self, displacements: np.ndarray, iterations: int = 60, rho: float = 1.0) -> np.ndarray:
        d = np.asarray(displacements, np.float64)
        T = d.shape[0]
        out = np.zeros((T, self.K), np.float32)
        if T == 0 or self.active.size == 0:
            return out
        H = d.reshape(T, -1) @ self.project  # (T,k)
        solve = self._linear_step(T, float(rho))
        z = np.clip(H @ self.G_inv.T, 0.0, 1.0)
        u = np.zeros_like(z)
        for _ in range(iterations):
            x = solve(H + rho * (z - u))
            z_new = np.clip(x + u, 0.0, 1.0)
            u += x - z_new
            done = np.max(np.abs(z_new - z)) < 1e-7
            z = z_new
            if done:
                break
        out[:, self.active] = z.astype(np.float32)
        return out

    def solve_batch(self, displacements: list[np.ndarray], iterations: int = 60, rho: float = 1.0) -> list[np.ndarray]:
        """`solve` for many blocks (each (T_i,V,3)) at once: blocks of one length are stacked and take each
        matrix product together (the service solves a batch of streams' blocks this way). A block stops
        iterating when `solve` would stop it, so each gets `solve`'s weights (but for summation order)."""
        out: list[np.ndarray] = [np.zeros((0, self.K), np.float32)] * len(displacements)
        by_length: dict[int, list[int]] = {}
        for i, d in enumerate(displacements):
            by_length.setdefault(int(d.shape[0]), []).append(i)
        for T, idx in by_length.items():
            if len(idx) == 1:  # nothing to stack
                out[idx[0]] = self.solve(displacements[idx[0]], iterations, rho)
                continue
            if T == 0 or self.active.size == 0:
                for i in idx:
                    out[i] = np.zeros((T, self.K), np.float32)
                continue
            d = np.stack([np.asarray(displacements[i], np.float64) for i in idx])  # (N,T,V,3)
            H = d.reshape(len(idx), T, -1) @ self.project  # (N,T,k)
            solve = self._linear_step(T, float(rho))
            z = np.clip(H @ self.G_inv.T, 0.0, 1.0)
            u = np.zeros_like(z)
            live = np.arange(len(idx))  # blocks still iterating
            for _ in range(iterations):
                if live.size == len(idx):  # all still iterating: whole arrays, no gathers
                    x = solve(H + rho * (z - u))
                    z_new = np.clip(x + u, 0.0, 1.0)
                    u += x - z_new
                    done = np.abs(z_new - z).reshape(live.size, -1).max(1) < 1e-7
                    z = z_new
                else:
                    x = solve(H[live] + rho * (z[live] - u[live]))
                    z_new = np.clip(x + u[live], 0.0, 1.0)
                    u[live] += x - z_new
                    done = np.abs(z_new - z[live]).reshape(live.size, -1).max(1) < 1e-7
                    z[live] = z_new
                live = live[~done]
                if live.size == 0:
                    break
            for j, i in enumerate(idx):
                w = np.zeros((T, self.K), np.float32)
                w[:, self.active] = z[j].astype(np.float32)
                out[i] = w
        return out


def rebuild(weights: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(T,K) weights -> (T,V,3) displacements."""
    K = basis.shape[0]
    return (np.asarray(weights, np.float32) @ np.asarray(basis, np.float32).reshape(K, -1)).reshape(len(weights), -1, 3)


# ----------------------------------------------------------------------------- the animation as ARKit weights

OCULUS_VISEMES = ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou")
# ARPAbet -> Oculus viseme (its documented groups; HH and NG, which it does not list, go with the velars)
PHONE_VISEME = {
    "sil": "sil",
    "P": "PP",
    "B": "PP",
    "M": "PP",
    "F": "FF",
    "V": "FF",
    "TH": "TH",
    "DH": "TH",
    "T": "DD",
    "D": "DD",
    "K": "kk",
    "G": "kk",
    "NG": "kk",
    "HH": "kk",
    "CH": "CH",
    "JH": "CH",
    "SH": "CH",
    "ZH": "CH",
    "S": "SS",
    "Z": "SS",
    "N": "nn",
    "L": "nn",
    "R": "RR",
    "ER": "RR",
    "AA": "aa",
    "AE": "aa",
    "AH": "aa",
    "AY": "aa",
    "AW": "aa",
    "EH": "E",
    "EY": "E",
    "IH": "ih",
    "IY": "ih",
    "Y": "ih",
    "AO": "oh",
    "OW": "oh",
    "OY": "oh",
    "UH": "ou",
    "UW": "ou",
    "W": "ou",
}


class ArkitSolver:
    """ARKit weights for animations of one model: the targets are built per template (12 ms) and cached."""

    def __init__(self, lip_weighted: bool = True, smooth: float = 0.02, cache_size: int = 8):
        import threading
        from collections import OrderedDict

        self.smooth, self.lip_weighted = smooth, lip_weighted
        self._cache: OrderedDict = OrderedDict()
        self._fits: OrderedDict = OrderedDict()
        self._size = cache_size
        self._lock = threading.Lock()  # the service solves in several threads

    def basis(self, template: np.ndarray) -> np.ndarray:
        from imitator.face.arkit import build_arkit_basis

        key = np.asarray(template, np.float32).tobytes()
        with self._lock:
            hit = self._cache.get(key)
        if hit is None:
            hit = build_arkit_basis(template)
            with self._lock:
                self._cache[key] = hit
                while len(self._cache) > self._size:
                    self._cache.popitem(last=False)
        return hit

    def gesture_basis(self, template: np.ndarray) -> np.ndarray:
        """The 52 targets with the eye, brow and nose shapes (face.arkit.build_arkit_basis(gestures=True)): what
        the ARKit outputs play a living face's weights on. Cached beside `basis`; the solve never uses them."""
        from imitator.face.arkit import build_arkit_basis

        key = b"gestures:" + np.asarray(template, np.float32).tobytes()
        with self._lock:
            hit = self._cache.get(key)
        if hit is None:
            hit = build_arkit_basis(template, gestures=True)
            with self._lock:
                self._cache[key] = hit
                while len(self._cache) > self._size:
                    self._cache.popitem(last=False)
        return hit

    def fit(self, template: np.ndarray) -> WeightFit:
        """The prepared solve against this template's targets (lip-weighted unless told not), cached beside
        them: a stream solves every block with it."""
        from imitator.face.arkit import fit_region

        key = np.asarray(template, np.float32).tobytes()
        with self._lock:
            hit = self._fits.get(key)
        if hit is None:
            B = self.basis(template)
            hit = WeightFit(B, fit_region(B.shape[1])[1] if self.lip_weighted else None, self.smooth)
            with self._lock:
                self._fits[key] = hit
                while len(self._fits) > self._size:
                    self._fits.popitem(last=False)
        return hit

    def weights(self, anim: Animation) -> tuple[np.ndarray, np.ndarray]:
        """(weights (T,52), targets (52,V,3)) rebuilding anim.vertices from anim.template."""
        d = np.asarray(anim.vertices, np.float32) - np.asarray(anim.template, np.float32)[None]
        return self.fit(anim.template).solve(d), self.basis(anim.template)


def viseme_weights(phone_probs: np.ndarray, phone_names: Iterable[str]) -> np.ndarray:
    """(T,15) Oculus viseme probabilities from the audio model's phone probabilities."""
    cols = np.array([OCULUS_VISEMES.index(PHONE_VISEME.get(p, "sil")) for p in phone_names])
    out = np.zeros((phone_probs.shape[0], len(OCULUS_VISEMES)), np.float32)
    np.add.at(out.T, cols, np.asarray(phone_probs, np.float32).T)
    return out


def viseme_segments(weights: np.ndarray, fps: int, min_frames: int = 2) -> list[dict]:
    """The dominant viseme's segments (for 2-D mouth charts, as Rhubarb gives them); runs shorter than
    `min_frames` are merged into the previous segment."""
    ids = np.argmax(weights, axis=1)
    segs: list[list] = []
    for t, v in enumerate(ids):
        if segs and segs[-1][0] == v:
            segs[-1][2] = t + 1
        elif segs and segs[-1][2] - segs[-1][1] < min_frames:
            segs[-1][0], segs[-1][2] = int(v), t + 1
        else:
            segs.append([int(v), t, t + 1])
    merged: list[list] = []
    for s in segs:
        if merged and merged[-1][0] == s[0]:
            merged[-1][2] = s[2]
        else:
            merged.append(s)
    return [{"viseme": OCULUS_VISEMES[v], "start": round(a / fps, 3), "end": round(b / fps, 3)} for v, a, b in merged]
