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

from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace

import numpy as np

from .animation import Animation

BILABIALS = frozenset({"M", "B", "P"})
STOPS = frozenset({"B", "P"})
M_CORE = (0.2, 0.8)  # share of an M's aligned span that is constrained
STOP_CORE = (0.1, 0.6)  # a B/P: its lips part at the release (the rig closes the first 75 %); the core of that
RAMP_FRAMES = 0  # blended in and out over this many frames on each side
CLOSED_MM = 0.6  # a frame with the inner lips within this of the rest gap counts as closed already
CLOSED_WINDOW_S = (0.04, 0.02)  # a bilabial the face already closes within [start - 40 ms, end + 20 ms] is left alone


def bilabial_weights(
    phones: Sequence[str], phone_times: np.ndarray, num_frames: int, fps: int, closed: np.ndarray | None = None
) -> np.ndarray:
    """(T,) in [0,1]: 1 on the frames inside the core of an M or a B/P (M_CORE, STOP_CORE), at least the
    nearest frame, raised-cosine ramps of RAMP_FRAMES on each side. With `closed` ((T,) bool: frames whose
    lips are closed already), a bilabial with a closed frame within CLOSED_WINDOW_S of it is skipped."""
    w = np.zeros(num_frames)
    t = np.arange(num_frames) / fps
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, RAMP_FRAMES + 1) / (RAMP_FRAMES + 1))
    for p, (a, b) in zip(phones, np.asarray(phone_times).reshape(-1, 2), strict=True):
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
        w[lo : hi + 1] = 1.0
        for k, r in enumerate(ramp[::-1]):
            for i in (lo - 1 - k, hi + 1 + k):
                if 0 <= i < num_frames:
                    w[i] = max(w[i], r)
    return w


def close_bilabials(
    anim: Animation, phones: Sequence[str], phone_times: np.ndarray, lip_vertices: np.ndarray, eps: float = 1e-6
) -> Animation:
    """A copy of `anim` whose lips close at every M/B/P of the given phone timing (see the module docstring)."""
    return _close(
        anim,
        lip_vertices,
        eps,
        lambda open_mm: bilabial_weights(phones, phone_times, anim.num_frames, anim.fps, closed=open_mm <= CLOSED_MM),
    )


def close_frames(anim: Animation, frames: np.ndarray, lip_vertices: np.ndarray, eps: float = 1e-6) -> Animation:
    """A copy of `anim` whose lips close on every frame of the (T,) bool mask `frames` (same constraint)."""
    return _close(anim, lip_vertices, eps, lambda open_mm: np.asarray(frames, bool).astype(np.float64))


def _close(
    anim: Animation, lip_vertices: np.ndarray, eps: float, weights_for: Callable[[np.ndarray], np.ndarray]
) -> Animation:
    """The closure constraint on the frames weights_for(open_mm) -> (T,) in [0,1] asks for; frames whose lips are
    within CLOSED_MM of the rest gap already are left as they are."""
    u, lo = (int(i) for i in anim.inner_lip_pair)
    K = anim.basis.shape[0]
    basis = anim.basis.astype(np.float64)
    A = (basis[:, u] - basis[:, lo]).T  # (3,K)
    L = basis[:, np.asarray(lip_vertices, int)].reshape(K, -1)  # (K, 3*lips)
    M = L @ L.T + eps * np.trace(L @ L.T) / K * np.eye(K)
    Minv_At = np.linalg.solve(M, A.T)  # (K,3)
    gain = Minv_At @ np.linalg.inv(A @ Minv_At)  # (K,3): dw = gain @ r
    base = anim.base.astype(np.float64)
    g_rest = anim.template[u].astype(np.float64) - anim.template[lo].astype(np.float64)
    w = anim.weights.astype(np.float64)
    d = (base[u] - base[lo])[None, :] + w @ A.T  # (T,3) current lip-pair offsets
    open_mm = (np.linalg.norm(d, axis=1) - np.linalg.norm(g_rest)) * 1000.0
    alpha = weights_for(open_mm)
    alpha[open_mm <= CLOSED_MM] = 0.0  # already closed: untouched
    dw = ((g_rest[None, :] - d) @ gain.T) * alpha[:, None]
    weights = (w + dw).astype(np.float32)
    out = replace(anim, weights=weights, info={**anim.info, "guided_frames": int((alpha > 0).sum())})
    changed = np.flatnonzero(alpha > 0)
    if changed.size:  # only those frames move: base + weights @ basis there
        vertices = anim.vertices.copy()
        vertices[changed] = (anim.base.reshape(1, -1) + weights[changed] @ anim.basis.reshape(K, -1)).reshape(
            changed.size, -1, 3
        )
        out.vertices = vertices
    return out


# A frame whose summed M/B/P probability from the audio model's phone head is at least this counts as a
# bilabial heard. On the real-speech dev set, closing the heard bilabials the motion left open raised closure
# recall from 0.900 to 0.927 while the lips closed on 52 instead of 51 of 3290 frames away from any m/b/p
# (0.5: 0.936 and 62; 0.3: 0.964 and 85). The synthetic test speakers' L2 lip did not change (2.4695 mm).
# Re-checked on the `tune` half alone (issue 33): 0.5 and 0.4 add 4 and 9 false-closure frames there for 1 and
# 2 more of its 55 m/b/p, so 0.7 stays.
HEARD_BILABIAL_P = 0.7
# A short bilabial (< 50 ms, about one motion frame) rarely keeps the phone head at 0.7 for a whole frame, but its
# mass shows over a short window. With `short`, a frame where the M+B+P probability summed over SHORT_WINDOW frames
# (100 ms) is a local maximum (over +-2 frames) and at least SHORT_MASS, outside the heard runs above and with no
# closed frame from 2 frames before to 1 after, gets one closed frame. Chosen on the `tune` half of the dev set
# among windows of 2-5 frames and masses 0.5-3: the largest gain with no more false closures there (0.909 ->
# 0.927, 26 false-closure frames before and after). Not on by default: on the `confirm` half it closed no more
# m/b/p (0.945) and added 5 false-closure frames (26 -> 31), so the gain did not transfer (docs/real_speech.md).
SHORT_WINDOW = 3
SHORT_MASS = 1.0
SHORT_PEAK_RADIUS = 2
SHORT_CLOSED_NEAR = (2, 1)  # frames before / after a peak in which a closed frame means it is closed already


def heard_bilabials(
    phone_probs: np.ndarray | None, phone_names: Iterable[str], fps: int, threshold: float = HEARD_BILABIAL_P
) -> tuple[list[str], np.ndarray]:
    """Runs of frames where the phone head hears a bilabial (P(M)+P(B)+P(P) >= threshold), as M segments."""
    mass = _bilabial_mass(phone_probs, phone_names)
    if mass is None:
        return [], np.zeros((0, 2))
    on = np.r_[False, mass >= threshold, False]
    edges = np.flatnonzero(on[1:] != on[:-1])  # starts and ends, alternating
    starts, ends = edges[0::2], edges[1::2]
    return ["M"] * len(starts), np.stack([starts / fps, ends / fps], axis=1).astype(np.float64).reshape(-1, 2)


def _bilabial_mass(phone_probs: np.ndarray | None, phone_names: Iterable[str]) -> np.ndarray | None:
    """(T,) P(M)+P(B)+P(P) per frame, None without a phone head."""
    names = list(phone_names)
    cols = [names.index(p) for p in sorted(BILABIALS) if p in names]
    if phone_probs is None or not cols:
        return None
    return phone_probs[:, cols].sum(axis=1)


def short_bilabial_peaks(
    phone_probs: np.ndarray | None,
    phone_names: Iterable[str],
    threshold: float = HEARD_BILABIAL_P,
    window: int = SHORT_WINDOW,
    mass: float = SHORT_MASS,
) -> np.ndarray:
    """(T,) bool: the frames where a short bilabial is heard (see SHORT_MASS): local maxima of the bilabial mass
    summed over `window` frames reaching `mass`, outside the frames at or above `threshold`."""
    m = _bilabial_mass(phone_probs, phone_names)
    if m is None:
        return np.zeros(0 if phone_probs is None else len(phone_probs), bool)
    summed = np.convolve(m, np.ones(window), "same")
    r = SHORT_PEAK_RADIUS
    padded = np.pad(summed, r, constant_values=-np.inf)
    local_max = np.max(np.stack([padded[k : k + len(m)] for k in range(2 * r + 1)]), axis=0)
    return (summed >= mass) & (summed >= local_max) & (m < threshold)


# The generic style's closures are speech content, not style. The viseme transformer is style-agnostic, and the
# generic motion decoder was trained on every training style at once: where it brings the lips together, the
# speech has a closure. An adapted profile learns its basis from a few seconds of one person, and on real voices
# it leaves more of those closures open. On the real-speech dev set, bench-enrol's 8 speakers of seeds 7717 and
# 4242 (32 mesh profiles: joined and separate clips) closed 0.910 and 0.907 of the 110 m/b/p on average with the
# heard bilabials closed, 26 of 32 under the generic style's 0.927. Closing a profile's lips also on every frame
# where the generic lips are within GENERIC_CLOSED_MM of their rest gap: 0.929 and 0.928, none under, with the
# lips closed away from any m/b/p on 54.0 and 59.0 of 3290 speech frames (41.3 and 46.8 before; the generic
# style: 52); on synthetic speech the profiles' held-out lip-sync rose 0.6-1.1 % and L2 lip did not move.
# Constraining only the core of each such run, as for an aligned phone, left 1 and 3 under (by one frame at a
# scoring window's edge). 1 mm is the closure metric's own floor. docs/results/enrolment-history.md has the numbers.
GENERIC_CLOSED_MM = 1.0


def generic_closed_frames(
    generic_vertices: np.ndarray,
    generic_template: np.ndarray,
    inner_lip_pair: Sequence[int] | np.ndarray,
    threshold_mm: float = GENERIC_CLOSED_MM,
) -> np.ndarray:
    """(T,) bool: the frames where the generic style's lips are within `threshold_mm` of its neutral's gap."""
    u, lo = (int(i) for i in inner_lip_pair)
    gap = np.linalg.norm(generic_vertices[:, u] - generic_vertices[:, lo], axis=1)
    rest = np.linalg.norm(generic_template[u] - generic_template[lo])
    return (gap - rest) * 1000.0 <= threshold_mm


def close_heard_bilabials(
    anim: Animation,
    lip_vertices: np.ndarray,
    threshold: float = HEARD_BILABIAL_P,
    generic: tuple[np.ndarray, np.ndarray] | None = None,
    short: bool = False,
) -> Animation:
    """`anim` with its lips closed (in the profile's own basis, like a transcript's) at the bilabials its audio
    model heard but its motion left open, and (`short`) one frame at each short bilabial heard
    (short_bilabial_peaks); the same object when there is nothing to close. `generic`: the generic style's
    (vertices, template) on the same audio, for a profile: the profile's lips also close on every frame where
    the generic lips are closed (GENERIC_CLOSED_MM)."""
    phones, times = heard_bilabials(anim.phone_probs, anim.phone_names, anim.fps, threshold)
    out, closed = anim, {}
    if phones:
        out = close_bilabials(anim, phones, times, lip_vertices)
        closed["heard"] = out.info.pop("guided_frames")
    if short and anim.phone_probs is not None:
        peaks = short_bilabial_peaks(anim.phone_probs, anim.phone_names, threshold)
        if peaks.any():
            is_closed = _open_mm(out) <= CLOSED_MM
            before, after = SHORT_CLOSED_NEAR
            for t in np.flatnonzero(peaks):
                if is_closed[max(0, t - before) : t + after + 1].any():
                    peaks[t] = False
            if peaks.any():
                out = close_frames(out, peaks, lip_vertices)
                closed["short"] = out.info.pop("guided_frames")
    if generic is not None:
        frames = generic_closed_frames(generic[0], generic[1], anim.inner_lip_pair)
        if frames.any():
            candidate = close_frames(out, frames, lip_vertices)
            more = candidate.info.pop("guided_frames")
            if more:
                out, closed["generic_style"] = candidate, more
    if out is anim:
        return anim
    out.info["closed_bilabial_frames"] = sum(closed.values())
    if generic is not None:
        out.info["closed_frames"] = closed
    return out


def _open_mm(anim: Animation) -> np.ndarray:
    """(T,) mm by which the inner-lip midpoints are further apart than in the neutral face."""
    u, lo = (int(i) for i in anim.inner_lip_pair)
    gap = np.linalg.norm(anim.vertices[:, u].astype(np.float64) - anim.vertices[:, lo], axis=1)
    rest = np.linalg.norm(anim.template[u].astype(np.float64) - anim.template[lo])
    return (gap - rest) * 1000.0
