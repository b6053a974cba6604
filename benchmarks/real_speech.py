"""`python -m benchmarks real-speech DIR`: do the lips close on m/b/p and open on open vowels, for real voices?

Real speech has no ground-truth face, but it has phones: DIR holds clips `X.wav` with `X.json`
(`{"text", "phones": [[ARPAbet, start_s, end_s], ...]}`, pocketsphinx forced alignment of the
transcript; `../shared/real-speech-dev/` is the dev set). Every model variant animates every clip
through the runtime (the ONNX path the service uses), and the inner-lip gap (vertices 13/14 of the
MediaPipe mesh, mm) is scored against the phones:

* closure hit: the minimum gap over [start - 40 ms, end + 20 ms] of an M/B/P phone is
  <= max(1 mm, 12 % of the clip's 95th-percentile gap);
* open-vowel hit: the maximum gap during an AA/AE/AO/AW/AY phone of >= 50 ms is >= 35 % of the
  same percentile;
* contrast: median bilabial minimum over median open-vowel maximum (lower is better).

Pooled over all phones of all clips, plus per clip. The held-out synthesiser family (festival, never
used in training) is scored the same way on fresh sentences, with phones from the same pocketsphinx
forced alignment, so both sets share one timing convention.

This measures on real speech what a user sees; it does not use the clips for anything else.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from imitator.face.lip_phones import (
    BILABIALS,
    CLOSURE_FLOOR_MM,
    CLOSURE_POST_S,
    CLOSURE_PRE_S,
    CLOSURE_SHARE,
    OPEN_MIN_S,
    OPEN_SHARE,
    PERCENTILE,
    ClipScore,
    score_clip,
    summarise,
)

TARGETS = {"closure_recall": 0.90, "open_vowel_rate": 0.90, "contrast": 0.15, "festival_closure_recall": 0.90}


@dataclass
class Clip:
    name: str
    audio: np.ndarray  # float32 16 kHz
    phones: list[tuple[str, float, float]]  # (ARPAbet, start_s, end_s)
    meta: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- data


def load_speech_dir(directory: Path) -> list[Clip]:
    """Clips of a directory in the dev set's layout (X.wav + X.json), sorted by name; index.json adds
    accent / gender / age when present."""
    from imitator.runtime.audio import decode_audio

    directory = Path(directory)
    index = {}
    if (directory / "index.json").exists():
        index = {Path(e["file"]).stem: e for e in json.loads((directory / "index.json").read_text())}
    clips = []
    for js in sorted(directory.glob("*.json")):
        if js.name == "index.json" or not js.with_suffix(".wav").exists():
            continue
        d = json.loads(js.read_text())
        phones = [(str(p), float(a), float(b)) for p, a, b in d["phones"]]
        meta = {k: v for k, v in index.get(js.stem, {}).items() if k in ("accent", "gender", "age")}
        meta["text"] = d.get("text", "")
        clips.append(Clip(js.stem, decode_audio(js.with_suffix(".wav"), max_seconds=None), phones, meta))
    if not clips:
        raise FileNotFoundError(f"{directory} has no X.wav + X.json clips")
    return clips


def festival_clips(n: int = 16, seed: int = 9001, log: Callable[[str], None] = print) -> list[Clip]:
    """Fresh sentences spoken by the festival voices (the synthesiser family no training speaker uses),
    phones from pocketsphinx forced alignment of the text: the dev set's timing convention."""
    from imitator.corpus.labelling import align
    from imitator.corpus.sentences import generate_sentences
    from imitator.corpus.synth import TEST_FESTIVAL
    from imitator.corpus.tts.synthesize import synthesize
    from imitator.corpus.tts.voice import Voice

    clips = []
    for i, text in enumerate(generate_sentences(n, seed=seed)):
        voice = Voice("festival", TEST_FESTIVAL[i % len(TEST_FESTIVAL)])
        utt = synthesize(text, voice)
        al = align(utt.audio, text)
        if al.source != "transcript":
            log(f"festival clip {i}: forced alignment failed; skipped")
            continue
        phones = [(p, float(a), float(b)) for p, (a, b) in zip(al.phones, al.phone_times, strict=True)]
        clips.append(Clip(f"festival_{i:02d}", utt.audio, phones, {"voice": voice.id, "text": text}))
    return clips


# ----------------------------------------------------------------------------- the tune / confirm split

HALVES = ("tune", "confirm")
SUBSETS = (*HALVES, "whole")


def load_split(directory: Path) -> dict[str, str]:
    """Clip name -> 'tune' | 'confirm' from the directory's split.json (a fixed split by speaker into two halves
    with about equal m/b/p counts); {} when the directory has none (then only the whole set is reported)."""
    f = Path(directory) / "split.json"
    if not f.exists():
        return {}
    d = json.loads(f.read_text())
    return {Path(n).stem: half for half in HALVES for n in d.get(half, [])}


def subset_of(name: str, subset: str, split: dict[str, str]) -> bool:
    return subset == "whole" or split.get(name) == subset


# ----------------------------------------------------------------------------- scoring beyond lip_phones

# A frame "closed away from any m/b/p" (a false closure: the mouth shuts mid-word) lies inside a speech phone, at
# least AWAY_S from every M/B/P phone, with its gap at most the closure-hit threshold of the clip.
AWAY_S = 0.060
SHORT_S = 0.050  # the "short bilabial": an aligned M/B/P shorter than this
SILENCE = frozenset({"SIL", "SP", "SPN", "+SPN+", "+NSN+"})


def false_closures(gap_mm: np.ndarray, phones, fps: int = 30) -> tuple[int, int]:
    """(closed frames, frames) away from any m/b/p, inside speech (definition above)."""
    gap = np.asarray(gap_mm, np.float64).reshape(-1)
    thr = max(CLOSURE_FLOOR_MM, CLOSURE_SHARE * float(np.percentile(gap, PERCENTILE)))
    t = np.arange(gap.size) / fps
    speech, near = np.zeros(gap.size, bool), np.zeros(gap.size, bool)
    for p, a, b in phones:
        p = str(p).upper().rstrip("012")
        if p not in SILENCE:
            speech |= (t >= a) & (t < b)
        if p in BILABIALS:
            near |= (t >= a - AWAY_S) & (t <= b + AWAY_S)
    away = speech & ~near
    return int((away & (gap <= thr)).sum()), int(away.sum())


@dataclass
class Scored:
    """One clip's scores: lip_phones' ClipScore plus the false closures and each m/b/p's duration."""

    score: ClipScore
    false_closed: int
    away_frames: int
    bilabial_s: list[float]
    hits: list[bool]


def score(clip: Clip, gap_mm: np.ndarray) -> Scored:
    s = score_clip(clip.name, gap_mm, clip.phones, meta=clip.meta)
    f, n = false_closures(gap_mm, clip.phones)
    thr = max(CLOSURE_FLOOR_MM, CLOSURE_SHARE * s.p95_mm)
    durs = [b - a for p, a, b in clip.phones if str(p).upper().rstrip("012") in BILABIALS]
    return Scored(s, f, n, durs, [m <= thr for m in s.bilabial_minima_mm])


def summary(scored: list[Scored]) -> dict:
    """lip_phones.summarise plus false closures and the recall of short (< SHORT_S) and longer m/b/p."""
    out = summarise([s.score for s in scored])
    out["false_closure_frames"] = sum(s.false_closed for s in scored)
    out["away_frames"] = sum(s.away_frames for s in scored)
    for key, keep in (("short", lambda d: d < SHORT_S - 1e-9), ("long", lambda d: d >= SHORT_S - 1e-9)):
        hits = [h for s in scored for d, h in zip(s.bilabial_s, s.hits, strict=True) if keep(d)]
        out[f"{key}_closures"], out[f"{key}_closure_recall"] = len(hits), (sum(hits) / len(hits) if hits else None)
    return out


def summaries(clips: list[Clip], scored: list[Scored], split: dict[str, str]) -> dict[str, dict]:
    """The summary of each half and of the whole set (only 'whole' without a split)."""
    subsets = SUBSETS if split else ("whole",)
    return {h: summary([s for c, s in zip(clips, scored, strict=True) if subset_of(c.name, h, split)]) for h in subsets}


# ----------------------------------------------------------------------------- degraded channels


def _cond_opus(a, rng):
    from imitator.model.augment import codec_round_trip

    return codec_round_trip(a, "opus", 12)


def _cond_mp3(a, rng):
    from imitator.model.augment import codec_round_trip

    return codec_round_trip(a, "mp3", 16)


def _cond_phone(a, rng):
    from imitator.model.augment import telephone

    return telephone(a, law="mu")


def _cond_noise(a, rng):
    from imitator.model.augment import make_noise, mix_at_snr

    return np.clip(mix_at_snr(a, make_noise("pink", a.size, rng), 10.0), -1, 1).astype(np.float32)


def _cond_room(a, rng):
    from imitator.model.augment import room_reverb

    return room_reverb(a, rng, rt60=0.6, drr_db=0.0)


def _cond_narrowband(a, rng):
    """8 kHz sampling and back, 16-bit linear PCM: nothing above 4 kHz, but the low band kept (no 300 Hz edge, no
    companding), as a VoIP narrowband leg or an old recorder gives."""
    from imitator.model.augment import narrowband

    return narrowband(a)


def _cond_laptop(a, rng):
    """A laptop's built-in microphone at arm's length (model/augment.py `laptop_microphone`: a small office
    room, fan noise, the capsule and chassis response, the 7 kHz band of its DSP, 16-bit)."""
    from imitator.model.augment import laptop_microphone

    return laptop_microphone(a, rng)


# The same real clips through channels users record with (fixed settings, seeded): does the audio side
# still hear m/b/p? The augmentation that trained the model draws its settings at random; these are fixed.
CONDITIONS: dict[str, Callable] = {
    "opus 12 kbit/s": _cond_opus,
    "mp3 16 kbit/s": _cond_mp3,
    "telephone (300-3400 Hz, 8 kHz mu-law)": _cond_phone,
    "pink noise 10 dB SNR": _cond_noise,
    "room reverb RT60 0.6 s": _cond_room,
    "narrowband 8 kHz": _cond_narrowband,
    "laptop microphone": _cond_laptop,
}


def degraded(clips: list[Clip], name: str) -> list[Clip]:
    rng = np.random.default_rng(1234)
    return [Clip(c.name, CONDITIONS[name](c.audio, rng), c.phones, c.meta) for c in clips]


# ----------------------------------------------------------------------------- near-miss transcripts

# People's scripts are rarely exact. A near miss must still be used (its m/b/p close), a wrong text refused.
NEAR_MISS_KINDS = ("one word wrong", "a word missing", "numbers as digits")
NEAR_MISS_MIN_WORDS = 4  # below this, one word wrong or missing is a different sentence, not a near miss
# Replacements for "one word wrong": common words, none of them a number
REPLACEMENTS = (
    "garden yellow window river quiet table letter simple orange coffee silver travel winter doctor little "
    "summer ticket basket pencil rocket"
).split()
_NUMBER_WORDS = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen sixteen "
    "seventeen eighteen nineteen"
).split()
_DIGITS = {w: i for i, w in enumerate(_NUMBER_WORDS)} | {
    w: 20 + 10 * i for i, w in enumerate("twenty thirty forty fifty sixty seventy eighty ninety".split())
}
_ORDINALS = dict(
    zip(
        "first second third fourth fifth sixth seventh eighth ninth tenth eleventh twelfth".split(),
        "1st 2nd 3rd 4th 5th 6th 7th 8th 9th 10th 11th 12th".split(),
        strict=True,
    )
)


def _tokens(text: str) -> list[str]:
    return text.split()


def _bare(token: str) -> str:
    return "".join(ch for ch in token.lower() if ch.isalpha() or ch == "'")


def near_miss_transcripts(name: str, text: str) -> dict[str, str]:
    """The near misses of a clip's transcript that apply to it, seeded by the clip's name: one word replaced by a
    common word, one word left out (both for texts of at least NEAR_MISS_MIN_WORDS words), and number words
    written as digits ("three" -> "3", "twenty one" -> "21", "first" -> "1st"; only where the text has any)."""
    import hashlib

    rng = np.random.default_rng(int(hashlib.sha256(name.encode()).hexdigest()[:8], 16))
    toks = _tokens(text)
    out: dict[str, str] = {}
    words = [i for i, t in enumerate(toks) if len(_bare(t)) >= 3]
    if len(toks) >= NEAR_MISS_MIN_WORDS and words:
        i = int(rng.choice(words))
        choices = [w for w in REPLACEMENTS if w != _bare(toks[i])]
        out["one word wrong"] = " ".join(toks[:i] + [str(rng.choice(choices))] + toks[i + 1 :])
        j = int(rng.integers(len(toks)))
        out["a word missing"] = " ".join(toks[:j] + toks[j + 1 :])
    digits, changed, k = [], False, 0
    while k < len(toks):
        w, tail = _bare(toks[k]), toks[k][len(toks[k].rstrip(".,!?;:")) :]
        if w in _ORDINALS:
            digits.append(_ORDINALS[w] + tail)
            changed, k = True, k + 1
            continue
        if w in _DIGITS:
            value = _DIGITS[w]
            nxt = _bare(toks[k + 1]) if k + 1 < len(toks) else ""
            if 20 <= value <= 90 and not tail and nxt in _DIGITS and _DIGITS[nxt] < 10:  # "twenty one" -> 21
                value += _DIGITS[nxt]
                tail = toks[k + 1][len(toks[k + 1].rstrip(".,!?;:")) :]
                k += 1
            digits.append(str(value) + tail)
            changed, k = True, k + 1
            continue
        digits.append(toks[k])
        k += 1
    if changed:
        out["numbers as digits"] = " ".join(digits)
    return out


# ----------------------------------------------------------------------------- scoring a model


def gap_curves(model_dir: Path, clips: list[Clip], threads: int = 2, animator=None) -> tuple[list[np.ndarray], dict]:
    """Inner-lip gap (mm per frame) of the runtime's animation of each clip, and the timing."""
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator

    anim = animator or Animator(model_dir, threads=threads)
    curves, seconds, t0 = [], 0.0, time.perf_counter()
    for c in clips:
        a = anim.animate(c.audio)
        curves.append(lip_distance(a.vertices, a.inner_lip_pair) * 1000.0)
        seconds += c.audio.size / 16000
    wall = time.perf_counter() - t0
    return curves, {"audio_s": round(seconds, 2), "wall_s": round(wall, 2), "rtf": round(wall / max(seconds, 1e-9), 4)}


def evaluate_variant(
    label: str,
    model_dir: Path,
    dev: list[Clip],
    festival: list[Clip],
    threads: int = 2,
    conditions: dict[str, list[Clip]] | None = None,
    split: dict[str, str] | None = None,
) -> dict:
    """Audio only, through the runtime as a user gets it: the dev set (each half and the whole), the festival clips
    and every degraded channel. row["dev"] is the whole set, row["halves"] each half and the whole."""
    from imitator.runtime.animator import Animator

    split = split or {}
    anim = Animator(model_dir, threads=threads)
    curves, timing = gap_curves(model_dir, dev, threads, anim)
    scored = [score(c, g) for c, g in zip(dev, curves, strict=True)]
    halves = summaries(dev, scored, split)
    row = {
        "variant": label,
        "model_dir": str(model_dir),
        "dev": halves["whole"],
        "halves": halves,
        "timing": timing,
        "per_clip": [
            asdict(s.score) | {"false_closure_frames": s.false_closed, "half": split.get(s.score.name)} for s in scored
        ],
    }
    meta = json.loads((Path(model_dir) / "metadata.json").read_text())
    row["model_version"] = meta.get("model_version")
    row["encoder"] = meta.get("encoder")
    if festival:
        fcurves, _ = gap_curves(model_dir, festival, threads, anim)
        row["festival"] = summary([score(c, g) for c, g in zip(festival, fcurves, strict=True)])
    for name, clips in (conditions or {}).items():
        ccurves, _ = gap_curves(model_dir, clips, threads, anim)
        row.setdefault("conditions", {})[name] = summaries(
            clips, [score(c, g) for c, g in zip(clips, ccurves, strict=True)], split
        )
    return row


def evaluate_text(
    model_dir: Path,
    dev: list[Clip],
    corpus: Path | None = None,
    threads: int = 2,
    wrong_offsets: tuple[int, ...] = (7, 3, 13, 20, 29),
    max_synthetic: int = 40,
    split: dict[str, str] | None = None,
) -> dict:
    """Transcript-assisted animation (runtime/text_alignment.py) on the real clips, each half and the whole:
    with the correct transcript (lips, and the time added over audio only, measured in the same loop); with
    near misses of it (near_miss_transcripts: they must be used); and with another clip's transcript (it must
    be refused, and the result must equal the audio-only animation). With a corpus, also the L2 lip error of the
    synthetic test speakers with and without their text."""
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.text_alignment import TranscriptAligner, animate_with_text

    split = split or {}
    subsets = SUBSETS if split else ("whole",)
    anim = Animator(model_dir, threads=threads)
    aligner = TranscriptAligner()
    aligner.align(dev[0].audio, dev[0].meta["text"])  # warm the decoders (first use loads the model)
    audio_only, guided, t_audio, t_text = [], [], 0.0, 0.0
    used = {h: [0, 0] for h in subsets}  # correct transcripts: used, clips
    wrong = {h: [0, 0, 0] for h in subsets}  # refused, refused and equal to audio only, pairs
    near = {k: {h: {"used": 0, "clips": 0, "scored": []} for h in subsets} for k in NEAR_MISS_KINDS}
    refused_correct, taken_wrong, scores = [], [], {"correct": [], "wrong": [], "near": []}

    def gap(x):
        return lip_distance(x.vertices, x.inner_lip_pair) * 1000.0

    for i, c in enumerate(dev):
        hs = [h for h in subsets if subset_of(c.name, h, split)]
        t0 = time.perf_counter()
        a = anim.animate(c.audio)
        t1 = time.perf_counter()
        g, al = animate_with_text(anim, aligner, c.audio, c.meta["text"])
        t2 = time.perf_counter()
        t_audio, t_text = t_audio + (t1 - t0), t_text + (t2 - t1)
        audio_only.append(score(c, gap(a)))
        guided.append(score(c, gap(g)))
        scores["correct"].append(_fit_scores(c.name, "correct", al))
        if not al.used:
            refused_correct.append({"clip": c.name, "reason": al.reason})
        for h in hs:
            used[h][0] += al.used
            used[h][1] += 1
        # outside the timed part: the refusals, not their cost, are measured here
        for kind, text in near_miss_transcripts(c.name, c.meta["text"]).items():
            n, nal = animate_with_text(anim, aligner, c.audio, text)
            scores["near"].append(_fit_scores(c.name, kind, nal) | {"text": text})
            for h in hs:
                near[kind][h]["used"] += nal.used
                near[kind][h]["clips"] += 1
                near[kind][h]["scored"].append(score(c, gap(n)))
        for off in wrong_offsets:
            other = dev[(i + off) % len(dev)]
            w, wal = animate_with_text(anim, aligner, c.audio, other.meta["text"])
            scores["wrong"].append(_fit_scores(c.name, other.name, wal))
            if wal.used:
                taken_wrong.append({"clip": c.name, "text_of": other.name})
            for h in hs:
                wrong[h][0] += not wal.used
                wrong[h][1] += (not wal.used) and bool(np.array_equal(w.vertices, a.vertices))
                wrong[h][2] += 1
    seconds = sum(c.audio.size for c in dev) / 16000
    out = {
        "audio_only": summaries(dev, audio_only, split),
        "with_transcript": summaries(dev, guided, split),
        "correct_transcripts": {h: {"used": u, "clips": n, "refused": n - u} for h, (u, n) in used.items()},
        "correct_refused": refused_correct,
        "near_miss": {
            kind: {
                h: {"used": v["used"], "clips": v["clips"]}
                | ({"closure_recall": summary(v["scored"])["closure_recall"]} if v["scored"] else {})
                for h, v in per.items()
            }
            for kind, per in near.items()
        },
        "wrong_transcript": {
            h: {"pairs": n, "refused": r, "refused_and_equal_to_audio_only": e} for h, (r, e, n) in wrong.items()
        }
        | {
            "rule": "clip i gets clip i+k's transcript, k in " + ", ".join(map(str, wrong_offsets)),
            "used": taken_wrong,
        },
        "fit_scores": scores,
        "ms_per_10s": {
            "audio_only": round(t_audio / seconds * 1e4, 1),
            "with_transcript": round(t_text / seconds * 1e4, 1),
            "added": round((t_text - t_audio) / seconds * 1e4, 1),
        },
    }
    if corpus is not None:
        out["synthetic_test_l2_lip_mm"] = _synthetic_text_l2(anim, aligner, Path(corpus), max_synthetic)
    return out


def _fit_scores(clip: str, what: str, al) -> dict:
    """The refusal checks' scores of one (clip, transcript) pair, for choosing their thresholds."""
    r = lambda v: None if v is None else round(float(v), 4)  # noqa: E731
    return {
        "clip": clip,
        "transcript": what,
        "aligned": al.fit is not None or al.used,
        "used": bool(al.used),
        "fit": r(al.fit),
        "speech_fit": r(al.speech_fit),
        "mismatch": r(al.mismatch),
    }


def _synthetic_text_l2(anim, aligner, corpus: Path, max_sequences: int) -> dict:
    """L2 lip error (mm) of the generic model on the test speakers' sentences, with and without their text:
    displacements from each template are compared (the generic model animates its own template)."""
    from imitator.corpus import format as cf
    from imitator.face.metrics import l2_lip_mm
    from imitator.runtime.text_alignment import animate_with_text

    manifest = cf.read_manifest(corpus)
    topo = cf.read_topology(corpus)
    rows = {"audio_only": [], "with_text": []}
    seqs = [
        cf.read_sequence(corpus, s.id, n) for s in manifest.speakers_in("test") for n in cf.sequence_names(corpus, s.id)
    ]
    for seq in seqs[:: max(1, len(seqs) // max_sequences)][:max_sequences]:
        a = anim.animate(seq.audio)
        g, _ = animate_with_text(anim, aligner, seq.audio, seq.text)
        n = min(len(a.vertices), seq.num_frames)
        # the generic model animates its own template: compare displacements from each template
        gt = seq.vertices[:n] - seq.template[None]
        rows["audio_only"].append(l2_lip_mm(a.vertices[:n] - a.template[None], gt, topo.lip_vertices))
        rows["with_text"].append(l2_lip_mm(g.vertices[:n] - g.template[None], gt, topo.lip_vertices))
    return {k: round(float(np.mean(v)), 4) for k, v in rows.items()} | {"sequences": len(rows["audio_only"])}


def run(
    dev_dir: Path,
    variants: dict[str, Path],
    out_dir: Path = Path("benchmarks/results"),
    festival: int = 16,
    threads: int = 2,
    log: Callable[[str], None] = print,
    name: str = "real_speech",
    channels: bool = True,
    text: bool = False,
    corpus: Path | None = None,
) -> dict:
    t0 = time.time()
    dev = load_speech_dir(dev_dir)
    split = load_split(dev_dir)
    halves = {h: sum(v == h for v in split.values()) for h in HALVES}
    log(f"{len(dev)} clips from {dev_dir}" + (f"; split: {halves}" if split else ""))
    fest = festival_clips(festival, log=log) if festival > 0 else []
    conds = {c: degraded(dev, c) for c in CONDITIONS} if channels else {}
    rows = []
    for label, model_dir in variants.items():
        row = evaluate_variant(label, Path(model_dir), dev, fest, threads, conds, split)
        for h, d in row["halves"].items():
            log(
                f"{label} [{h}]: closure recall {d['closure_recall']:.3f} ({d['closures']}), open-vowel rate "
                f"{d['open_vowel_rate']:.3f} ({d['open_vowels']}), false closures {d['false_closure_frames']} of "
                f"{d['away_frames']}"
            )
        if text:
            row["text"] = evaluate_text(Path(model_dir), dev, corpus, threads, split=split)
            t = row["text"]
            for h, d in t["with_transcript"].items():
                w, u = t["wrong_transcript"][h], t["correct_transcripts"][h]
                log(
                    f"{label} with transcripts [{h}]: closure recall {d['closure_recall']:.3f}; correct refused "
                    f"{u['refused']}/{u['clips']}; wrong refused {w['refused']}/{w['pairs']}"
                )
        rows.append(row)
    result = {
        "benchmark": "real speech: lip closure at m/b/p, opening at open vowels",
        "dev_dir": str(dev_dir),
        "dev_clips": len(dev),
        "split": {h: sorted(n for n, v in split.items() if v == h) for h in HALVES} if split else None,
        "festival_clips": len(fest),
        "definitions": {
            "closure_hit": f"min inner-lip gap over [start-{CLOSURE_PRE_S * 1e3:.0f} ms, "
            f"end+{CLOSURE_POST_S * 1e3:.0f} ms] "
            f"of an M/B/P phone <= max({CLOSURE_FLOOR_MM:g} mm, {CLOSURE_SHARE:.0%} of the clip's "
            f"p{PERCENTILE} gap)",
            "open_vowel_hit": f"max gap during an AA/AE/AO/AW/AY phone of >= {OPEN_MIN_S * 1e3:.0f} ms >= "
            f"{OPEN_SHARE:.0%} of the clip's p{PERCENTILE} gap",
            "contrast": "median bilabial minimum / median open-vowel maximum",
            "false_closures": f"frames inside a speech phone, at least {AWAY_S * 1e3:.0f} ms from any M/B/P, whose gap "
            "is within the closure-hit threshold (the mouth shut mid-word)",
            "short_closures": f"M/B/P phones shorter than {SHORT_S * 1e3:.0f} ms",
            "phones": "pocketsphinx 5.1.1 forced alignment of the transcript (dev set as shipped; festival aligned "
            "here)",
            "near_miss": "the clip's own transcript with one word replaced by a common word, or one word left out "
            f"(texts of >= {NEAR_MISS_MIN_WORDS} words), or its number words written as digits (texts with any); "
            "seeded by the clip's name",
        },
        "channels": {name: " ".join((fn.__doc__ or "").split()) or None for name, fn in CONDITIONS.items()},
        "targets": TARGETS,
        "rows": rows,
        "machine": {"cpus": _cpus(), "python": platform.python_version()},
        "commit": _git_commit(),
        "seconds": round(time.time() - t0, 1),
        "note": "Real speech from Common Voice (CC0); the models are trained only on synthetic speech.",
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / f"{name}.md").write_text(markdown(result))
    return result


def _f(v, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def markdown(r: dict) -> str:
    lines = [
        f"# Real speech: lips at m/b/p and open vowels ({r['dev_clips']} real clips; "
        f"{r['festival_clips']} festival clips)",
        "",
        "Real clips: Common Voice (CC0), phones by pocketsphinx forced alignment. The models never trained on "
        "real speech. Every figure is given for the `tune` half (where thresholds were chosen), the `confirm` half "
        "(never used to choose) and the whole set. Definitions:",
        "",
    ]
    lines += [f"- **{k}**: {v}" for k, v in r["definitions"].items()]
    t = r["targets"]
    lines += [
        "",
        "Targets (issue 33): audio-only closure recall >= 0.95 on both halves, open-vowel rate >= 0.95, false "
        "closures <= 52 of 3290 frames (whole set); with the transcript closure recall >= 0.98 on both halves, at "
        "most 1 correct transcript in 40 refused, every wrong one refused, near misses used; every degraded "
        f"channel >= 0.90. (Earlier targets: closure recall >= {t['closure_recall']}, contrast <= {t['contrast']}, "
        f"festival closure recall >= {t['festival_closure_recall']}.)",
        "",
        "## Audio only",
        "",
        "| variant | set | closure recall | short m/b/p (< 50 ms) | longer m/b/p | open-vowel rate | contrast | "
        "false closures (frames) | festival closure recall | s per s audio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        f = row.get("festival", {})
        for h, d in row.get("halves", {"whole": row["dev"]}).items():
            lines.append(
                f"| {row['variant']} | {h} | {_f(d['closure_recall'])} ({d['closures']}) | "
                f"{_f(d.get('short_closure_recall'))} ({d.get('short_closures')}) | "
                f"{_f(d.get('long_closure_recall'))} ({d.get('long_closures')}) | "
                f"{_f(d['open_vowel_rate'])} ({d['open_vowels']}) | {_f(d['contrast'])} | "
                f"{d.get('false_closure_frames')} of {d.get('away_frames')} | "
                + (f"{_f(f.get('closure_recall'))} | {row['timing']['rtf']:.3f} |" if h == "whole" else "| |")
            )
    if any("text" in row for row in r["rows"]):
        lines += [
            "",
            "## With the transcript",
            "",
            "pocketsphinx forced alignment guiding the m/b/p closures (runtime/text_alignment.py, runtime/guide.py). "
            "Closure recall with the correct transcript counts a refused one as its audio-only animation.",
            "",
            "| variant | set | closure recall | open-vowel rate | false closures | correct transcripts refused | "
            + " | ".join(f"near miss: {k} (used)" for k in NEAR_MISS_KINDS)
            + " | wrong transcripts refused (= audio-only) |",
            "|---|---|---|---|---|---|" + "---|" * len(NEAR_MISS_KINDS) + "---|",
        ]
        for row in r["rows"]:
            if "text" not in row:
                continue
            t = row["text"]
            for h, d in t["with_transcript"].items():
                u, w = t["correct_transcripts"][h], t["wrong_transcript"][h]
                nm = [t["near_miss"][k][h] for k in NEAR_MISS_KINDS]
                lines.append(
                    f"| {row['variant']} | {h} | {_f(d['closure_recall'])} | {_f(d['open_vowel_rate'])} | "
                    f"{d['false_closure_frames']} of {d['away_frames']} | {u['refused']} of {u['clips']} | "
                    + " | ".join(
                        f"{n['used']} of {n['clips']}"
                        + (f" ({_f(n['closure_recall'])})" if "closure_recall" in n else "")
                        for n in nm
                    )
                    + f" | {w['refused']}/{w['pairs']} ({w['refused_and_equal_to_audio_only']}) |"
                )
        lines += [
            "",
            "Near-miss cells: used of clips (closure recall with them). Time and synthetic quality:",
            "",
            "| variant | ms per 10 s: audio only / with text / added | "
            "synthetic test L2 lip (mm): audio only / with text |",
            "|---|---|---|",
        ]
        for row in r["rows"]:
            if "text" in row:
                ms, syn = row["text"]["ms_per_10s"], row["text"].get("synthetic_test_l2_lip_mm")
                lines.append(
                    f"| {row['variant']} | {ms['audio_only']} / {ms['with_transcript']} / {ms['added']} | "
                    + (f"{syn['audio_only']:.4f} / {syn['with_text']:.4f} |" if syn else "- |")
                )
    if any("conditions" in row for row in r["rows"]):
        names = list(next(row for row in r["rows"] if "conditions" in row)["conditions"])
        lines += [
            "",
            "## Degraded channels",
            "",
            "The same real clips through fixed, seeded channels: closure recall / open-vowel rate / false closures "
            "(frames).",
            "",
            "| variant | set | " + " | ".join(names) + " |",
            "|---|---|" + "---|" * len(names),
        ]
        for row in r["rows"]:
            cs = row.get("conditions", {})
            for h in next(iter(cs.values()), {}):
                lines.append(
                    f"| {row['variant']} | {h} | "
                    + " | ".join(
                        f"{_f(cs[n][h]['closure_recall'])} / {_f(cs[n][h]['open_vowel_rate'], 2)} / "
                        f"{cs[n][h]['false_closure_frames']}"
                        for n in names
                    )
                    + " |"
                )
        lines += ["", "Channels:", ""]
        lines += [f"- **{n}**: {d}" for n, d in (r.get("channels") or {}).items() if d]
    lines += ["", f"commit {r['commit']}, {r['seconds']} s", ""]
    return "\n".join(lines)


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except Exception:
        return None
