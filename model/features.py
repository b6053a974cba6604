"""Frozen-encoder features, computed once per corpus and kept on disk (`imitator features CORPUS`).

The Whisper encoder is frozen, so its output for a clip never changes during training: it is computed
once, here, for every sequence of the corpus and for `variants` channel-augmented copies of its audio
(codecs, telephone band, reverb, noise, gain: model/augment.py), and training reads the cache. Each
epoch draws one variant per sequence (validation uses the clean one). This is what makes training with
a 8 M-parameter frozen encoder cheap on 2 cores.

    CORPUS/.features/<key>/meta.json               what the cache holds and how it was made
    CORPUS/.features/<key>/<speaker>/<seq>.npy      (1 + variants, N, 384) float16; [0] = clean audio

`key` hashes everything the features depend on (the pinned Whisper weights, the number of variants, the seed,
the channel preset's configuration: `model.augment.channel_preset`), so a changed recipe gets a new cache instead
of stale features.
Audio is first fitted to the sequence's motion length (model.data.fit_audio) so frames line up.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from imitator.corpus import format as cf

CACHE_DIR = ".features"
FORMAT_VERSION = 1
POOL_CLIPS = 24  # other utterances the babble noise is mixed from


def cache_key(variants: int, seed: int, channel: str = "default") -> tuple[str, dict]:
    from imitator.model.augment import channel_preset
    from imitator.model.whisper import WEIGHTS_SHA256

    recipe = {
        "format": FORMAT_VERSION,
        "encoder": "whisper-tiny.en",
        "weights_sha256": WEIGHTS_SHA256,
        "variants": int(variants),
        "seed": int(seed),
        "channel": dataclasses.asdict(channel_preset(channel)),
    }
    if channel == "default":  # its key stays what it was before presets existed: these stages are off in it
        for name in ("p_device", "p_narrowband", "narrowband_rates"):
            recipe["channel"].pop(name)
    else:
        recipe["channel_preset"] = channel
    key = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]
    return key, recipe


def cache_dir(corpus: Path, variants: int, seed: int, channel: str = "default") -> Path:
    return Path(corpus) / CACHE_DIR / cache_key(variants, seed, channel)[0]


def load(directory: Path, speaker: str, name: str) -> np.ndarray:
    return np.load(Path(directory) / speaker / f"{name}.npy", mmap_mode="r")


# ----------------------------------------------------------------------------- building

_WORKER: dict = {}


def _init_worker(threads: int, pool: list[np.ndarray]) -> None:
    import torch

    from imitator.model.whisper import WhisperEncoder

    torch.set_num_threads(threads)
    _WORKER.update(encoder=WhisperEncoder.from_ct2(), pool=pool)


def _encode(job: tuple) -> tuple[str, str, int]:
    import torch

    from imitator.model.augment import channel_augment, channel_preset
    from imitator.model.data import fit_audio
    from imitator.runtime.whisper_mel import log_mel

    corpus, out, speaker, name, variants, seed, channel = job
    cfg = channel_preset(channel)
    seq = cf.read_sequence(corpus, speaker, name)
    audio = fit_audio(seq.audio, seq.num_frames)
    rng = np.random.default_rng([seed, *(ord(c) for c in f"{speaker}/{name}")])
    clips = [audio] + [channel_augment(audio, rng, cfg, babble_pool=_WORKER["pool"]) for _ in range(variants)]
    with torch.no_grad():
        feats = [_WORKER["encoder"].encode(torch.from_numpy(log_mel(c))[None])[0].numpy() for c in clips]
    arr = np.stack(feats).astype(np.float16)
    path = Path(out) / speaker / f"{name}.npy"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{name}.{os.getpid()}.tmp.npy")  # two builders of one cache never share a temp file
    np.save(tmp, arr)
    tmp.replace(path)
    return speaker, name, arr.shape[1]


def _babble_pool(corpus: Path, n: int, seed: int) -> list[np.ndarray]:
    """A few training utterances for babble noise (other voices of the same corpus, never the clip's own)."""
    manifest = cf.read_manifest(corpus)
    names = [(s.id, n_) for s in manifest.speakers_in("train") for n_ in cf.sequence_names(corpus, s.id)]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(names), size=min(n, len(names)), replace=False) if names else []
    return [cf.read_sequence(corpus, *names[i]).audio for i in pick]


def build(
    corpus: Path,
    variants: int = 3,
    seed: int = 0,
    workers: int = 2,
    channel: str = "default",
    threads: int = 1,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> Path:
    """Compute (or complete) the cache for every sequence of every split. Returns its directory."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    corpus = Path(corpus)
    key, recipe = cache_key(variants, seed, channel)
    out = corpus / CACHE_DIR / key
    out.mkdir(parents=True, exist_ok=True)
    manifest = cf.read_manifest(corpus)
    todo = [
        (str(corpus), str(out), s.id, n, variants, seed, channel)
        for s in manifest.speakers
        for n in cf.sequence_names(corpus, s.id)
        if not (out / s.id / f"{n}.npy").exists()
    ]
    meta_path = out / "meta.json"
    if not todo and meta_path.exists():
        return out
    t0 = time.time()
    log(f"caching Whisper features of {len(todo)} sequences x {1 + variants} channel variants in {out}")
    pool = _babble_pool(corpus, POOL_CLIPS, seed)
    ctx = mp.get_context("fork")
    with (
        Progress(
            TextColumn("features"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), disable=not progress
        ) as bar,
        ctx.Pool(max(1, workers), initializer=_init_worker, initargs=(threads, pool)) as procs,
    ):
        task = bar.add_task("features", total=len(todo))
        for _ in procs.imap_unordered(_encode, todo, chunksize=4):
            bar.advance(task)
    meta = {
        **recipe,
        "corpus": str(corpus),
        "sequences": sum(1 for p in out.glob("*/*.npy") if not p.name.endswith(".tmp.npy")),
        "seconds": round(time.time() - t0, 1),
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    meta_path.write_text(json.dumps(meta, indent=2))
    log(f"feature cache ready: {meta['sequences']} sequences in {meta['seconds']} s")
    return out
