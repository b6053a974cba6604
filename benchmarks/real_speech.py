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
    CLOSURE_FLOOR_MM,
    CLOSURE_POST_S,
    CLOSURE_PRE_S,
    CLOSURE_SHARE,
    OPEN_MIN_S,
    OPEN_SHARE,
    PERCENTILE,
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
        phones = [(p, float(a), float(b)) for p, (a, b) in zip(al.phones, al.phone_times)]
        clips.append(Clip(f"festival_{i:02d}", utt.audio, phones, {"voice": voice.id, "text": text}))
    return clips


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


# The same real clips through channels users record with (fixed settings, seeded): does the audio side
# still hear m/b/p? The augmentation that trained the model draws its settings at random; these are fixed.
CONDITIONS: dict[str, Callable] = {
    "opus 12 kbit/s": _cond_opus,
    "mp3 16 kbit/s": _cond_mp3,
    "telephone (300-3400 Hz, 8 kHz mu-law)": _cond_phone,
    "pink noise 10 dB SNR": _cond_noise,
    "room reverb RT60 0.6 s": _cond_room,
}


def degraded(clips: list[Clip], name: str) -> list[Clip]:
    rng = np.random.default_rng(1234)
    return [Clip(c.name, CONDITIONS[name](c.audio, rng), c.phones, c.meta) for c in clips]


# ----------------------------------------------------------------------------- scoring a model


def gap_curves(model_dir: Path, clips: list[Clip], threads: int = 2) -> tuple[list[np.ndarray], dict]:
    """Inner-lip gap (mm per frame) of the runtime's animation of each clip, and the timing."""
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator

    anim = Animator(model_dir, threads=threads)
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
) -> dict:
    curves, timing = gap_curves(model_dir, dev, threads)
    scores = [score_clip(c.name, g, c.phones, meta=c.meta) for c, g in zip(dev, curves)]
    row = {
        "variant": label,
        "model_dir": str(model_dir),
        "dev": summarise(scores),
        "timing": timing,
        "per_clip": [{k: v for k, v in asdict(s).items()} for s in scores],
    }
    meta = json.loads((Path(model_dir) / "metadata.json").read_text())
    row["model_version"] = meta.get("model_version")
    row["encoder"] = meta.get("encoder")
    if festival:
        fcurves, _ = gap_curves(model_dir, festival, threads)
        fscores = [score_clip(c.name, g, c.phones, meta=c.meta) for c, g in zip(festival, fcurves)]
        row["festival"] = summarise(fscores)
    for name, clips in (conditions or {}).items():
        ccurves, _ = gap_curves(model_dir, clips, threads)
        row.setdefault("conditions", {})[name] = summarise(
            [score_clip(c.name, g, c.phones) for c, g in zip(clips, ccurves)]
        )
    return row


def evaluate_text(
    model_dir: Path,
    dev: list[Clip],
    corpus: Path | None = None,
    threads: int = 2,
    wrong_offsets: tuple[int, ...] = (7, 3, 13, 20, 29),
    max_synthetic: int = 40,
) -> dict:
    """Transcript-assisted animation (runtime/text_alignment.py) on the real clips: with the correct
    transcript (lips, and the time added over audio only, measured in the same loop), and with another
    clip's transcript (it must be refused, and the result must equal the audio-only animation). With a
    corpus, also the L2 lip error of the synthetic test speakers with and without their text."""
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.text_alignment import TranscriptAligner, animate_with_text

    anim = Animator(model_dir, threads=threads)
    aligner = TranscriptAligner()
    aligner.align(dev[0].audio, dev[0].meta["text"])  # warm the decoders (first use loads the model)
    audio_only, guided, t_audio, t_text, refused, equal, used = [], [], 0.0, 0.0, 0, 0, 0
    for i, c in enumerate(dev):
        t0 = time.perf_counter()
        a = anim.animate(c.audio)
        t1 = time.perf_counter()
        g, al = animate_with_text(anim, aligner, c.audio, c.meta["text"])
        t2 = time.perf_counter()
        t_audio, t_text = t_audio + (t1 - t0), t_text + (t2 - t1)
        used += al.used
        audio_only.append(score_clip(c.name, lip_distance(a.vertices, a.inner_lip_pair) * 1000.0, c.phones))
        guided.append(score_clip(c.name, lip_distance(g.vertices, g.inner_lip_pair) * 1000.0, c.phones))
        for off in wrong_offsets:  # outside the timed part: the refusals, not their cost, are measured here
            w, wal = animate_with_text(anim, aligner, c.audio, dev[(i + off) % len(dev)].meta["text"])
            refused += not wal.used
            equal += (not wal.used) and bool(np.array_equal(w.vertices, a.vertices))
    seconds = sum(c.audio.size for c in dev) / 16000
    out = {
        "audio_only": summarise(audio_only),
        "with_transcript": summarise(guided),
        "correct_transcripts_used": used,
        "wrong_transcript": {
            "clips": len(dev) * len(wrong_offsets),
            "refused": refused,
            "refused_and_equal_to_audio_only": equal,
            "rule": "clip i gets clip i+k's transcript, k in " + ", ".join(map(str, wrong_offsets)),
        },
        "ms_per_10s": {
            "audio_only": round(t_audio / seconds * 1e4, 1),
            "with_transcript": round(t_text / seconds * 1e4, 1),
            "added": round((t_text - t_audio) / seconds * 1e4, 1),
        },
    }
    if corpus is not None:
        out["synthetic_test_l2_lip_mm"] = _synthetic_text_l2(anim, aligner, Path(corpus), max_synthetic)
    return out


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
    log(f"{len(dev)} clips from {dev_dir}")
    fest = festival_clips(festival, log=log) if festival > 0 else []
    conds = {c: degraded(dev, c) for c in CONDITIONS} if channels else {}
    rows = []
    for label, model_dir in variants.items():
        row = evaluate_variant(label, Path(model_dir), dev, fest, threads, conds)
        d = row["dev"]
        log(
            f"{label}: closure recall {d['closure_recall']:.3f} ({d['closures']}), open-vowel rate "
            f"{d['open_vowel_rate']:.3f} ({d['open_vowels']}), contrast {d['contrast']:.3f}"
            + (f"; festival closure recall {row['festival']['closure_recall']:.3f}" if fest else "")
        )
        if text:
            row["text"] = evaluate_text(Path(model_dir), dev, corpus, threads)
            t = row["text"]
            log(
                f"{label} with transcripts: closure recall {t['with_transcript']['closure_recall']:.3f}, open-vowel "
                f"rate {t['with_transcript']['open_vowel_rate']:.3f}; wrong transcripts refused "
                f"{t['wrong_transcript']['refused']}/{t['wrong_transcript']['clips']}; added "
                f"{t['ms_per_10s']['added']} ms per 10 s"
            )
        rows.append(row)
    result = {
        "benchmark": "real speech: lip closure at m/b/p, opening at open vowels",
        "dev_dir": str(dev_dir),
        "dev_clips": len(dev),
        "festival_clips": len(fest),
        "definitions": {
            "closure_hit": f"min inner-lip gap over [start-{CLOSURE_PRE_S * 1e3:.0f} ms, end+{CLOSURE_POST_S * 1e3:.0f} ms] "
            f"of an M/B/P phone <= max({CLOSURE_FLOOR_MM:g} mm, {CLOSURE_SHARE:.0%} of the clip's "
            f"p{PERCENTILE} gap)",
            "open_vowel_hit": f"max gap during an AA/AE/AO/AW/AY phone of >= {OPEN_MIN_S * 1e3:.0f} ms >= "
            f"{OPEN_SHARE:.0%} of the clip's p{PERCENTILE} gap",
            "contrast": "median bilabial minimum / median open-vowel maximum",
            "phones": "pocketsphinx 5.1.1 forced alignment of the transcript (dev set as shipped; festival aligned here)",
        },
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


def markdown(r: dict) -> str:
    lines = [
        f"# Real speech: lips at m/b/p and open vowels ({r['dev_clips']} real clips; "
        f"{r['festival_clips']} festival clips)",
        "",
        "Real clips: Common Voice (CC0), phones by pocketsphinx forced alignment. The models never trained on "
        "real speech. Definitions:",
        "",
    ]
    lines += [f"- **{k}**: {v}" for k, v in r["definitions"].items()]
    t = r["targets"]
    lines += [
        "",
        f"Targets: closure recall >= {t['closure_recall']}, open-vowel rate >= {t['open_vowel_rate']}, "
        f"contrast <= {t['contrast']}, festival closure recall >= {t['festival_closure_recall']}.",
        "",
        "| variant | encoder | closure recall | open-vowel rate | contrast | median bilabial min (mm) | "
        "median open max (mm) | festival closure recall | festival open-vowel rate | s per s audio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        d, f = row["dev"], row.get("festival", {})
        lines.append(
            f"| {row['variant']} | {row.get('encoder')} | {d['closure_recall']:.3f} ({d['closures']}) | "
            f"{d['open_vowel_rate']:.3f} ({d['open_vowels']}) | {d['contrast']:.3f} | "
            f"{d['median_bilabial_min_mm']:.2f} | {d['median_open_max_mm']:.2f} | "
            f"{f.get('closure_recall', float('nan')):.3f} | {f.get('open_vowel_rate', float('nan')):.3f} | "
            f"{row['timing']['rtf']:.3f} |"
        )
    if any("text" in row for row in r["rows"]):
        lines += [
            "",
            "With the transcript (pocketsphinx forced alignment guiding the m/b/p closures; "
            "runtime/text_alignment.py):",
            "",
            "| variant | closure recall | open-vowel rate | contrast | wrong transcripts refused (= audio-only) | "
            "ms per 10 s: audio only / with text / added | synthetic test L2 lip (mm): audio only / with text |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in r["rows"]:
            if "text" not in row:
                continue
            t = row["text"]
            w, ms, syn = t["wrong_transcript"], t["ms_per_10s"], t.get("synthetic_test_l2_lip_mm")
            d = t["with_transcript"]
            lines.append(
                f"| {row['variant']} | {d['closure_recall']:.3f} | {d['open_vowel_rate']:.3f} | "
                f"{d['contrast']:.3f} | {w['refused']}/{w['clips']} ({w['refused_and_equal_to_audio_only']}) | "
                f"{ms['audio_only']} / {ms['with_transcript']} / {ms['added']} | "
                + (f"{syn['audio_only']:.3f} / {syn['with_text']:.3f} |" if syn else "- |")
            )
    if any("conditions" in row for row in r["rows"]):
        names = list(next(row for row in r["rows"] if "conditions" in row)["conditions"])
        lines += [
            "",
            "The same real clips through degraded channels (fixed settings): closure recall / open-vowel "
            "rate / contrast",
            "",
            "| variant | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for row in r["rows"]:
            cs = row.get("conditions", {})
            lines.append(
                f"| {row['variant']} | "
                + " | ".join(
                    f"{cs[n]['closure_recall']:.3f} / {cs[n]['open_vowel_rate']:.2f} / {cs[n]['contrast']:.3f}"
                    if n in cs
                    else "-"
                    for n in names
                )
                + " |"
            )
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
