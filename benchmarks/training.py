"""Timing probes for sizing the reference configuration (`python -m model.bench`).

* train step: one autoregressive training step (augmentation + collate + forward + backward +
  Adam) on a batch of `batch` random sequences of `seconds` s, V vertices;
* adaptation: `adapt_profile` with 4 reference clips of ~4 s on a freshly trained tiny run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def bench_train_step(batch=4, seconds=4.0, V=468, n_styles=16, threads=2, steps=8, augment=True) -> dict:
    from imitator.model.augment import AugmentConfig, SpecAugment, augment_example
    from imitator.model.config import ModelConfig
    from imitator.model.data import collate
    from imitator.model.imitator import Imitator
    from imitator.model.losses import imitator_loss

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = Imitator(ModelConfig(encoder="mel", num_vertices=V, n_styles=n_styles)).train()
    if augment:
        model.audio_encoder.spec_augment = SpecAugment()
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    T = int(seconds * 30)
    exs = [
        {
            "audio": (rng.standard_normal(int(T * 16000 / 30)) * 0.1).astype(np.float32),
            "vertices": rng.standard_normal((T, V, 3)).astype(np.float32) * 1e-3,
            "template": np.zeros((V, 3), np.float32),
            "lip_weights": np.zeros(T, np.float32),
            "phones": np.zeros(T, np.int64),
            "style": i % n_styles,
        }
        for i in range(batch)
    ]
    times, parts = [], []
    for s in range(steps + 2):
        t0 = time.perf_counter()
        items = [augment_example(e, rng, AugmentConfig()) if augment else e for e in exs]
        b = collate(items)
        t1 = time.perf_counter()
        out = model.forward_autoregressive(
            b["audio"], b["num_frames"], b["style"], b["template"], audio_lengths=b["audio_lengths"]
        )
        loss = imitator_loss(out["vertices"], b["vertices"], b["mask"], b["lip_weights"], scale=1000.0)["total"]
        loss = loss + 0.1 * torch.nn.functional.cross_entropy(out["phone_logits"].flatten(0, 1), b["phones"].flatten())
        t2 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        opt.step()
        t3 = time.perf_counter()
        if s >= 2:
            times.append(t3 - t0)
            parts.append((t1 - t0, t2 - t1, t3 - t2))
    p = np.median(np.array(parts), 0)
    return {
        "batch": batch,
        "seconds": seconds,
        "V": V,
        "threads": threads,
        "params": model.num_parameters(),
        "step_s_median": float(np.median(times)),
        "step_s_min": float(np.min(times)),
        "data_aug_s": float(p[0]),
        "forward_s": float(p[1]),
        "backward_adam_s": float(p[2]),
    }


def bench_adapt(V=468, threads=2) -> dict:
    from harness.fake_corpus import make_fake_corpus
    from imitator.model.adapt import adapt_profile, load_reference
    from imitator.model.config import AdaptConfig, TrainConfig
    from imitator.model.train import train

    d = Path(tempfile.mkdtemp())
    corpus = make_fake_corpus(
        d / "c", n_train=3, n_val=1, n_test=1, seqs_per_speaker=4, num_vertices=V, seconds=(3.5, 4.5)
    )
    train(corpus, d / "run", TrainConfig(epochs=2, minutes=2, threads=threads), progress=False, log=lambda *a: None)
    refs = sorted(p for p in (corpus / "test0").glob("seq*.npz") if ".labels" not in p.name)
    clips = [load_reference(p) for p in refs]
    t = time.perf_counter()
    adapt_profile(d / "run", clips, d / "prof", config=AdaptConfig(threads=threads))
    info = json.loads((d / "prof" / "profile.json").read_text())
    return {
        "V": V,
        "threads": threads,
        "wall_s": time.perf_counter() - t,
        "seconds_of_reference": info["seconds"],
        "timings": info["timings"],
        "losses": {k: info["losses"][k]["holdout"] for k in ("generic", "stage1", "stage2")},
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--V", type=int, default=468)
    ap.add_argument("--what", default="train,adapt")
    a = ap.parse_args()
    if "train" in a.what:
        print(json.dumps(bench_train_step(V=a.V, threads=a.threads)))
        print(json.dumps(bench_train_step(V=a.V, threads=a.threads, augment=False)))
    if "adapt" in a.what:
        print(json.dumps(bench_adapt(V=a.V, threads=a.threads)))
