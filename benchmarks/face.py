"""The living face's figures (issue 31): `python -m benchmarks face` -> benchmarks/results/face.{json,md}.

On the real-speech dev set (tune / confirm / whole) and on synthetic speech (festival voices, phones by forced
alignment of the text):
- blinks per minute, and the share of blinks starting within 200 ms of a pause (>= 150 ms of aligned silence)
  or a phrase boundary (a pause's edges, the utterance's first and last phone);
- the share of brow raises and of head nods peaking within 150 ms of a stressed vowel or an F0 peak. Both
  references are independent of the gesture layer's own events: stressed vowels are the aligned vowels whose
  syllable carries primary stress in festival's CMU dictionary (clips whose vowel count differs from the
  dictionary's are left out of that reference), F0 peaks are local maxima (+-133 ms) of the YIN contour (face/
  prosody.py's F0 track, not its accent detector) rising >= 1 semitone over both sides' minima within 300 ms.
  Raises and nods are read from the output tracks (browInnerUp; the head pitch minus its 1 s moving average);
- head rotation RMS, gaze saccade rate and amplitude, beside the human ranges;
- lips unchanged with gestures on: closure recall / open-vowel rate (benchmarks.real_speech.score) of the mesh and
  of the ARKit output on its own rig, gestures off / on / on + each emotion at intensity 1, and the ARKit
  output's max(mouthClose, mouthPress) at each m/b/p; synthetic: lip-contour vertex distance gestures on vs off;
- cost: the layers' added ms per 10 s of audio against a same-run speech-only animation, repeated, and the
  stream layer's (runtime/stream_layers.py) added ms per second of audio against the stream's own compute.
"""

from __future__ import annotations

import json
import os
import platform
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

FPS = 30
SR = 16000
VOWELS = {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"}
CMUDICT = Path("/usr/share/festival/dicts/cmu/cmudict-0.4.out")
HUMAN = {
    "blinks_per_min": "17 at rest, 26 in conversation (Bentivoglio et al. 1997)",
    "head_rms_deg": "a few degrees in conversation: head rotations of about 2-5 deg RMS while speaking "
    "(Hadar et al. 1983; Munhall et al. 2004; Yehia et al. 2002)",
    "saccades_per_s": "2-3 per second in free viewing; fewer, longer fixations on a listener's face "
    "(Henderson 2003; Rayner 1998)",
    "saccade_amplitude_deg": "most conversational saccades under 15 deg, many under 5 deg (Bahill et al. 1975)",
    "pause_blink_share": "blinks cluster at pauses and word onsets (Nakano & Kitazawa 2010; Cummins 2012)",
}


# ----------------------------------------------------------------------------- references from the alignment


def pauses_of(phones, min_s: float = 0.150) -> list[tuple[float, float]]:
    """Runs of aligned silence of >= min_s."""
    from benchmarks.real_speech import SILENCE

    out, cur = [], None
    for p, a, b in phones:
        if str(p).upper() in SILENCE:
            cur = (cur[0], b) if cur is not None and abs(cur[1] - a) < 1e-6 else (a, b)
            if out and cur[0] == out[-1][0]:
                out[-1] = cur
            else:
                out.append(cur)
        else:
            cur = None
    return [(a, b) for a, b in out if b - a >= min_s - 1e-9]


def boundaries_of(phones) -> list[float]:
    from benchmarks.real_speech import SILENCE

    speech = [(a, b) for p, a, b in phones if str(p).upper() not in SILENCE]
    edges = [t for a, b in pauses_of(phones) for t in (a, b)]
    return sorted(edges + ([speech[0][0], speech[-1][1]] if speech else []))


def _load_stress(words: set[str]) -> dict[str, list[int]]:
    """word -> the stress of each syllable (festival's CMU dictionary); {} where the dictionary is missing."""
    if not CMUDICT.exists():
        return {}
    out: dict[str, list[int]] = {}
    pat = re.compile(r"\(\(([a-z0-9 ]+)\) ([012])\)")
    with CMUDICT.open(encoding="latin-1") as f:
        for line in f:
            if not line.startswith('("'):
                continue
            w = line[2 : line.index('"', 2)]
            if w in words and w not in out:
                out[w] = [int(s) for _, s in pat.findall(line)]
    return out


def stressed_vowels(phones, text: str, stress: dict[str, list[int]]) -> list[tuple[float, float]] | None:
    """The aligned vowels with primary stress, None where the dictionary's syllables do not match the vowels."""
    words = re.findall(r"[a-z']+", text.lower())
    seq: list[int] = []
    for w in words:
        if w not in stress:
            return None
        seq += stress[w]
    vowels = [(a, b) for p, a, b in phones if str(p).upper().rstrip("012") in VOWELS]
    if len(vowels) != len(seq):
        return None
    return [v for v, s in zip(vowels, seq, strict=True) if s == 1]


def f0_peaks(f0_hz: np.ndarray) -> np.ndarray:
    """Frames of F0 peaks: local maxima (+-4 frames) of the semitone contour (median of 5) rising >= 1 st over the
    minimum within 9 frames on each side (voiced frames only)."""
    from scipy.ndimage import median_filter

    st = 12 * np.log2(np.where(np.isfinite(f0_hz), f0_hz, np.nan) / 100.0)
    fill = np.where(np.isfinite(st), st, -99.0)
    sm = np.where(np.isfinite(st), median_filter(fill, 5, mode="nearest"), np.nan)
    out = []
    for t in range(len(sm)):
        if not np.isfinite(sm[t]) or sm[t] < -90:
            continue
        w = sm[max(0, t - 4) : t + 5]
        if sm[t] < np.nanmax(w):
            continue
        left, right = sm[max(0, t - 9) : t + 1], sm[t : t + 10]
        if np.isfinite(left).sum() < 3 or np.isfinite(right).sum() < 3:
            continue
        if sm[t] - np.nanmin(left) >= 1.0 and sm[t] - np.nanmin(right) >= 1.0:
            if not out or t - out[-1] > 4:
                out.append(t)
    return np.asarray(out, np.int64)


# ----------------------------------------------------------------------------- events read from the outputs


def blink_starts(eye_blink: np.ndarray) -> np.ndarray:
    """Frames where a blink starts: each run of the lid weight over 0.5 (a blink closes it to 1; the lid following
    the gaze down adds at most 0.35), one frame before the run (the close's first half)."""
    on = eye_blink > 0.5
    starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
    return np.maximum(starts - 1, 0)


def brow_raises(brow: np.ndarray) -> np.ndarray:
    """Peak frames of the raises: the maximum of each run of browInnerUp over 0.1."""
    on = brow > 0.1
    starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
    ends = np.flatnonzero(on & ~np.r_[on[1:], False]) + 1
    return np.asarray([a + int(np.argmax(brow[a:b])) for a, b in zip(starts, ends, strict=True)], np.int64)


def head_nods(pitch_deg: np.ndarray, min_deg: float = 0.3) -> np.ndarray:
    """Peak frames of nods (nose down): local maxima (+-5 frames) of the pitch minus its 1 s moving average that
    stand >= min_deg over it."""
    k = FPS
    pad = np.pad(pitch_deg, (k // 2, k // 2), mode="edge")
    hp = pitch_deg - np.convolve(pad, np.ones(k + 1) / (k + 1), mode="valid")[: len(pitch_deg)]
    out = []
    for t in range(len(hp)):
        if hp[t] >= min_deg and hp[t] == hp[max(0, t - 5) : t + 6].max():
            out.append(t)
    return np.asarray(out, np.int64)


def saccades(gaze: np.ndarray) -> list[float]:
    """Amplitudes (deg) of the left eye's saccades: runs of frames whose gaze moves (fixations hold still)."""
    g = np.asarray(gaze[:, :2], np.float64)
    moving = np.r_[False, np.linalg.norm(np.diff(g, axis=0), axis=1) > 1e-3]
    starts = np.flatnonzero(moving & ~np.r_[False, moving[:-1]])
    ends = np.flatnonzero(moving & ~np.r_[moving[1:], False])
    return [float(np.linalg.norm(g[b] - g[a - 1])) for a, b in zip(starts, ends, strict=True)]


def near_intervals(times_s, intervals, tol_s: float) -> np.ndarray:
    times = np.asarray(times_s, np.float64)
    if not len(intervals) or not len(times):
        return np.zeros(len(times), bool)
    iv = np.asarray(intervals, np.float64)
    return ((times[:, None] >= iv[None, :, 0] - tol_s) & (times[:, None] <= iv[None, :, 1] + tol_s)).any(1)


# ----------------------------------------------------------------------------- per clip


def behaviour(clip, layer: np.ndarray, head_pose: np.ndarray, gaze: np.ndarray, f0: np.ndarray, stress) -> dict:
    """The counts one clip contributes (pooled over clips by `pool`)."""
    from imitator.face.arkit import ARKIT_NAMES

    T = layer.shape[0]
    blinks = blink_starts(layer[:, ARKIT_NAMES.index("eyeBlinkLeft")])
    t_blink = (blinks + 0.5) / FPS
    pauses = pauses_of(clip.phones)
    bounds = [(b, b) for b in boundaries_of(clip.phones)]
    at_pause = near_intervals(t_blink, pauses + bounds, 0.200)
    sv = stressed_vowels(clip.phones, clip.meta.get("text", ""), stress)
    peaks = (f0_peaks(f0) + 0.5) / FPS
    refs_f0 = [(p, p) for p in peaks]
    out = {"seconds": T / FPS, "blinks": len(blinks), "blinks_at_pause": int(at_pause.sum())}
    for kind, frames in (
        ("brow", brow_raises(layer[:, ARKIT_NAMES.index("browInnerUp")])),
        ("nod", head_nods(head_pose[:, 1])),
    ):
        t = (frames + 0.5) / FPS
        out[f"{kind}s"] = len(t)
        out[f"{kind}s_near_f0_peak"] = int(near_intervals(t, refs_f0, 0.150).sum())
        out[f"{kind}s_near_either"] = int(near_intervals(t, refs_f0 + (sv or []), 0.150).sum())
        if sv is not None:
            out[f"{kind}s_in_stress_clips"] = len(t)
            out[f"{kind}s_near_stressed_vowel"] = int(near_intervals(t, sv, 0.150).sum())
    out["stress_reference"] = sv is not None
    hp = np.asarray(head_pose, np.float64)
    out["head_sq"] = float(((hp - hp.mean(0)) ** 2).sum())
    out["head_axis_sq"] = ((hp - hp.mean(0)) ** 2).sum(0).tolist()
    out["frames"] = T
    out["saccade_amplitudes"] = saccades(gaze)
    return out


def pool(items: list[dict]) -> dict:
    if not items:
        return {}
    s = lambda k: sum(i.get(k, 0) for i in items)  # noqa: E731
    minutes = s("seconds") / 60
    amps = [a for i in items for a in i["saccade_amplitudes"]]
    frames = s("frames")
    axis = np.sum([i["head_axis_sq"] for i in items], axis=0) / frames
    out = {
        "clips": len(items),
        "seconds": round(s("seconds"), 1),
        "blinks": s("blinks"),
        "blinks_per_min": round(s("blinks") / minutes, 1),
        "blink_at_pause_share": round(s("blinks_at_pause") / max(1, s("blinks")), 3),
        "head_rms_deg": round(float(np.sqrt(s("head_sq") / frames)), 2),
        "head_sd_deg": [round(float(np.sqrt(x)), 2) for x in axis],
        "saccades_per_s": round(len(amps) / s("seconds"), 2),
        "saccade_amplitude_deg_median": round(float(np.median(amps)), 2) if amps else None,
        "saccade_amplitude_deg_p90": round(float(np.percentile(amps, 90)), 2) if amps else None,
        "stress_reference_clips": sum(1 for i in items if i["stress_reference"]),
    }
    for kind in ("brow", "nod"):
        n = s(f"{kind}s")
        out[f"{kind}s"] = n
        out[f"{kind}_near_f0_peak_share"] = round(s(f"{kind}s_near_f0_peak") / max(1, n), 3)
        out[f"{kind}_near_either_share"] = round(s(f"{kind}s_near_either") / max(1, n), 3)
        m = s(f"{kind}s_in_stress_clips")
        out[f"{kind}_near_stressed_vowel_share"] = round(s(f"{kind}s_near_stressed_vowel") / m, 3) if m else None
    return out


# ----------------------------------------------------------------------------- the lips


def lip_scores(clip, anim, solver) -> tuple:
    """(mesh Scored, ARKit-rig Scored, [max(mouthClose, mouthPress) at each m/b/p])."""
    from benchmarks.real_speech import score
    from imitator.face.arkit import ARKIT_NAMES
    from imitator.face.lip_phones import BILABIALS
    from imitator.face.topology import lip_distance
    from imitator.runtime.living import arkit_weights

    mesh = score(clip, lip_distance(anim.vertices, anim.inner_lip_pair) * 1000.0)
    w, B = arkit_weights(anim, solver)
    rig = np.asarray(anim.template)[None] + np.einsum("tk,kvc->tvc", w, B)
    arkit = score(clip, lip_distance(rig, anim.inner_lip_pair) * 1000.0)
    ci = ARKIT_NAMES.index("mouthClose")
    pi = [ARKIT_NAMES.index("mouthPressLeft"), ARKIT_NAMES.index("mouthPressRight")]
    press = []
    for p, a, b in clip.phones:
        if str(p).upper().rstrip("012") in BILABIALS:
            fr = slice(max(0, int(a * FPS)), min(w.shape[0], int(np.ceil(b * FPS)) + 1))
            press.append(float(np.max(np.maximum(w[fr, ci], w[fr, pi].max(1)))))
    return mesh, arkit, press


def conditions() -> dict:
    from imitator.face.emotion import EMOTIONS, parse_emotion
    from imitator.face.gestures import GestureConfig

    out: dict = {"speech only": None, "gestures on": (GestureConfig(), [])}
    for e in EMOTIONS[1:]:
        out[f"gestures + {e} 1.0"] = (GestureConfig(), parse_emotion({"emotion": e, "intensity": 1.0}))
    return out


# ----------------------------------------------------------------------------- cost


def cost(rt, audio: np.ndarray, repeats: int) -> dict:
    """Added ms per 10 s (the layers on an existing speech animation) beside the speech animation itself, each
    repeat timing both back to back (a same-run baseline on a noisy machine)."""
    from imitator.face.gestures import GestureConfig, gestures_from_prosody
    from imitator.face.prosody import analyse

    a = audio[: 10 * SR]
    scale = 10.0 / (len(a) / SR)
    cfg = GestureConfig()
    speech_ms, layer_ms, prosody_ms, gesture_ms = [], [], [], []
    rt.layers.apply(rt.animate(a), a, cfg)  # warm: the protected targets' cache
    for _ in range(repeats):
        t0 = time.perf_counter()
        anim = rt.animate(a)
        t1 = time.perf_counter()
        rt.layers.apply(anim, a, cfg)
        t2 = time.perf_counter()
        P = analyse(a, FPS, anim.num_frames)
        t3 = time.perf_counter()
        gestures_from_prosody(P, cfg)
        t4 = time.perf_counter()
        speech_ms.append((t1 - t0) * 1e3 * scale)
        layer_ms.append((t2 - t1) * 1e3 * scale)
        prosody_ms.append((t3 - t2) * 1e3 * scale)
        gesture_ms.append((t4 - t3) * 1e3 * scale)
    med = lambda x: round(float(np.median(x)), 2)  # noqa: E731
    return {
        "repeats": repeats,
        "speech_animation_ms_per_10s_median": med(speech_ms),
        "layers_added_ms_per_10s_median": med(layer_ms),
        "layers_added_ms_per_10s_min": round(float(np.min(layer_ms)), 2),
        "prosody_ms_per_10s_median": med(prosody_ms),
        "gesture_decisions_ms_per_10s_median": med(gesture_ms),
        "added_share_of_speech_animation": round(float(np.median(layer_ms) / np.median(speech_ms)), 4),
    }


def stream_cost(rt, audio: np.ndarray, repeats: int, chunk_s: float = 0.1) -> dict:
    """The stream layer's ms per second of audio (gestures on, ARKit and basis outputs, 300 ms lookahead, 100 ms
    blocks), beside the stream's own compute on the same audio and chunks."""
    from imitator.face.gestures import GestureConfig
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.inference import StreamOptions
    from imitator.runtime.stream_layers import StreamFace, StreamFaceConfig

    a = audio[: 10 * SR]
    seconds = len(a) / SR
    step = int(chunk_s * SR)
    solver = ArkitSolver()
    stream_ms, face_ms = [], []
    for _ in range(repeats):
        s = rt.open_stream(None, StreamOptions(lookahead_ms=300, block_frames=3))
        fit = solver.fit(s.template)
        face = StreamFace(
            StreamFaceConfig(GestureConfig()),
            s.fps,
            300,
            s.template,
            rt.animator.topology.inner_lip_pair,
            gesture_basis=solver.gesture_basis(s.template),
            protected=rt.layers.targets(s.template),
        )
        t_stream = t_face = 0.0
        for k in range(0, len(a) + 1, step):
            piece = a[k : k + step]
            last = k + step >= len(a)
            t0 = time.perf_counter()
            blocks = s.push(piece) + (s.finish() if last else [])
            w = [fit.solve(b.vertices - s.template[None]) for b in blocks]
            t1 = time.perf_counter()
            face.feed(piece)
            if last:
                face.end()
            face.release(blocks, w)
            t2 = time.perf_counter()
            t_stream += t1 - t0
            t_face += t2 - t1
            if last:
                break
        stream_ms.append(t_stream * 1e3 / seconds)
        face_ms.append(t_face * 1e3 / seconds)
    return {
        "repeats": repeats,
        "stream_ms_per_audio_s_median": round(float(np.median(stream_ms)), 2),
        "face_layer_added_ms_per_audio_s_median": round(float(np.median(face_ms)), 2),
        "face_layer_added_ms_per_audio_s_min": round(float(np.min(face_ms)), 2),
    }


# ----------------------------------------------------------------------------- the run


def run(
    model_dir: Path,
    speech_dir: Path,
    out_dir: Path,
    festival: int = 12,
    repeats: int = 7,
    parts: tuple[str, ...] = ("behaviour", "lips", "cost"),
    log: Callable[[str], None] = print,
) -> dict:
    from benchmarks.real_speech import festival_clips, load_speech_dir, load_split, summaries
    from imitator.face.mediapipe_mesh import lip_contour_vertices
    from imitator.face.prosody import analyse
    from imitator.runtime.blendshapes import ArkitSolver
    from imitator.runtime.inference import Runtime

    rt = Runtime.load(model_dir, threads=1)
    solver = ArkitSolver()
    dev = load_speech_dir(speech_dir)
    split = load_split(speech_dir)
    sets = {"real-speech dev": dev}
    if festival > 0 and ("behaviour" in parts or "lips" in parts):
        log(f"synthesising {festival} festival sentences")
        sets["synthetic (festival)"] = festival_clips(festival, log=log)
    words = {
        w for clips in sets.values() for c in clips for w in re.findall(r"[a-z']+", c.meta.get("text", "").lower())
    }
    stress = _load_stress(words)
    res: dict = {
        "machine": f"{platform.node()}: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
        f"average at the start {[round(x, 2) for x in os.getloadavg()]} (timings are noisy: see cost's repeats)",
        "seed": 0,
        "style": "generic (NonverbalStyle defaults)",
        "references": {
            "pause": "aligned silence >= 150 ms (and its edges as phrase boundaries, with the first and last phone)",
            "stressed_vowel": "aligned vowels with primary stress in festival's CMU dictionary "
            "(vowel counts must match)",
            "f0_peak": "YIN F0 local maxima (+-133 ms) rising >= 1 st over both sides within 300 ms",
        },
        "human": HUMAN,
    }
    conds = conditions()
    for set_name, clips in sets.items():
        log(f"{set_name}: {len(clips)} clips")
        per: list[dict] = []
        scored: dict = {k: ([], [], []) for k in conds}
        l2 = []
        for c in clips:
            speech = rt.animate(c.audio)
            on = rt.layers.apply(speech, c.audio, *conds["gestures on"])
            if "behaviour" in parts:
                f0 = analyse(c.audio, FPS, speech.num_frames).f0
                per.append(behaviour(c, on.layer, on.head_pose, on.gaze, f0, stress))
            if "lips" in parts:
                lips = lip_contour_vertices()
                d = np.linalg.norm(on.vertices[:, lips] - speech.vertices[:, lips], axis=-1) * 1e3
                l2.append((float(d.mean()), float(d.max()), d.size))
                if set_name == "real-speech dev":
                    for k, v in conds.items():
                        a = (
                            speech
                            if v is None
                            else (on if k == "gestures on" else rt.layers.apply(speech, c.audio, *v))
                        )
                        m, r, p = lip_scores(c, a, solver)
                        scored[k][0].append(m)
                        scored[k][1].append(r)
                        scored[k][2].extend(p)
        entry: dict = {}
        if per:
            names = [c.name for c in clips]
            entry["behaviour"] = {"whole": pool(per)}
            if set_name == "real-speech dev" and split:
                for h in ("tune", "confirm"):
                    entry["behaviour"][h] = pool([p for n, p in zip(names, per, strict=True) if split.get(n) == h])
        if l2:
            n = sum(x[2] for x in l2)
            entry["lip_contour_mm_on_vs_off"] = {
                "mean": float(f"{sum(x[0] * x[2] for x in l2) / n:.3g}"),
                "max": float(f"{max(x[1] for x in l2):.3g}"),
            }
        if scored["speech only"][0]:
            lips_out = {}
            for k in conds:
                m = summaries(clips, scored[k][0], split)
                r = summaries(clips, scored[k][1], split)
                lips_out[k] = {
                    h: {
                        "closure_recall": round(m[h]["closure_recall"], 3),
                        "open_vowel_rate": round(m[h]["open_vowel_rate"], 3),
                        "arkit_closure_recall": round(r[h]["closure_recall"], 3),
                        "arkit_open_vowel_rate": round(r[h]["open_vowel_rate"], 3),
                    }
                    for h in m
                }
                press = scored[k][2]
                lips_out[k]["arkit_close_or_press_at_mbp"] = {
                    "median": round(float(np.median(press)), 3),
                    "p10": round(float(np.percentile(press, 10)), 3),
                    "n": len(press),
                }
            entry["lips"] = lips_out
        res[set_name] = entry
    if "cost" in parts:
        audio = np.concatenate([c.audio for c in dev])
        log(f"cost: {repeats} repeats")
        res["cost"] = cost(rt, audio, repeats)
        res["stream_cost"] = stream_cost(rt, audio, max(3, repeats // 2))
    res["checks"] = checks(res)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "face.json").write_text(json.dumps(res, indent=1))
    (out_dir / "face.md").write_text(markdown(res))
    return res


def checks(res: dict) -> dict:
    """The issue's targets, each True / False (None where not measured)."""
    out: dict = {}
    for set_name in ("real-speech dev", "synthetic (festival)"):
        b = res.get(set_name, {}).get("behaviour", {}).get("whole")
        if b:
            out[f"{set_name}: blinks at pauses >= 60 %"] = b["blink_at_pause_share"] >= 0.60
            out[f"{set_name}: brow raises near an accent/stress >= 50 %"] = b["brow_near_either_share"] >= 0.50
            out[f"{set_name}: nods near an accent/stress >= 50 %"] = b["nod_near_either_share"] >= 0.50
        lc = res.get(set_name, {}).get("lip_contour_mm_on_vs_off")
        if lc and set_name.startswith("synthetic"):
            out["synthetic: lip contour within 0.01 mm"] = lc["max"] <= 0.01
    lips = res.get("real-speech dev", {}).get("lips")
    if lips:
        base = lips["speech only"]
        for k, v in lips.items():
            if k == "speech only":
                continue
            for h in v:
                if h in base and isinstance(v[h], dict) and "closure_recall" in v[h]:
                    if k == "gestures on":
                        ok = all(abs(v[h][m] - base[h][m]) <= 0.01 for m in ("closure_recall", "open_vowel_rate"))
                    else:
                        neutral = lips["gestures on"][h]["closure_recall"]
                        ok = v[h]["closure_recall"] >= neutral - 0.02 and v[h]["open_vowel_rate"] >= 0.9
                    out[f"dev {h}: {k} keeps the lips"] = ok
            out[f"{k}: ARKit mouthClose/Press at m/b/p p10 > 0.2"] = v["arkit_close_or_press_at_mbp"]["p10"] > 0.2
    if "cost" in res:
        out["cost: <= 10 ms per 10 s (median)"] = res["cost"]["layers_added_ms_per_10s_median"] <= 10.0
    return out


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def markdown(r: dict) -> str:
    lines = [
        "# The living face (issue 31): `python -m benchmarks face`",
        "",
        f"Machine: {r['machine']}. Seed {r['seed']}, {r['style']}. References: "
        + "; ".join(f"{k}: {v}" for k, v in r["references"].items())
        + ".",
        "",
        "## Behaviour, read from the output tracks",
        "",
        "| measure | dev tune | dev confirm | dev whole | synthetic (festival) | human range |",
        "|---|---|---|---|---|---|",
    ]
    dev = r.get("real-speech dev", {}).get("behaviour", {})
    syn = r.get("synthetic (festival)", {}).get("behaviour", {}).get("whole", {})
    cols = [dev.get("tune", {}), dev.get("confirm", {}), dev.get("whole", {}), syn]
    rows = [
        ("clips / seconds", lambda b: f"{b.get('clips')} / {b.get('seconds')}", ""),
        ("blinks per minute", lambda b: f"{b.get('blinks_per_min')} ({b.get('blinks')})", HUMAN["blinks_per_min"]),
        (
            "blinks starting within 200 ms of a pause / boundary",
            lambda b: _pct(b.get("blink_at_pause_share")),
            "target >= 60 %",
        ),
        (
            "brow raises within 150 ms of a stressed vowel or F0 peak",
            lambda b: f"{_pct(b.get('brow_near_either_share'))} of {b.get('brows')}",
            "target >= 50 %",
        ),
        ("  of a stressed vowel (dictionary)", lambda b: _pct(b.get("brow_near_stressed_vowel_share")), ""),
        ("  of an F0 peak", lambda b: _pct(b.get("brow_near_f0_peak_share")), ""),
        (
            "head nods within 150 ms of a stressed vowel or F0 peak",
            lambda b: f"{_pct(b.get('nod_near_either_share'))} of {b.get('nods')}",
            "target >= 50 %",
        ),
        ("  of a stressed vowel (dictionary)", lambda b: _pct(b.get("nod_near_stressed_vowel_share")), ""),
        ("  of an F0 peak", lambda b: _pct(b.get("nod_near_f0_peak_share")), ""),
        ("clips with the stress reference", lambda b: str(b.get("stress_reference_clips")), ""),
        (
            "head rotation RMS deg (yaw / pitch / roll SD)",
            lambda b: f"{b.get('head_rms_deg')} ({' / '.join(str(x) for x in b.get('head_sd_deg', []))})",
            HUMAN["head_rms_deg"],
        ),
        ("gaze saccades per second", lambda b: str(b.get("saccades_per_s")), HUMAN["saccades_per_s"]),
        (
            "saccade amplitude deg, median / p90",
            lambda b: f"{b.get('saccade_amplitude_deg_median')} / {b.get('saccade_amplitude_deg_p90')}",
            HUMAN["saccade_amplitude_deg"],
        ),
    ]
    for name, f, human in rows:
        lines.append(f"| {name} | " + " | ".join(f(c) if c else "-" for c in cols) + f" | {human} |")
    lips = r.get("real-speech dev", {}).get("lips")
    if lips:
        lines += [
            "",
            "## Lips unchanged: dev set, tune / confirm / whole",
            "",
            "| condition | mesh closure recall | mesh open-vowel rate | ARKit-rig closure recall | "
            "ARKit-rig open-vowel rate | ARKit max(mouthClose, mouthPress) at m/b/p, median / p10 |",
            "|---|---|---|---|---|---|",
        ]
        for k, v in lips.items():
            hs = [h for h in ("tune", "confirm", "whole") if h in v]

            def cell(m, v=v, hs=hs):
                return " / ".join(f"{v[h][m]:.3f}" for h in hs)

            p = v["arkit_close_or_press_at_mbp"]
            lines.append(
                f"| {k} | {cell('closure_recall')} | {cell('open_vowel_rate')} | {cell('arkit_closure_recall')} | "
                f"{cell('arkit_open_vowel_rate')} | {p['median']} / {p['p10']} (n={p['n']}) |"
            )
    lines += ["", "Lip-contour vertices, gestures on vs speech only (mm):", ""]
    for set_name in ("real-speech dev", "synthetic (festival)"):
        lc = r.get(set_name, {}).get("lip_contour_mm_on_vs_off")
        if lc:
            lines.append(f"- {set_name}: mean {lc['mean']:.2g}, max {lc['max']:.2g} (target: within 0.01)")
    if "cost" in r:
        c, s = r["cost"], r["stream_cost"]
        lines += [
            "",
            "## Cost (medians of repeats, each against the same run's speech-only work; the load is in the header)",
            "",
            f"- offline, per 10 s of audio: the layers add {c['layers_added_ms_per_10s_median']} ms (min "
            f"{c['layers_added_ms_per_10s_min']}; prosody {c['prosody_ms_per_10s_median']}, gesture decisions "
            f"{c['gesture_decisions_ms_per_10s_median']}) to a speech animation of "
            f"{c['speech_animation_ms_per_10s_median']} ms "
            f"({100 * c['added_share_of_speech_animation']:.1f} %), {c['repeats']} repeats; target <= 10 ms",
            f"- stream (300 ms lookahead, 100 ms blocks, ARKit + basis): the layer adds "
            f"{s['face_layer_added_ms_per_audio_s_median']} ms per second of audio "
            f"(min {s['face_layer_added_ms_per_audio_s_min']}) "
            f"to the stream's {s['stream_ms_per_audio_s_median']} ms, {s['repeats']} repeats",
        ]
    lines += ["", "## Checks", ""]
    lines += [f"- {'PASS' if v else 'FAIL'}: {k}" for k, v in r.get("checks", {}).items()]
    lines += [
        "",
        "Rerun on a quiet machine: `python -m benchmarks face --repeats 15` (or `--parts cost` for the timings only).",
        "",
    ]
    return "\n".join(lines)
