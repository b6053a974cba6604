"""`imitator synth`: the synthetic talking-face corpus (VOCASET-like, made here).

Audio comes from real synthesisers with exact phone timings (corpus/tts); motion comes
from the articulatory rig (face/rig.py) driven by Cohen-Massaro coarticulation
(corpus/visemes.py) in a per-speaker speaking style, on a per-speaker identity template
(corpus/style.py). Nothing here is captured from a real face: it is synthetic, and the
manifest says so.

Splits: test speakers use only the festival family, which no training speaker uses
(unheard synthesiser and unheard voices); validation speakers use flite voices
(kal, kal16, slt) that training never uses and held-out Kokoro voices; training uses espeak-ng,
flite awb/rms and 24 Kokoro neural voices. Training sequences are spoken at rates drawn
log-uniformly from 0.6x-1.5x through each synthesiser's own rate control, so phone timings stay
exact. Kokoro's phone times come from pocketsphinx forced alignment (corpus/tts/kokoro.py).
"""

from __future__ import annotations

import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imitator.corpus import format as cf
from imitator.corpus.config import SynthConfig
from imitator.corpus.sentences import generate_sentences
from imitator.corpus.style import SpeakingStyle, animate, identity_template, sample_identity, sample_style
from imitator.corpus.tts.synthesize import synthesize
from imitator.corpus.tts.voice import Voice
from imitator.face.rig import Rig
from imitator.face.topology import default_topology

TRAIN_ESPEAK = [
    "en-us+m3",
    "en-us+f2",
    "en+m1",
    "en+f3",
    "en-gb-scotland+m2",
    "en-gb-x-rp+f4",
    "en-029+m4",
    "en-us-nyc+f1",
    "en-gb-x-gbclan+m5",
    "en+f5",
    "en-us+m6",
    "en-gb-x-gbcwmd+f2",
]
TRAIN_FLITE = ["awb", "rms"]
VAL_VOICES = [("flite", "kal"), ("flite", "slt"), ("flite", "kal16"), ("espeak", "en-us+m7")]
TEST_FESTIVAL = ["kal_diphone", "cmu_us_slt_arctic_hts"]
# Kokoro's 28 English voices (npm kokoro-js 1.2.1); four are held out for validation, one of each group.
KOKORO_VAL = ["af_nicole", "am_puck", "bf_lily", "bm_lewis"]
KOKORO_TRAIN = [
    "af_alloy",
    "am_adam",
    "bf_alice",
    "bm_daniel",
    "af_aoede",
    "am_echo",
    "bf_emma",
    "bm_fable",
    "af_bella",
    "am_eric",
    "bf_isabella",
    "bm_george",
    "af_heart",
    "am_fenrir",
    "af_jessica",
    "am_liam",
    "af_kore",
    "am_michael",
    "af_nova",
    "am_onyx",
    "af_river",
    "am_santa",
    "af_sarah",
    "af_sky",
]


def split_counts(n: int) -> tuple[int, int, int]:
    """(train, val, test) ~ 2/3, 1/6, 1/6; at least one train and one test speaker."""
    if n < 2:
        raise ValueError("need at least 2 speakers (one train, one test)")
    n_test = max(1, round(n / 6))
    n_val = round(n / 6) if n >= 4 else 0
    return n - n_test - n_val, n_val, n_test


def assign_voices(n: int, rng: np.random.Generator) -> list[tuple[Voice, str]]:
    n_train, n_val, n_test = split_counts(n)

    def vary(family: str, name: str) -> Voice:
        return Voice(family, name, rate=float(rng.choice([0.9, 1.0, 1.1])), pitch=float(rng.choice([-2.0, 0.0, 2.0])))

    train_pool = []
    for i in range(max(len(TRAIN_ESPEAK), n_train)):  # interleave families so small corpora get both
        train_pool.append(("espeak", TRAIN_ESPEAK[i % len(TRAIN_ESPEAK)]))
        train_pool.append(("flite", TRAIN_FLITE[i % len(TRAIN_FLITE)]))
    out = [(vary(*train_pool[i]), "train") for i in range(n_train)]
    out += [(vary(*VAL_VOICES[i % len(VAL_VOICES)]), "val") for i in range(n_val)]
    out += [(vary("festival", TEST_FESTIVAL[i % len(TEST_FESTIVAL)]), "test") for i in range(n_test)]
    return out


@dataclass
class _Job:
    speaker: str
    name: str
    text: str
    voice: Voice
    style: SpeakingStyle
    template: np.ndarray
    out_root: Path


_WORKER_RIG: Rig | None = None


def _init_worker(template: np.ndarray) -> None:
    global _WORKER_RIG  # one rig per worker process (its fields take a moment to build)
    _WORKER_RIG = Rig(template)


def _run_job(job: _Job) -> tuple[str, str, float]:
    utt = synthesize(job.text, job.voice)
    num_frames = int(round(utt.duration * cf.FPS))
    verts = animate(_WORKER_RIG, job.template, utt.phones, utt.phone_times, num_frames, cf.FPS, job.style)
    cf.write_sequence(
        job.out_root,
        cf.Sequence(
            speaker=job.speaker,
            name=job.name,
            vertices=verts,
            template=job.template,
            audio=utt.audio,
            phones=np.asarray(utt.phones),
            phone_times=utt.phone_times,
            text=job.text,
            voice=job.voice.id,
            timing=utt.timing,
        ),
    )
    return job.speaker, job.name, utt.duration


def kokoro_voices(n_train: int, n_val: int) -> list[tuple[Voice, str]]:
    """Kokoro speakers: training voices in turn, then held-out voices for validation (base rate, no pitch
    shift: 28 distinct neural voices need no DSP variation)."""
    return [(Voice("kokoro", KOKORO_TRAIN[i % len(KOKORO_TRAIN)]), "train") for i in range(n_train)] + [
        (Voice("kokoro", KOKORO_VAL[i % len(KOKORO_VAL)]), "val") for i in range(n_val)
    ]


def generate_corpus(cfg: SynthConfig) -> cf.Manifest:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    t_start = time.time()
    rng = np.random.default_rng(cfg.seed)
    extra_rng = np.random.default_rng([cfg.seed, 1])  # Kokoro speakers: the base speakers' draws stay as they were
    rate_rng = np.random.default_rng([cfg.seed, 2])  # per-sequence training rates, likewise
    topo = default_topology()
    voices = [(v, s, rng) for v, s in assign_voices(cfg.speakers, rng)]
    voices += [(v, s, extra_rng) for v, s in kokoro_voices(cfg.kokoro_speakers, cfg.kokoro_val_speakers)]
    # generate_sentences is prefix-stable, so the base speakers get the sentences they get without Kokoro
    sentences = generate_sentences(len(voices) * cfg.sequences, seed=cfg.seed)
    lo, hi = (float(r) for r in cfg.train_rate_range)
    speakers, jobs = [], []
    for i, (voice, split, draw) in enumerate(voices):
        sid = f"{split}_{i:02d}_{voice.family}"
        style, ident = sample_style(draw), sample_identity(draw)
        template = identity_template(topo.template, ident)
        speakers.append(
            cf.SpeakerInfo(
                id=sid, voice=voice.id, split=split, extra={"style": style.to_json(), "identity": ident.to_json()}
            )
        )
        for j in range(cfg.sequences):
            v = voice
            if split == "train" and (lo, hi) != (1.0, 1.0):
                v = Voice(
                    voice.family,
                    voice.name,
                    rate=float(np.exp(rate_rng.uniform(np.log(lo), np.log(hi)))),
                    pitch=voice.pitch,
                )
            jobs.append(_Job(sid, f"seq{j:03d}", sentences[i * cfg.sequences + j], v, style, template, cfg.out))
    cf.write_topology(cfg.out, topo)
    total_s = 0.0
    ctx = mp.get_context("fork")
    with (
        Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()) as bar,
        ctx.Pool(max(1, cfg.workers), initializer=_init_worker, initargs=(topo.template,)) as pool,
    ):
        task = bar.add_task("synth", total=len(jobs))
        for _, _, dur in pool.imap_unordered(_run_job, jobs, chunksize=2):
            total_s += dur
            bar.advance(task)
    manifest = cf.Manifest(
        fps=cfg.fps,
        topology=topo.name,
        speakers=speakers,
        synthetic=True,
        extra={
            "seed": cfg.seed,
            "sequences_per_speaker": cfg.sequences,
            "audio_seconds": round(total_s, 1),
            "kokoro_speakers": cfg.kokoro_speakers,
            "kokoro_val_speakers": cfg.kokoro_val_speakers,
            "train_rate_range": list(cfg.train_rate_range),
            "generation_seconds": round(time.time() - t_start, 1),
            "note": "Synthetic: TTS audio and rig-generated motion; no real face capture.",
        },
    )
    cf.write_manifest(cfg.out, manifest)
    print(
        f"wrote {len(jobs)} sequences ({total_s / 60:.1f} min of speech) for {len(speakers)} speakers "
        f"to {cfg.out} in {time.time() - t_start:.1f} s"
    )
    return manifest
