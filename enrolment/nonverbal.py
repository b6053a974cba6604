"""A person's non-verbal style measured from their enrolment clips: blinks (eyelid gap), head motion (per-frame head
pose) and brow raises -> face.gestures.NonverbalStyle + per-field provenance (face/nonverbal.py stores both).

Per clip, `NonverbalTracks`: the eyelid opening (gap over eye width, both eyes averaged), the head rotation
[yaw, pitch, roll] in degrees about the clip's mean pose (face.gestures' convention), the brow height over the eye
corners (over the inter-ocular distance), and the speech (for the F0 accents brow_activity is a share of). A video
gives them from tracking.video's raw tracks (mediapipe's landmarks and the per-frame pose: the lifted mesh has lost
both); a mesh clip from its vertices (MediaPipe topology), its head pose from the rigid vertices unless the clip is
pose-normalised. The measures pool every clip of a job. Methods and the fixture results: docs/gestures.md, "The
person's own style". numpy only (scipy-free), so it runs anywhere enrolment does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from imitator.constants import FPS
from imitator.face import mediapipe_mesh as mm
from imitator.face.gestures import BLINK_CLOSE_S, BLINK_HOLD_S, NonverbalStyle, blink_curve

if TYPE_CHECKING:
    from .pipeline import EnrolmentClip

# The shortest clip (all of a job's clips together) each measure is taken from; below it the generic value stays.
# A blink rate over 10 s counts ~3 blinks at 20/min; shorter, one blink more or less moves the rate by > 30 %.
MIN_BLINK_RATE_S = 10.0
MIN_BLINKS_FOR_DURATION = 2
MIN_HEAD_RMS_S = 5.0
MIN_HEAD_FREQUENCY_S = 10.0  # one cycle of the band's lowest frequency (0.1 Hz)
HEAD_BAND_HZ = (0.1, 2.0)
MIN_BROW_S = 10.0
MIN_ACCENTS = 5
# Blink detection on the opening o(t) over its open level (the running median over OPEN_WINDOW_S): a blink starts
# when o falls under CLOSE_FRACTION of it and ends when o is back over REOPEN_FRACTION (hysteresis: tracker
# jitter near one threshold makes no double counts). Longer than MAX_BLINK_S is a deliberate eye closure.
OPEN_WINDOW_S = 3.0
CLOSE_FRACTION = 0.55
REOPEN_FRACTION = 0.8
MAX_BLINK_S = 1.0
# A mesh clip's head is taken as pose-normalised (its head pose removed) when its rigid vertices turn by less.
POSE_NORMALISED_DEG = 0.25
# A mesh clip whose eyelids move less than this (opening, max - min) never animates them (e.g. rig motion).
STILL_LIDS = 0.02
# Brow raises: brow height over its running median (OPEN_WINDOW_S) above BROW_RAISE_SD robust SDs (hysteresis to
# half of that), at least BROW_MIN_GAP_S apart.
BROW_RAISE_SD = 3.0
BROW_MIN_GAP_S = 0.4

_EYES = (
    (mm.RIGHT_EYELID_PAIR, (mm.RIGHT_EYE_UPPER[0], mm.RIGHT_EYE_UPPER[-1])),
    (mm.LEFT_EYELID_PAIR, (mm.LEFT_EYE_UPPER[0], mm.LEFT_EYE_UPPER[-1])),
)
_EYE_CORNERS = [mm.RIGHT_EYE_UPPER[0], mm.RIGHT_EYE_UPPER[-1], mm.LEFT_EYE_UPPER[0], mm.LEFT_EYE_UPPER[-1]]
_BROWS = mm.RIGHT_BROW_UPPER + mm.RIGHT_BROW_LOWER + mm.LEFT_BROW_UPPER + mm.LEFT_BROW_LOWER


@dataclass
class NonverbalTracks:
    """One clip's per-frame non-verbal signals (fps frames). `head_deg` None: the clip cannot show the head pose
    (`head_reason` says why); `opening` None: no eyelids (`lid_reason`)."""

    fps: int
    num_frames: int
    opening: np.ndarray | None  # (T,) eyelid gap / eye width, both eyes' mean
    brow: np.ndarray | None  # (T,) brow height over the eye corners / inter-ocular distance
    head_deg: np.ndarray | None  # (T,3) [yaw, pitch, roll] degrees about the clip's mean pose
    audio: np.ndarray | None = None  # 16 kHz, for the F0 accents
    lid_reason: str = ""
    head_reason: str = ""
    source: str = ""

    @property
    def seconds(self) -> float:
        return self.num_frames / self.fps


# ----------------------------------------------------------------------------- geometry
def eye_opening(vertices: np.ndarray) -> np.ndarray:
    """(T,468,3) -> (T,) eyelid gap over the eye's corner-to-corner width, the two eyes' mean (scale-free)."""
    v = np.asarray(vertices, np.float64)
    out = []
    for (up, lo), (c0, c1) in _EYES:
        gap = np.linalg.norm(v[:, up] - v[:, lo], axis=-1)
        out.append(gap / np.linalg.norm(v[:, c0] - v[:, c1], axis=-1))
    return np.mean(out, axis=0)


def brow_height(vertices: np.ndarray) -> np.ndarray:
    """(T,468,3) pose-free -> (T,) mean brow height (y) over the eye corners', over the inter-ocular distance."""
    v = np.asarray(vertices, np.float64)
    corners = v[:, _EYE_CORNERS]
    iod = np.linalg.norm(corners[:, :2].mean(1) - corners[:, 2:].mean(1), axis=-1)
    return (v[:, _BROWS, 1].mean(1) - corners[:, :, 1].mean(1)) / iod


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """(T,3,3) rotations -> (T,3) degrees [yaw, pitch, roll] with R = Ry(yaw) Rx(pitch) Rz(roll) (the inverse of
    face.gestures.head_rotations)."""
    R = np.asarray(R, np.float64)
    pitch = np.arcsin(np.clip(-R[:, 1, 2], -1.0, 1.0))
    yaw = np.arctan2(R[:, 0, 2], R[:, 2, 2])
    roll = np.arctan2(R[:, 1, 0], R[:, 1, 1])
    return np.degrees(np.stack([yaw, pitch, roll], -1))


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.einsum("...i,ij->...ij", np.stack([np.ones_like(d), np.ones_like(d), d], -1), np.eye(3)) @ Vt


def head_angles_about_mean(rotations: np.ndarray) -> np.ndarray:
    """(T,3,3) head rotations (head -> camera) -> (T,3) degrees of each frame's rotation from the clip's mean pose,
    in the head's own axes (Rmean^T R_t), so a camera or photo at an angle does not mix the axes."""
    R = _nearest_rotation(np.asarray(rotations, np.float64))
    mean = _nearest_rotation(R.mean(0))
    return rotation_angles(np.einsum("ji,tjk->tik", mean, R))


# ----------------------------------------------------------------------------- tracks from clips
def tracks_from_video(raw: dict, audio: np.ndarray | None, fps: int = FPS) -> NonverbalTracks:
    """tracking.video.TrackedClip.raw (mediapipe's pose-removed landmarks and the per-frame poses) -> tracks."""
    lm = np.asarray(raw["landmarks"], np.float64)
    # pose_matrix takes image points onto the template: its rotation's transpose turns the head into the image
    head = np.transpose(np.asarray(raw["head_poses"], np.float64)[:, :, :3], (0, 2, 1))
    return NonverbalTracks(
        fps,
        len(lm),
        eye_opening(lm),
        brow_height(lm),
        head_angles_about_mean(head),
        audio,
        source="video: eyelids and brows from mediapipe's landmarks, head from "
        + str(raw.get("head_pose_method", "its pose")),
    )


def tracks_from_mesh(vertices: np.ndarray, audio: np.ndarray | None, fps: int = FPS) -> NonverbalTracks:
    """A mesh clip (T,V,3): eyelids and brows where it is in the MediaPipe topology; head pose from its rigid
    vertices, unless they do not turn (the clip is pose-normalised)."""
    v = np.asarray(vertices, np.float64)
    T = len(v)
    if v.ndim != 3 or v.shape[1] != mm.NUM_VERTICES:
        why = f"the mesh has {v.shape[1] if v.ndim == 3 else '?'} vertices, not the MediaPipe topology's eyelids"
        return NonverbalTracks(fps, T, None, None, None, audio, lid_reason=why, head_reason=why, source="mesh clip")
    from imitator.tracking.video import umeyama

    rigid = np.asarray(mm.RIGID_VERTICES)
    ref = v[:, rigid].mean(0)
    rot = np.stack([umeyama(ref, f[rigid])[1] for f in v])  # reference head -> frame
    angles = head_angles_about_mean(rot)
    rms = head_rms(angles)
    head: np.ndarray | None = angles
    head_reason = ""
    if rms < POSE_NORMALISED_DEG:
        head, head_reason = None, f"the clip is pose-normalised (its rigid vertices turn by {rms:.2f} deg RMS)"
    # eyelids and brows in the head's frame: the pose taken out by the same fits
    norm = np.einsum("tvj,tjk->tvk", v - v[:, rigid].mean(1, keepdims=True), rot)
    lids = eye_opening(norm)
    opening: np.ndarray | None = lids
    brow: np.ndarray | None = brow_height(norm)
    lid_reason = ""
    if float(lids.max() - lids.min()) < STILL_LIDS:
        opening, brow = None, None
        lid_reason = "the clip's eyelids do not move (its motion does not animate them)"
    return NonverbalTracks(fps, T, opening, brow, head, audio, lid_reason, head_reason, source="mesh clip")


# ----------------------------------------------------------------------------- detectors
def _running_median(x: np.ndarray, window: int) -> np.ndarray:
    window = max(1, min(int(window) | 1, (len(x) // 2) * 2 - 1 if len(x) > 1 else 1))
    h = window // 2
    padded = np.pad(x, h, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, window), axis=-1)


def _crossing(x: np.ndarray, i: int, level: float) -> float:
    """Sub-frame time where x crosses `level` between frames i and i+1."""
    a, b = x[i], x[i + 1]
    return i + (0.0 if a == b else float(np.clip((level - a) / (b - a), 0.0, 1.0)))


@dataclass(frozen=True)
class DetectedBlink:
    start: int  # first frame under CLOSE_FRACTION
    end: int  # first frame back over REOPEN_FRACTION
    depth: float  # peak closure, 1 - opening / open level
    half_width_s: float  # width at half the peak closure


def detect_blinks(opening: np.ndarray, fps: int = FPS) -> list[DetectedBlink]:
    """Blinks in an eyelid-opening curve: falls under CLOSE_FRACTION of the running open level, back over
    REOPEN_FRACTION of it (hysteresis), at most MAX_BLINK_S long."""
    o = np.asarray(opening, np.float64)
    if len(o) < 3:
        return []
    level = _running_median(o, int(round(OPEN_WINDOW_S * fps)))
    closure = 1.0 - o / np.maximum(level, 1e-9)
    out, k, T = [], 0, len(o)
    while k < T:
        if not closure[k] >= 1.0 - CLOSE_FRACTION:  # NaN (a frame without a measure) is no blink either
            k += 1
            continue
        start = k
        while k < T and closure[k] > 1.0 - REOPEN_FRACTION:
            k += 1
        end = k = max(k, start + 1)
        if end >= T:  # still closed at the end: not a whole blink
            break
        lo = start
        while lo > 0 and closure[lo - 1] > 1.0 - REOPEN_FRACTION:
            lo -= 1
        if lo == 0 or (end - lo) / fps > MAX_BLINK_S:
            continue
        seg = closure[lo - 1 : end + 1]
        peak = float(seg.max())
        half = peak / 2
        above = np.flatnonzero(seg >= half)
        t0 = _crossing(seg, above[0] - 1, half) if above[0] > 0 else 0.0
        t1 = _crossing(seg, above[-1], half) if above[-1] + 1 < len(seg) else float(len(seg) - 1)
        out.append(DetectedBlink(lo, end, peak, (t1 - t0) / fps))
    return out


SHORTEST_BLINK_S = 2.5 * BLINK_CLOSE_S + BLINK_HOLD_S  # blink_curve's open phase is at least 1.5 closes


def _model_half_width(duration_s: float, fps: float = 1000.0) -> float:
    t = np.arange(0.0, duration_s + 0.2, 1.0 / fps)
    return float(np.count_nonzero(blink_curve(t, duration_s) >= 0.5)) / fps


def blink_duration_from_half_width(half_width_s: float) -> float:
    """The duration of face.gestures.blink_curve's blink whose width at half closure is `half_width_s`: the
    generator's blink shape, so the profile's duration means what the animation's does. The shape's open phase
    lasts at least 1.5 closes, so its blinks are never shorter than SHORTEST_BLINK_S: a narrower one reads as that."""
    lo, hi = SHORTEST_BLINK_S, 0.8
    if half_width_s <= _model_half_width(lo):
        return lo
    for _ in range(30):  # the half width grows with the duration: bisection
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _model_half_width(mid) < half_width_s else (lo, mid)
    return 0.5 * (lo + hi)


def head_rms(head_deg: np.ndarray) -> float:
    """Angular RMS (deg) about the mean: sqrt of the summed variances of yaw, pitch and roll."""
    h = np.asarray(head_deg, np.float64)
    return float(np.sqrt(np.sum(np.var(h, axis=0))))


def head_main_frequency(
    head_deg: np.ndarray, fps: int = FPS, band: tuple[float, float] = HEAD_BAND_HZ
) -> tuple[float, float]:
    """(frequency Hz, share of the band's power in its peak bin +- 1) of the linearly detrended angles' summed
    power spectrum (Hann window, zero-padded to 0.01 Hz)."""
    h = np.asarray(head_deg, np.float64)
    T = len(h)
    t = np.arange(T)
    A = np.c_[t, np.ones(T)]
    resid = h - A @ np.linalg.lstsq(A, h, rcond=None)[0]
    n = max(T, int(fps / 0.01))
    spec = np.abs(np.fft.rfft(resid * np.hanning(T)[:, None], n=n, axis=0)) ** 2
    power = spec.sum(1)
    f = np.fft.rfftfreq(n, 1.0 / fps)
    sel = (f >= band[0]) & (f <= band[1])
    k = int(np.argmax(np.where(sel, power, -1.0)))
    total = float(power[sel].sum())
    bin_w = max(1, int(round(n / T)))  # the window's main lobe, in padded bins
    share = float(power[max(0, k - bin_w) : k + bin_w + 1].sum()) / total if total > 0 else 0.0
    return float(f[k]), share


def detect_brow_raises(brow: np.ndarray, fps: int = FPS) -> list[int]:
    """Frames where a brow raise peaks: the brow over its running median by > BROW_RAISE_SD robust SDs."""
    b = np.asarray(brow, np.float64)
    if len(b) < 3:
        return []
    d = b - _running_median(b, int(round(OPEN_WINDOW_S * fps)))
    sd = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    if sd <= 0:
        return []
    hi, lo = BROW_RAISE_SD * sd, 0.5 * BROW_RAISE_SD * sd
    peaks: list[int] = []
    k, T = 0, len(d)
    while k < T:
        if d[k] < hi:
            k += 1
            continue
        s = k
        while k < T and d[k] > lo:
            k += 1
        p = s + int(np.argmax(d[s:k]))
        if not peaks or p - peaks[-1] >= BROW_MIN_GAP_S * fps:
            peaks.append(p)
    return peaks


# ----------------------------------------------------------------------------- the style
def _generic(reason: str) -> dict:
    return {"source": "generic", "reason": reason}


def _finite(c: NonverbalTracks) -> NonverbalTracks:
    """The tracks without a non-finite signal (degenerate geometry), each then with its reason."""
    if c.opening is not None and not np.isfinite(c.opening).all():
        c = replace(c, opening=None, lid_reason="the eyelid tracks are not finite (degenerate eye geometry)")
    if c.head_deg is not None and not np.isfinite(c.head_deg).all():
        c = replace(c, head_deg=None, head_reason="the head pose is not finite (degenerate rigid vertices)")
    return c


def measure_style(clips: list[NonverbalTracks], base: NonverbalStyle | None = None) -> tuple[NonverbalStyle, dict]:
    """Pool a job's clips -> (NonverbalStyle, provenance per field). Each measure a clip set cannot show keeps
    `base`'s (generic) value with the reason."""
    base = base or NonverbalStyle()
    values, prov = {}, {}
    clips = [_finite(c) for c in clips]
    lid = [c for c in clips if c.opening is not None]
    lid_s = sum(c.seconds for c in lid)
    blinks = [b for c in lid if c.opening is not None for b in detect_blinks(c.opening, c.fps)]
    why_lids = "; ".join(sorted({c.lid_reason for c in clips if c.opening is None})) or "no clip"
    if not lid:
        prov["blink_rate_per_min"] = _generic(f"no clip shows the eyelids: {why_lids}")
    elif lid_s < MIN_BLINK_RATE_S:
        prov["blink_rate_per_min"] = _generic(
            f"the clips show the eyelids for {lid_s:.1f} s; a blink rate needs {MIN_BLINK_RATE_S:g} s"
        )
    else:
        # no blink at all is a measurement too: under one blink in the clip, taken as half of one
        count = len(blinks) if blinks else 0.5
        values["blink_rate_per_min"] = min(60.0, 60.0 * count / lid_s)
        prov["blink_rate_per_min"] = {
            "source": "measured",
            "method": "eyelid gap under 0.55 of its running open level, back over 0.8 (hysteresis)",
            "blinks": len(blinks),
            "seconds": round(lid_s, 2),
        }
    if len(blinks) >= MIN_BLINKS_FOR_DURATION:
        hw = float(np.median([b.half_width_s for b in blinks]))
        values["blink_duration_s"] = float(np.clip(blink_duration_from_half_width(hw), 0.15, 0.8))
        prov["blink_duration_s"] = {
            "source": "measured",
            "method": "median width at half closure, as the full duration of face.gestures' blink shape",
            "blinks": len(blinks),
            "median_half_width_s": round(hw, 4),
            "median_depth": round(float(np.median([b.depth for b in blinks])), 3),
        }
    else:
        prov["blink_duration_s"] = _generic(
            f"{len(blinks)} blink(s) seen; a duration needs {MIN_BLINKS_FOR_DURATION}"
            + (f" ({prov['blink_rate_per_min']['reason']})" if "reason" in prov["blink_rate_per_min"] else "")
        )
    heads = [c for c in clips if c.head_deg is not None]
    head_s = sum(c.seconds for c in heads)
    why_head = "; ".join(sorted({c.head_reason for c in clips if c.head_deg is None})) or "no clip"
    if not heads:
        prov["head_rms_deg"] = _generic(why_head)
        prov["head_frequency_hz"] = _generic(why_head)
    else:
        # pooled about each clip's own mean (a clip is filmed apart from the others)
        var = sum(c.num_frames * head_rms(c.head_deg) ** 2 for c in heads if c.head_deg is not None) / sum(
            c.num_frames for c in heads
        )
        rms = math.sqrt(var)
        if head_s < MIN_HEAD_RMS_S:
            prov["head_rms_deg"] = _generic(f"{head_s:.1f} s of head pose; the RMS needs {MIN_HEAD_RMS_S:g} s")
        else:
            values["head_rms_deg"] = min(15.0, rms)
            prov["head_rms_deg"] = {
                "source": "measured",
                "method": "sqrt of the summed yaw/pitch/roll variances about each clip's mean pose",
                "seconds": round(head_s, 2),
                "sd_deg": [
                    round(float(x), 3)
                    for x in np.sqrt(np.mean([np.var(c.head_deg, 0) for c in heads if c.head_deg is not None], 0))
                ],
            }
        longest = max(heads, key=lambda c: c.num_frames)
        if longest.seconds < MIN_HEAD_FREQUENCY_S:
            prov["head_frequency_hz"] = _generic(
                f"the longest clip with head pose is {longest.seconds:.1f} s; "
                f"a frequency needs {MIN_HEAD_FREQUENCY_S:g} s"
            )
        else:
            assert longest.head_deg is not None  # heads are the clips with a head pose
            f, share = head_main_frequency(longest.head_deg, longest.fps)
            values["head_frequency_hz"] = float(np.clip(f, 0.05, 3.0))
            prov["head_frequency_hz"] = {
                "source": "measured",
                "method": "peak of the detrended angles' power spectrum in 0.1-2 Hz (the longest clip)",
                "seconds": round(longest.seconds, 2),
                "peak_share": round(share, 3),
            }
    prov["brow_activity"], brow = _brow_activity(clips)
    if brow is not None:
        values["brow_activity"] = brow
    for name, value in list(values.items()):  # degenerate tracks (e.g. coincident eye corners) measure nothing
        if not math.isfinite(value):
            del values[name]
            prov[name] = _generic(f"the measurement was not finite ({value}): degenerate tracks")
    return replace(base, **values), prov


def clip_tracks(clip: EnrolmentClip) -> NonverbalTracks:
    """An enrolment.pipeline.EnrolmentClip's tracks: a video's (measured when it was tracked), else its mesh's."""
    tracks = getattr(clip, "nonverbal", None)
    if tracks is not None:
        return tracks
    return tracks_from_mesh(clip.vertices, clip.audio)


def save_profile_style(profile_dir: Path, clips: list[EnrolmentClip]) -> dict:
    """Measure a job's clips (EnrolmentClip) and write profile_dir/nonverbal.json; returns the written document
    (what the job reports as `nonverbal`)."""
    from imitator.face.nonverbal import save_style, style_document

    tracks = [clip_tracks(c) for c in clips]
    style, prov = measure_style(tracks)
    for name in prov:
        if prov[name]["source"] == "measured":
            prov[name]["clips"] = sorted({t.source for t in tracks})
    save_style(profile_dir, style, prov)
    return style_document(style, prov)


def _brow_activity(clips: list[NonverbalTracks]) -> tuple[dict, float | None]:
    """Brow raises per F0 accent of the clips' speech (face.prosody's accents): NonverbalStyle.brow_activity is the
    share of accents that get a raise."""
    usable = [c for c in clips if c.brow is not None and c.audio is not None and c.audio.size]
    secs = sum(c.seconds for c in usable)
    if not usable:
        why = "; ".join(sorted({c.lid_reason for c in clips if c.brow is None})) or "no clip has speech"
        return _generic(f"no clip shows the brows with speech: {why}"), None
    if secs < MIN_BROW_S:
        return _generic(f"the clips are {secs:.1f} s; brow activity needs {MIN_BROW_S:g} s"), None
    from imitator.face.prosody import analyse

    raises = accents = 0
    for c in usable:
        assert c.brow is not None and c.audio is not None  # usable: both present
        raises += len(detect_brow_raises(c.brow, c.fps))
        p = analyse(c.audio, c.fps, c.num_frames)
        accents += len(p.frames("accent"))
    if accents < MIN_ACCENTS:
        return _generic(f"the speech has {accents} F0 accent(s); brow activity needs {MIN_ACCENTS}"), None
    share = min(1.0, raises / accents)
    return {
        "source": "measured",
        "method": "brow raises (brow over the eye corners, > 3 robust SDs over its running median) per F0 accent",
        "raises": raises,
        "accents": accents,
        "raises_per_min": round(60.0 * raises / secs, 2),
        "seconds": round(secs, 2),
    }, share
