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
        self._emitted = 0
        self.blinks: list[Blink] = []
        self._last_blink = -(10**9)
        self._due = self._draw_due()
        self._double_at = -1
        self._gaze_target = np.zeros(2)
        self._gaze_from = np.zeros(2)
        self._saccade_at, self._saccade_len = 0, 1
        self._next_saccade = int(self._rng["gaze"].uniform(0.4, 1.2) * self.fps)
        self._return_at = -1
        self._brow_onsets: list[tuple[int, float]] = []
        self._last_brow = -(10**9)
        self._frown = 0.0
        self._frown_track: list[float] = []
        self._nods: list[tuple[int, float]] = []
        self._last_nod = -(10**9)
        self._posture = np.zeros(3)
        self._posture_from = np.zeros(3)
        self._posture_at = 0
        # idle sway: three partials per axis around the main frequency, random phases
        f0 = st.head_frequency_hz
        self._idle_f = np.array([0.55, 1.0, 1.7]) * f0
        self._idle_ph = self._rng["idle"].uniform(0, 2 * np.pi, (3, 3))
        self._gaze_track: list[np.ndarray] = []

    # ------------------------------------------------------------------ decisions (read frames <= t + L)

    def _draw_due(self) -> float:
        if not math.isfinite(self._ibi):
            return math.inf
        return float(self._rng["blink"].gamma(4.0, self._ibi / 4.0))

    def _decide(self, t: int, P: Prosody, ev: dict, horizon: int) -> None:
        fps = self.fps
        u = self._rng["blink"].random()
        since = t - self._last_blink
        sp = P.speech
        # --- blinks
        if self._double_at == t:
            self._add_blink(t, double=True)
        elif since > int(0.5 * fps) and math.isfinite(self._due):
            strong = ("pause", t - 1) in ev or ("phrase_end", t) in ev
            weak = ("word_onset", t + 1) in ev or ("phrase_start", t + 1) in ev
            local_peak = float(np.max(P.energy_db[max(0, t - 3) : min(horizon, t + 4)]))
            peak_vowel = bool(P.voiced[t]) and float(P.energy_db[t]) > local_peak - 1.5
            in_pause = not sp[t] and not sp[max(0, t - 4) : t + 1].any()
            # an overdue blink waits for a pause the lookahead already sees coming
            pause_soon = any(("pause", k) in ev for k in range(t, horizon))
            if strong and since >= 0.6 * self._due and u < 0.95:
                self._add_blink(t)
            elif weak and since >= 1.1 * self._due and u < 0.5:
                self._add_blink(t)
            elif in_pause and since >= self._due:
                self._add_blink(t)
            elif since >= 1.8 * self._due and not pause_soon and (not peak_vowel or since >= 2.5 * self._due):
                self._add_blink(t)
        # --- gaze
        g = self._rng["gaze"]
        amp = self.cfg.gaze
        if ("phrase_start", t) in ev and g.random() < 0.6:
            side = 1.0 if g.random() < 0.5 else -1.0
            self._saccade(t, np.array([side * g.uniform(5, 11), g.uniform(-5, 3)]) * amp)
            self._return_at = t + int(g.uniform(0.5, 1.2) * fps)
        elif t == self._return_at:
            self._saccade(t, g.normal(0, 1.0, 2) * amp)
            self._return_at = -1
        elif t >= self._next_saccade and self._return_at < 0:
            self._saccade(t, np.clip(g.normal(0, 1.5, 2), -4, 4) * amp)
        # --- brows: a raise starting BROW_LEAD frames before an accent
        b = self._rng["brow"]
        acc = ev.get(("accent", t + BROW_LEAD))
        if acc is not None and t - self._last_brow > int(0.4 * fps):
            if b.random() < self.cfg.style.brow_activity:
                self._brow_onsets.append((t, (0.45 + 0.45 * acc.strength) * self.cfg.brows))
                self._last_brow = t
        lo, hi = max(0, t - 5), min(horizon, t + 6)
        st = P.f0_st[lo:hi]
        low = np.isfinite(st).sum() >= 0.6 * (hi - lo) and np.nanmean(st) < -2.0 and sp[lo:hi].mean() > 0.8
        target = 0.25 * self.cfg.brows if low else 0.0
        self._frown += (target - self._frown) * 0.12
        self._frown_track.append(self._frown)
        # --- head: nods on stressed nuclei, posture shifts at phrase starts
        h = self._rng["head"]
        nuc = ev.get(("stressed", t + NOD_LEAD))
        if nuc is not None and t - self._last_nod > int(0.35 * fps) and h.random() < 0.7:
            self._nods.append((t, (0.8 + 1.2 * nuc.strength)))
            self._last_nod = t
        if ("phrase_start", t) in ev:
            self._posture_from = self._posture_now(t)
            self._posture = np.clip(self._posture * 0.5 + h.normal(0, [2.0, 1.0, 1.2]), -5, 5)
            self._posture_at = t

    def _add_blink(self, t: int, double: bool = False) -> None:
        r = self._rng["blink"]
        dur = self.cfg.style.blink_duration_s * float(r.uniform(0.85, 1.15))
        self.blinks.append(Blink(t, dur, double))
        self._last_blink = t
        if not double and r.random() < 0.10:
            self._double_at = t + int(round((dur + r.uniform(0.02, 0.08)) * self.fps))
        self._due = self._draw_due()

    def _saccade(self, t: int, target: np.ndarray) -> None:
        self._gaze_from = self._gaze_at(t)
        amp = float(np.linalg.norm(target - self._gaze_from))
        self._saccade_at, self._saccade_len = t, max(1, int(math.ceil((0.021 + 0.0022 * amp) * self.fps)))
        self._gaze_target = target
        self._next_saccade = t + int(self._rng["gaze"].uniform(0.4, 1.5) * self.fps)

    def _gaze_at(self, t: int) -> np.ndarray:
        x = (t - self._saccade_at + 1) / self._saccade_len
        return self._gaze_from + (self._gaze_target - self._gaze_from) * float(_smooth(x))

    def _posture_now(self, t: int) -> np.ndarray:
        x = (t - self._posture_at) / (0.6 * self.fps)
        return self._posture_from + (self._posture - self._posture_from) * float(_smooth(x))

    # ------------------------------------------------------------------ the stream

    def _advance(self, P: Prosody, limit: int) -> Gestures:
        n = P.num_frames
        ev = {}
        for e in P.events:
            ev.setdefault((e.kind, e.frame), e)
        postures = []
        for t in range(self._decided, limit):
            horizon = min(n, t + self.L + 1)
            self._decide(t, P, _Visible(ev, horizon), horizon)
            self._gaze_track.append(self._gaze_at(t))
            postures.append(self._posture_now(t))
        start = self._decided
        self._decided = max(self._decided, limit)
        return self._render(start, self._decided, postures)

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

    def _render(self, a: int, b: int, postures: list) -> Gestures:
        fps, T = self.fps, b - a
        out = Gestures.empty(T, fps)
        if T <= 0:
            return out
        out.blinks = [bl for bl in self.blinks if a <= bl.frame < b]
        ts = np.arange(a, b)
        blink = np.zeros(T)
        for bl in self.blinks:
            if bl.frame <= b and bl.frame + 1.0 * fps >= a:
                blink = np.maximum(blink, blink_curve((ts - bl.frame + 0.5) / fps, bl.duration_s))
        gaze = np.array(self._gaze_track[a:b]).reshape(T, 2)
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
        for t0, amp in self._brow_onsets:
            if t0 <= b and t0 + fps >= a:
                brow = np.maximum(brow, amp * _bump((ts - t0) / fps, 0.12, 0.35))
        brow = np.minimum(brow, 1.0)
        out.arkit[:, _I["browInnerUp"]] = brow
        out.arkit[:, _I["browOuterUpLeft"]] = out.arkit[:, _I["browOuterUpRight"]] = 0.8 * brow
        frown = np.array(self._frown_track[a:b]) * (1 - brow)
        out.arkit[:, _I["browDownLeft"]] = out.arkit[:, _I["browDownRight"]] = frown
        # head: idle sway + nods + posture, scaled to the style's RMS (the gains are calibrated so the sum's
        # RMS on speech is about head_rms_deg; docs/gestures.md has the measurement)
        scale = self.cfg.style.head_rms_deg * self.cfg.head / 3.0
        tt = (ts + 0.5) / fps
        idle = np.zeros((T, 3))
        for k, (axis_amp) in enumerate((1.4, 1.0, 0.6)):
            for j, f in enumerate(self._idle_f):
                idle[:, k] += axis_amp * (0.6, 1.0, 0.4)[j] * np.sin(2 * np.pi * f * tt + self._idle_ph[k, j])
        nod = np.zeros(T)
        for t0, amp in self._nods:
            if t0 <= b and t0 + fps >= a:
                nod += amp * _bump((ts - t0) / fps, 0.15, 0.3)
        posture = np.array(postures).reshape(T, 3) if postures else np.zeros((T, 3))
        head = idle + posture
        head[:, 1] += nod
        out.head_pose[:] = head * scale
        return out


class _Visible:
    """The events decided by frame horizon - 1: what frame t may know with its lookahead."""

    def __init__(self, events: dict, horizon: int):
        self.events, self.horizon = events, horizon

    def get(self, key):
        e = self.events.get(key)
        return e if e is not None and e.known_at < self.horizon else None

    def __contains__(self, key) -> bool:
        return self.get(key) is not None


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
