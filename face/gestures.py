"""Blinks, gaze, brows and head motion timed to the speech's prosody: a procedural layer over the lip-sync.

These are procedural timing rules built on published statistics of human behaviour, not a learned model:
- blinks: a renewal process at the person's rate (Bentivoglio et al. 1997: 17/min at rest, 26/min in
  conversation), each blink moved to a nearby pause, phrase end or word onset when one comes while it is due
  and kept off mid-vowel frames (speakers blink at pauses and at the starts of words: Cummins 2012; Nakano &
  Kitazawa 2010); a fast close (~100 ms), a short hold, a slower open; ~10 % are doubles;
- gaze: fixations with small saccades between them, and a glance away at phrase starts (speakers look away as
  they begin an utterance and back towards its end: Kendon 1967; Argyle & Cook 1976); saccade durations from
  the main sequence (about 21 ms + 2.2 ms per degree); both eyes verge on a point 1 m away; the lids follow
  vertical gaze a little;
- brows: a raise at a share of the F0 accents (brow movements accompany F0 rises and accents: Cave et al. 1996;
  Munhall et al. 2004), a slight frown over low-pitched loud stretches;
- head: small nods on stressed syllables, posture shifts at phrase starts (head motion tracks F0 and stress:
  Hadar et al. 1983; Yehia et al. 2002; Munhall et al. 2004), plus a slow idle sway at the person's main
  frequency.

Every decision at frame t reads prosody (face/prosody.py) up to frame t + `lookahead_frames` and nothing later,
and each kind of behaviour draws from its own numpy Generator seeded from `seed` in frame order, so
GestureStream (fed a growing prosody) gives the same output as `gestures_for` on the whole clip.

Conventions (docs/gestures.md): head_pose (T,3) degrees [yaw, pitch, roll], right-handed rotations about the
mesh axes (+x the subject's left, +y up, +z towards the viewer): yaw about +y (positive turns the face towards
the subject's left), pitch about +x (positive tips the nose down), roll about +z (positive lifts the subject's
left side); applied as R = Ry(yaw) Rx(pitch) Rz(roll). gaze (T,4) degrees [left yaw, left pitch, right yaw,
right pitch] with the same signs (yaw positive towards the subject's left, pitch positive up).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from imitator.face.arkit import ARKIT_NAMES
from imitator.face.prosody import Prosody, analyse

_I = {n: i for i, n in enumerate(ARKIT_NAMES)}
VERGENCE_DISTANCE_M = 1.0
HALF_IPD_M = 0.031
GAZE_FULL_YAW_DEG = 30.0  # an ARKit eyeLookIn/Out weight of 1
GAZE_FULL_PITCH_DEG = 25.0  # an ARKit eyeLookUp/Down weight of 1


class GestureConfigError(ValueError):
    """A bad gesture setting; `field` names it (the service turns it into a 422)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


def _check(name: str, value, lo: float, hi: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise GestureConfigError(name, f"must be a number within [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class NonverbalStyle:
    """A person's non-verbal style: generic values unless measured from their enrolment video."""

    blink_rate_per_min: float = 20.0  # between Bentivoglio's rest (17) and conversation (26)
    blink_duration_s: float = 0.33  # close + hold + open
    head_rms_deg: float = 3.0  # angular RMS of the head rotation about its mean
    head_frequency_hz: float = 0.35  # the idle sway's main frequency
    brow_activity: float = 0.5  # the share of F0 accents that get a brow raise

    def __post_init__(self):
        _check("style.blink_rate_per_min", self.blink_rate_per_min, 0.0, 60.0)
        _check("style.blink_duration_s", self.blink_duration_s, 0.15, 0.8)
        _check("style.head_rms_deg", self.head_rms_deg, 0.0, 15.0)
        _check("style.head_frequency_hz", self.head_frequency_hz, 0.05, 3.0)
        _check("style.brow_activity", self.brow_activity, 0.0, 1.0)


@dataclass(frozen=True)
class GestureConfig:
    enabled: bool = True
    seed: int = 0
    blink_rate: float = 1.0  # scales the style's blink rate
    head: float = 1.0  # scales head motion
    brows: float = 1.0  # scales brow raises and frowns
    gaze: float = 1.0  # scales saccade and glance amplitudes
    style: NonverbalStyle = field(default_factory=NonverbalStyle)
    lookahead_frames: int = 9  # the stream's default lookahead (300 ms at 30 fps)

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise GestureConfigError("gestures.enabled", f"must be true or false, got {self.enabled!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise GestureConfigError("gestures.seed", f"must be an integer within [0, 2^63), got {self.seed!r}")
        for name in ("blink_rate", "head", "brows", "gaze"):
            _check(f"gestures.{name}", getattr(self, name), 0.0, 3.0)
        if not isinstance(self.style, NonverbalStyle):
            raise GestureConfigError("gestures.style", "must be a NonverbalStyle")
        if (
            isinstance(self.lookahead_frames, bool)
            or not isinstance(self.lookahead_frames, int)
            or not 0 <= self.lookahead_frames <= 60
        ):
            raise GestureConfigError(
                "gestures.lookahead_frames", f"must be an integer within [0, 60], got {self.lookahead_frames!r}"
            )


@dataclass(frozen=True)
class Blink:
    frame: int  # first frame of the close
    duration_s: float
    double: bool = False  # the second of a double blink


@dataclass
class Gestures:
    fps: int
    arkit: np.ndarray  # (T,52) float32 in ARKIT_NAMES order; zeros on the mouth, jaw and cheek channels
    head_pose: np.ndarray  # (T,3) float32 degrees [yaw, pitch, roll] (module docstring)
    gaze: np.ndarray  # (T,4) float32 degrees [left yaw, left pitch, right yaw, right pitch]
    blinks: list[Blink] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.arkit.shape[0])

    @staticmethod
    def empty(num_frames: int, fps: int) -> Gestures:
        return Gestures(
            fps,
            np.zeros((num_frames, len(ARKIT_NAMES)), np.float32),
            np.zeros((num_frames, 3), np.float32),
            np.zeros((num_frames, 4), np.float32),
            [],
        )

    def channel(self, name: str) -> np.ndarray:
        return self.arkit[:, _I[name]]


def head_rotations(head_pose: np.ndarray) -> np.ndarray:
    """(T,3) degrees -> (T,3,3) rotation matrices R = Ry(yaw) Rx(pitch) Rz(roll) (column vectors)."""
    y, p, r = (np.radians(np.asarray(head_pose, np.float64)[:, k]) for k in range(3))
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    one, zero = np.ones_like(y), np.zeros_like(y)
    Ry = np.stack([np.stack([cy, zero, sy], -1), np.stack([zero, one, zero], -1), np.stack([-sy, zero, cy], -1)], -2)
    Rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cp, -sp], -1), np.stack([zero, sp, cp], -1)], -2)
    Rz = np.stack([np.stack([cr, -sr, zero], -1), np.stack([sr, cr, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return Ry @ Rx @ Rz


# ----------------------------------------------------------------------------- kernels


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


BLINK_CLOSE_S, BLINK_HOLD_S = 0.10, 0.07


def blink_curve(t_s: np.ndarray, duration_s: float) -> np.ndarray:
    """Lid closure (0 open, 1 closed) at `t_s` seconds after the blink starts."""
    c, h = BLINK_CLOSE_S, BLINK_HOLD_S
    o = max(1.5 * c, duration_s - c - h)
    t = np.asarray(t_s, np.float64)
    w = np.where(t < c, _smooth(t / c), np.where(t < c + h, 1.0, 1.0 - _smooth((t - c - h) / o)))
    return np.where((t < 0) | (t > c + h + o), 0.0, w)


def _bump(t_s: np.ndarray, rise: float, fall: float) -> np.ndarray:
    """0 -> 1 over `rise` s, back to 0 over `fall` s."""
    t = np.asarray(t_s, np.float64)
    return np.where(t < 0, 0.0, np.where(t < rise, _smooth(t / rise), 1.0 - _smooth((t - rise) / fall)))


# ----------------------------------------------------------------------------- the generator

BROW_LEAD, NOD_LEAD = 3, 2  # frames a raise / nod starts before its accent / stressed nucleus


class GestureStream:
    """The gesture generator, frame by frame. `push(prosody)` with the prosody of the frames heard so far
    (a growing Prosody, e.g. face.prosody.ProsodyStream's) returns the frames that became final: every
    frame up to (frames heard - lookahead); `finish(prosody)` returns the rest."""

    def __init__(self, config: GestureConfig, fps: int = 30):
        self.cfg, self.fps = config, int(fps)
        self.L = int(config.lookahead_frames)
        ss = np.random.SeedSequence(int(config.seed))
        kinds = ("blink", "gaze", "brow", "head", "idle")
        self._rng = {k: np.random.Generator(np.random.PCG64(s)) for k, s in zip(kinds, ss.spawn(5), strict=True)}
        st = config.style
        self._rate = st.blink_rate_per_min * config.blink_rate
        self._ibi = 60.0 * self.fps / self._rate if self._rate > 0 else math.inf
        self._decided = 0
        self.blinks: list[Blink] = []
        self._last_blink = -(10**9)
        self._due = self._draw_due()
        self._double_at = -1
        # gaze and posture are piecewise: each saccade / posture shift starts a segment (frame, ...) that holds
        # until the next one, so a frame's value is computed from the segment it falls in
        self._saccades: list[tuple[int, int, np.ndarray, np.ndarray]] = [(0, 1, np.zeros(2), np.zeros(2))]
        self._next_saccade = int(self._rng["gaze"].uniform(0.4, 1.2) * self.fps)
        self._return_at = -1
        self._brow_onsets: list[tuple[int, float]] = []
        self._last_brow = -(10**9)
        self._frown = 0.0
        self._frown_track: list[float] = []
        self._nods: list[tuple[int, float]] = []
        self._last_nod = -(10**9)
        self._postures: list[tuple[int, np.ndarray, np.ndarray]] = [(0, np.zeros(3), np.zeros(3))]
        # idle sway: three partials per axis around the main frequency, random phases
        f0 = st.head_frequency_hz
        self._idle_f = np.array([0.55, 1.0, 1.7]) * f0
        self._idle_ph = self._rng["idle"].uniform(0, 2 * np.pi, (3, 3))
        # the first event of each (kind, frame) seen so far: the frame it is known at, and its strength
        self._events_seen = 0
        self._known = {k: np.full(0, _NEVER, np.int64) for k in _USED_KINDS}
        self._strength = {k: np.zeros(0) for k in _USED_KINDS}

    # ------------------------------------------------------------------ decisions (read frames <= t + L)

    def _draw_due(self) -> float:
        if not math.isfinite(self._ibi):
            return math.inf
        return float(self._rng["blink"].gamma(4.0, self._ibi / 4.0))

    def _take_events(self, P: Prosody, size: int) -> None:
        """Index the prosody's new events (P grows between pushes: only those after the last push are new)."""
        for k in _USED_KINDS:
            if len(self._known[k]) < size:
                grow = max(size, 2 * len(self._known[k]))
                self._known[k] = np.concatenate([self._known[k], np.full(grow - len(self._known[k]), _NEVER)])
                self._strength[k] = np.concatenate([self._strength[k], np.zeros(grow - len(self._strength[k]))])
        for e in P.events[self._events_seen :]:
            known = self._known.get(e.kind)
            if known is not None and known[e.frame] == _NEVER:
                known[e.frame] = e.known_at
                self._strength[e.kind][e.frame] = e.strength
        self._events_seen = len(P.events)

    def _features(self, P: Prosody, a: int, b: int) -> dict:
        """What each frame t in [a, b) may know with its lookahead (frames < horizon = min(n, t + L + 1)), for
        all frames at once: the event flags and strengths and the prosody windows the decisions read."""
        n, L = P.num_frames, self.L
        t = np.arange(a, b)
        horizon = np.minimum(n, t + L + 1)
        self._take_events(P, b + max(L, BROW_LEAD, NOD_LEAD) + 2)
        K, S = self._known, self._strength

        def seen(kind, frames):  # the event (kind, frame) is decided before the horizon (False off the clip)
            ok = frames >= 0
            return ok & (K[kind][np.maximum(frames, 0)] < horizon)

        def window(x, fill, back, fwd):  # rows t: x[t - back .. t + fwd], `fill` off [0, n) and past t + L
            pad = np.full(back + (b - a) + fwd, fill, dtype=x.dtype)
            lo, hi = max(0, a - back), min(n, b + fwd)
            pad[lo - (a - back) : hi - (a - back)] = x[lo:hi]
            w = np.lib.stride_tricks.sliding_window_view(pad, back + fwd + 1).copy()
            if fwd > L:
                w[:, back + L + 1 :] = fill
            return w

        E = P.energy_db
        local_peak = window(E, -np.inf, 3, 3).max(1).astype(np.float64)
        peak_vowel = P.voiced[a:b] & (E[a:b].astype(np.float64) > local_peak - 1.5)
        sp_back = window(P.speech, False, 4, 0)
        in_pause = ~sp_back.any(1)
        kp = window(K["pause"], _NEVER, 0, L)
        pause_soon = (kp < horizon[:, None]).any(1)
        # the frown's window: frames max(0, t - 5) .. min(horizon, t + 6) - 1
        st = window(P.f0_st, np.float32(np.nan), 5, 5)
        inside = window(np.ones(n, bool), False, 5, 5)
        spw = window(P.speech, False, 5, 5)
        count = inside.sum(1)
        fin = np.isfinite(st)
        nfin = fin.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(fin, st, 0).astype(np.float64).sum(1) / nfin
        low = (nfin >= 0.6 * count) & (spw.sum(1) / count > 0.8)
        # float32 nanmean rounds differently: where it could matter (a mean within 1e-3 of the cut) take it
        for i in np.flatnonzero(low & (np.abs(mean + 2.0) < 1e-3)).tolist():
            lo, hi = max(0, a + i - 5), int(min(horizon[i], a + i + 6))
            mean[i] = np.nanmean(P.f0_st[lo:hi])
        low &= mean < -2.0
        acc_f, nuc_f = t + BROW_LEAD, t + NOD_LEAD
        return {
            "strong": (seen("pause", t - 1) | seen("phrase_end", t)).tolist(),
            "weak": (seen("word_onset", t + 1) | seen("phrase_start", t + 1)).tolist(),
            "peak_vowel": peak_vowel.tolist(),
            "in_pause": in_pause.tolist(),
            "pause_soon": pause_soon.tolist(),
            "phrase_start": seen("phrase_start", t).tolist(),
            "accent": np.where(seen("accent", acc_f), S["accent"][acc_f], np.nan).tolist(),
            "stressed": np.where(seen("stressed", nuc_f), S["stressed"][nuc_f], np.nan).tolist(),
            "low": low.tolist(),
        }

    def _decide_all(self, P: Prosody, a: int, b: int) -> None:
        f = self._features(P, a, b)
        fps = self.fps
        rb, g, rbrow, h = self._rng["blink"], self._rng["gaze"], self._rng["brow"], self._rng["head"]
        amp = self.cfg.gaze
        brow_activity, brows = self.cfg.style.brow_activity, self.cfg.brows
        half_s, brow_gap, nod_gap = int(0.5 * fps), int(0.4 * fps), int(0.35 * fps)
        frown_target = 0.25 * brows
        for i, t in enumerate(range(a, b)):
            u = rb.random()
            since = t - self._last_blink
            # --- blinks
            if self._double_at == t:
                self._add_blink(t, double=True)
            elif since > half_s and math.isfinite(self._due):
                due = self._due
                if f["strong"][i] and since >= 0.6 * due and u < 0.95:
                    self._add_blink(t)
                elif f["weak"][i] and since >= 1.1 * due and u < 0.5:
                    self._add_blink(t)
                elif f["in_pause"][i] and since >= due:
                    self._add_blink(t)
                elif since >= 1.8 * due and not f["pause_soon"][i] and (not f["peak_vowel"][i] or since >= 2.5 * due):
                    # an overdue blink waits for a pause the lookahead already sees coming
                    self._add_blink(t)
            # --- gaze
            if f["phrase_start"][i] and g.random() < 0.6:
                side = 1.0 if g.random() < 0.5 else -1.0
                self._saccade(t, np.array([side * g.uniform(5, 11), g.uniform(-5, 3)]) * amp)
                self._return_at = t + int(g.uniform(0.5, 1.2) * fps)
            elif t == self._return_at:
                self._saccade(t, g.normal(0, 1.0, 2) * amp)
                self._return_at = -1
            elif t >= self._next_saccade and self._return_at < 0:
                self._saccade(t, np.clip(g.normal(0, 1.5, 2), -4, 4) * amp)
            # --- brows: a raise starting BROW_LEAD frames before an accent
            acc = f["accent"][i]
            if acc == acc and t - self._last_brow > brow_gap:  # acc == acc: an accent is seen (not NaN)
                if rbrow.random() < brow_activity:
                    self._brow_onsets.append((t, (0.45 + 0.45 * acc) * brows))
                    self._last_brow = t
            target = frown_target if f["low"][i] else 0.0
            self._frown += (target - self._frown) * 0.12
            self._frown_track.append(self._frown)
            # --- head: nods on stressed nuclei, posture shifts at phrase starts
            nuc = f["stressed"][i]
            if nuc == nuc and t - self._last_nod > nod_gap and h.random() < 0.7:
                self._nods.append((t, (0.8 + 1.2 * nuc)))
                self._last_nod = t
            if f["phrase_start"][i]:
                frm = self._posture_now(t)
                _, _, target_pose = self._postures[-1]
                self._postures.append((t, frm, np.clip(target_pose * 0.5 + h.normal(0, [2.0, 1.0, 1.2]), -5, 5)))

    def _add_blink(self, t: int, double: bool = False) -> None:
        r = self._rng["blink"]
        dur = self.cfg.style.blink_duration_s * float(r.uniform(0.85, 1.15))
        self.blinks.append(Blink(t, dur, double))
        self._last_blink = t
        if not double and r.random() < 0.10:
            self._double_at = t + int(round((dur + r.uniform(0.02, 0.08)) * self.fps))
        self._due = self._draw_due()

    def _saccade(self, t: int, target: np.ndarray) -> None:
        frm = self._gaze_at(t)
        amp = float(np.linalg.norm(target - frm))
        self._saccades.append((t, max(1, int(math.ceil((0.021 + 0.0022 * amp) * self.fps))), frm, target))
        self._next_saccade = t + int(self._rng["gaze"].uniform(0.4, 1.5) * self.fps)

    def _gaze_at(self, t: int) -> np.ndarray:
        at, length, frm, target = self._saccades[-1]
        x = (t - at + 1) / length
        return frm + (target - frm) * float(_smooth(x))

    def _posture_now(self, t: int) -> np.ndarray:
        at, frm, target = self._postures[-1]
        x = (t - at) / (0.6 * self.fps)
        return frm + (target - frm) * float(_smooth(x))

    # ------------------------------------------------------------------ the stream

    def _advance(self, P: Prosody, limit: int) -> Gestures:
        start = self._decided
        if limit > start:
            self._decide_all(P, start, limit)
        self._decided = max(self._decided, limit)
        return self._render(start, self._decided)

    def push(self, prosody: Prosody) -> Gestures:
        if not self.cfg.enabled:
            return self._off(prosody.num_frames - self.L)
        return self._advance(prosody, max(self._decided, prosody.num_frames - self.L))

    def finish(self, prosody: Prosody) -> Gestures:
        if not self.cfg.enabled:
            return self._off(prosody.num_frames)
        return self._advance(prosody, prosody.num_frames)

    def _off(self, upto: int) -> Gestures:
        start, self._decided = self._decided, max(self._decided, upto)
        return Gestures.empty(self._decided - start, self.fps)

    def _segments_over(self, segs: list, a: int, b: int, value) -> np.ndarray:
        """A piecewise track over frames [a, b): each segment (frame, ...) from its frame to the next one's."""
        starts = [s[0] for s in segs]
        k = max(0, bisect.bisect_right(starts, a) - 1)
        parts = []
        for j in range(k, len(segs)):
            lo = max(a, segs[j][0])
            hi = min(b, segs[j + 1][0]) if j + 1 < len(segs) else b
            if lo >= b:
                break
            if hi > lo:
                parts.append(value(segs[j], np.arange(lo, hi)))
        return np.concatenate(parts)

    def _gaze_track(self, a: int, b: int) -> np.ndarray:
        def value(seg, ts):
            at, length, frm, target = seg
            s = _smooth((ts - at + 1) / length)
            return frm[None] + (target - frm)[None] * s[:, None]

        return self._segments_over(self._saccades, a, b, value)

    def _posture_track(self, a: int, b: int) -> np.ndarray:
        def value(seg, ts):
            at, frm, target = seg
            s = _smooth((ts - at) / (0.6 * self.fps))
            return frm[None] + (target - frm)[None] * s[:, None]

        return self._segments_over(self._postures, a, b, value)

    def _render(self, a: int, b: int) -> Gestures:
        fps, T = self.fps, b - a
        out = Gestures.empty(T, fps)
        if T <= 0:
            return out
        # each kernel lasts under a second: only the events starting within [a - fps, b] touch these frames,
        # and each is evaluated on its own frames only (zero elsewhere, as on the whole range)
        out.blinks = [bl for bl in self.blinks[_first_from(self.blinks, a, lambda x: x.frame) :] if bl.frame < b]
        blink = np.zeros(T)
        for bl in self.blinks[_first_from(self.blinks, a - fps, lambda x: x.frame) :]:
            if bl.frame > b:
                break
            lo, hi = max(a, bl.frame), min(b, bl.frame + fps + 1)
            if hi > lo:
                ts = np.arange(lo, hi)
                seg = blink[lo - a : hi - a]
                np.maximum(seg, blink_curve((ts - bl.frame + 0.5) / fps, bl.duration_s), out=seg)
        gaze = self._gaze_track(a, b)
        verge = math.degrees(math.atan2(HALF_IPD_M, VERGENCE_DISTANCE_M))
        out.gaze[:] = np.c_[gaze[:, 0] - verge, gaze[:, 1], gaze[:, 0] + verge, gaze[:, 1]]
        # lids follow vertical gaze: looking down lowers the upper lid, looking up lifts it
        down = np.clip(-gaze[:, 1] / GAZE_FULL_PITCH_DEG, 0, 1) * 0.35
        up = np.clip(gaze[:, 1] / GAZE_FULL_PITCH_DEG, 0, 1) * 0.4
        lid = blink + (1 - blink) * down
        for side, yaw in (("Left", out.gaze[:, 0]), ("Right", out.gaze[:, 2])):
            out.arkit[:, _I["eyeBlink" + side]] = lid
            out.arkit[:, _I["eyeWide" + side]] = up * (1 - blink)
            outward = yaw if side == "Left" else -yaw
            out.arkit[:, _I["eyeLookOut" + side]] = np.clip(outward / GAZE_FULL_YAW_DEG, 0, 1)
            out.arkit[:, _I["eyeLookIn" + side]] = np.clip(-outward / GAZE_FULL_YAW_DEG, 0, 1)
            out.arkit[:, _I["eyeLookUp" + side]] = np.clip(gaze[:, 1] / GAZE_FULL_PITCH_DEG, 0, 1)
            out.arkit[:, _I["eyeLookDown" + side]] = np.clip(-gaze[:, 1] / GAZE_FULL_PITCH_DEG, 0, 1)
        brow = np.zeros(T)
        for t0, amp in self._brow_onsets[_first_from(self._brow_onsets, a - fps, lambda x: x[0]) :]:
            if t0 > b:
                break
            lo, hi = max(a, t0), min(b, t0 + fps + 1)
            if hi > lo:
                seg = brow[lo - a : hi - a]
                np.maximum(seg, amp * _bump((np.arange(lo, hi) - t0) / fps, 0.12, 0.35), out=seg)
        brow = np.minimum(brow, 1.0)
        out.arkit[:, _I["browInnerUp"]] = brow
        out.arkit[:, _I["browOuterUpLeft"]] = out.arkit[:, _I["browOuterUpRight"]] = 0.8 * brow
        frown = np.array(self._frown_track[a:b]) * (1 - brow)
        out.arkit[:, _I["browDownLeft"]] = out.arkit[:, _I["browDownRight"]] = frown
        # head: idle sway + nods + posture, scaled to the style's RMS (the gains are calibrated so the sum's
        # RMS on speech is about head_rms_deg; docs/gestures.md has the measurement)
        scale = self.cfg.style.head_rms_deg * self.cfg.head / 3.0
        ts = np.arange(a, b)
        tt = (ts + 0.5) / fps
        idle = np.zeros((T, 3))
        for k, (axis_amp) in enumerate((1.4, 1.0, 0.6)):
            for j, f in enumerate(self._idle_f):
                idle[:, k] += axis_amp * (0.6, 1.0, 0.4)[j] * np.sin(2 * np.pi * f * tt + self._idle_ph[k, j])
        nod = np.zeros(T)
        for t0, amp in self._nods[_first_from(self._nods, a - fps, lambda x: x[0]) :]:
            if t0 > b:
                break
            lo, hi = max(a, t0), min(b, t0 + fps + 1)
            if hi > lo:
                nod[lo - a : hi - a] += amp * _bump((np.arange(lo, hi) - t0) / fps, 0.15, 0.3)
        head = idle + self._posture_track(a, b)
        head[:, 1] += nod
        out.head_pose[:] = head * scale
        return out


_NEVER = np.iinfo(np.int64).max  # an event not (yet) seen
_USED_KINDS = ("pause", "phrase_end", "phrase_start", "word_onset", "accent", "stressed")


def _first_from(items: list, frame: int, key) -> int:
    """The index of the first of `items` (in frame order) whose frame is >= `frame`."""
    return bisect.bisect_left(items, frame, key=key)


def _concat(parts: list[Gestures], fps: int) -> Gestures:
    blinks = []
    for p in parts:
        blinks += p.blinks
    return Gestures(
        fps,
        np.concatenate([p.arkit for p in parts]),
        np.concatenate([p.head_pose for p in parts]),
        np.concatenate([p.gaze for p in parts]),
        blinks,
    )


def gestures_from_prosody(prosody: Prosody, config: GestureConfig) -> Gestures:
    return GestureStream(config, prosody.fps).finish(prosody)


def gestures_for(audio: np.ndarray, fps: int, num_frames: int, config: GestureConfig) -> Gestures:
    """The gesture layer for a whole clip of 16 kHz mono audio, `num_frames` frames at `fps`."""
    if not config.enabled:
        return Gestures.empty(num_frames, fps)
    return gestures_from_prosody(analyse(audio, fps, num_frames), config)
