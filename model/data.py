"""Corpus loading and batching for training.

Reads a corpus written by `corpus.format` (manifest splits; styles = one-hot over the *train*
speakers in manifest order), caches every sequence's audio, vertices, template, lip weights
and frame-level phone labels in memory, and builds padded batches with masks.

Alignment: each sequence's audio is trimmed / zero-padded to exactly round(T * 16000 / 30)
samples, so after padding a batch to the longest sequence every item keeps the same
samples-per-frame ratio and the encoder's resampling to T_max frames stays aligned.
Batches are length-bucketed (sorted within random chunks) to keep padding small.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from imitator.constants import FPS, SAMPLE_RATE
from imitator.corpus import format as cf
from imitator.corpus.phones import IGNORE, frame_phones
from imitator.model.features import load as load_features


@dataclass
class Example:
    speaker: str
    name: str
    style: int  # index among the training speakers; -1 for val/test speakers
    audio: np.ndarray  # (S,) float32, S = round(T * sr / fps)
    vertices: np.ndarray  # (T,V,3) float32 m
    template: np.ndarray  # (V,3)
    lip_weights: np.ndarray  # (T,) float32 (zeros when the sequence has no labels)
    phones: np.ndarray  # (T,) int64 phone ids, IGNORE where unknown
    has_labels: bool
    features: np.ndarray | None = None  # (1 + variants, N, 384) cached frozen-encoder features (model/features.py)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    def as_dict(self, variant: int = 0) -> dict:
        """The example as collate's input; with cached features, those of channel variant `variant` (0: clean)."""
        d = {
            "audio": self.audio,
            "vertices": self.vertices,
            "template": self.template,
            "lip_weights": self.lip_weights,
            "phones": self.phones,
            "style": self.style,
        }
        if self.features is not None:
            d["features"] = np.asarray(self.features[variant], np.float32)
        return d

    @property
    def variants(self) -> int:
        return 0 if self.features is None else int(self.features.shape[0]) - 1


def fit_audio(audio: np.ndarray, num_frames: int, sr: int = SAMPLE_RATE, fps: int = FPS) -> np.ndarray:
    n = int(round(num_frames * sr / fps))
    audio = np.asarray(audio, np.float32)[:n]
    return np.pad(audio, (0, n - len(audio))) if len(audio) < n else audio


class CorpusData:
    def __init__(self, root, splits=("train", "val", "test"), features_dir=None, exclude_families=()):
        """features_dir: a model/features.py cache; its features ride along with every example.
        exclude_families: synthesiser families (the voice id's prefix) whose speakers are left out."""
        self.root = root
        self.manifest = cf.read_manifest(root)
        self.topology = cf.read_topology(root)
        self.fps, self.sample_rate = self.manifest.fps, self.manifest.sample_rate
        if exclude_families:
            self.manifest.speakers = [
                s for s in self.manifest.speakers if s.voice.split(":", 1)[0] not in set(exclude_families)
            ]
        self.style_names = [s.id for s in self.manifest.speakers_in("train")]
        style_of = {n: i for i, n in enumerate(self.style_names)}
        self.examples: dict[str, list[Example]] = {s: [] for s in splits}
        for spk in self.manifest.speakers:
            if spk.split not in self.examples:
                continue
            for name in cf.sequence_names(root, spk.id):
                seq = cf.read_sequence(root, spk.id, name)
                T = seq.num_frames
                w = seq.lip_weights if seq.lip_weights is not None else np.zeros(T, np.float32)
                w = np.asarray(w, np.float32)[:T]
                w = np.pad(w, (0, T - len(w)))
                self.examples[spk.split].append(
                    Example(
                        speaker=spk.id,
                        name=name,
                        style=style_of.get(spk.id, -1),
                        audio=fit_audio(seq.audio, T, self.sample_rate, self.fps),
                        vertices=seq.vertices.astype(np.float32),
                        template=seq.template.astype(np.float32),
                        lip_weights=w,
                        phones=frame_phones(seq.phones, seq.phone_times, T, self.fps),
                        has_labels=seq.lip_weights is not None,
                        features=None if features_dir is None else load_features(features_dir, spk.id, name),
                    )
                )

    @property
    def n_styles(self) -> int:
        return len(self.style_names)

    @property
    def num_vertices(self) -> int:
        return self.topology.num_vertices


def random_crop(ex: dict, max_frames: int, rng: np.random.Generator, sr=SAMPLE_RATE, fps=FPS) -> dict:
    T = ex["vertices"].shape[0]
    if max_frames <= 0 or T <= max_frames:
        return ex
    if "features" in ex:
        raise ValueError("max_frames crops need the waveform: cached encoder features cannot be cropped exactly")
    a = int(rng.integers(0, T - max_frames + 1))
    ex = dict(ex)
    for k in ("vertices", "lip_weights", "phones"):
        ex[k] = ex[k][a : a + max_frames]
    s0 = int(round(a * sr / fps))
    ex["audio"] = fit_audio(ex["audio"][s0:], max_frames, sr, fps)
    return ex


def collate(items: list[dict], sr: int = SAMPLE_RATE, fps: int = FPS) -> dict:
    """Pad a list of example dicts into a batch of tensors with masks."""
    B = len(items)
    T = max(it["vertices"].shape[0] for it in items)
    V = items[0]["vertices"].shape[1]
    S = int(round(T * sr / fps))
    audio = np.zeros((B, S), np.float32)
    verts = np.zeros((B, T, V, 3), np.float32)
    mask = np.zeros((B, T), bool)
    lipw = np.zeros((B, T), np.float32)
    phones = np.full((B, T), IGNORE, np.int64)
    lengths = np.zeros(B, np.int64)
    for i, it in enumerate(items):
        t = it["vertices"].shape[0]
        a = fit_audio(it["audio"], t, sr, fps)
        audio[i, : len(a)] = a
        lengths[i] = len(a)
        verts[i, :t] = it["vertices"]
        verts[i, t:] = it["template"]
        mask[i, :t] = True
        lipw[i, :t] = it["lip_weights"]
        phones[i, :t] = it["phones"]
    extra = {}
    if all("features" in it for it in items):
        n = np.array([it["features"].shape[0] for it in items])
        feats = np.zeros((B, int(n.max()), items[0]["features"].shape[1]), np.float32)
        for i, it in enumerate(items):
            feats[i, : n[i]] = it["features"]
        extra = {"features": torch.from_numpy(feats), "feature_lengths": torch.from_numpy(n)}
    return {
        **extra,
        "audio": torch.from_numpy(audio),
        "audio_lengths": torch.from_numpy(lengths),
        "vertices": torch.from_numpy(verts),
        "mask": torch.from_numpy(mask),
        "template": torch.from_numpy(np.stack([it["template"] for it in items]).astype(np.float32)),
        "lip_weights": torch.from_numpy(lipw),
        "phones": torch.from_numpy(phones),
        "style": torch.tensor([it["style"] for it in items], dtype=torch.long),
        "num_frames": T,
    }


def batch_indices(lengths: list[int], batch_size: int, rng: np.random.Generator, chunk: int = 8) -> list[list[int]]:
    """Shuffled, length-bucketed batches: shuffle, sort inside chunks of chunk*batch_size, split, shuffle batches."""
    order = rng.permutation(len(lengths))
    span = max(1, chunk * batch_size)
    batches = []
    for s in range(0, len(order), span):
        part = sorted(order[s : s + span], key=lambda i: lengths[i])
        batches += [list(part[j : j + batch_size]) for j in range(0, len(part), batch_size)]
    rng.shuffle(batches)
    return batches
