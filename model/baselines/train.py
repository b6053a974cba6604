"""Training of the baselines (`imitator train-baseline faceformer|voca CORPUS --out RUN`).

Same recipe as model/train.py wherever the method allows, so comparisons measure the decoders:
the same audio-encoder type (`build_audio_encoder`; the shipped frozen Whisper + adapter by default) with
the same auxiliary phone cross-entropy (`w_phone`, an encoder-level aid, not part of the motion loss), the
same corpus batching (length-bucketed, masked, batch 4), the same augmentation, Adam with the same
lr / cosine-decay options, gradient clipping, wall-clock budget across resumes, validation with the
best-fitting training style per val sequence (`val_recon`, mm^2) and the best checkpoint by it.

With the Whisper encoder, training reads the corpus's feature cache (model/features.py, built first if
missing, the one `imitator features` and `imitator train` use) exactly as model/train.py does: every
epoch draws one of each sequence's cached channel variants (`augment`; `feature_variants`), validation
reads the clean one, and only the adapter runs, so the frozen encoder is never built while training.
With the mel encoder (`ModelConfig(encoder="mel")`, the mel-era rows) the waveform is augmented per
batch and SpecAugment runs on the mel, as before.

Motion losses (errors in mm, `loss_scale` 1000):
  * faceformer: MSE only (FaceFormer's loss); trained autoregressively through the KV-cached loop.
  * voca: MSE + 10 x velocity (VOCA's position 1.0 / velocity 10.0 weights).
No lip-closure loss for either (it is Imitator's contribution).

Run directory: config.json ("kind", "model", "baseline", "train", "styles", "num_parameters", ...),
topology.npz, best.pt, last.pt (with optimizer state, for --resume), train_log.jsonl.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from imitator.constants import FPS, SAMPLE_RATE
from imitator.corpus.phones import PHONES
from imitator.model.baselines import build_baseline, decode_styles
from imitator.model.baselines.config import BaselineConfig
from imitator.model.config import ModelConfig, TrainConfig
from imitator.model.data import collate
from imitator.model.losses import imitator_loss
from imitator.model.train import phone_loss, prepare_optimizer, run_epochs, training_data, validation_examples

DEFAULT_W_VEL = {"faceformer": 0.0, "voca": 10.0}


def frame_mask(audio_lengths: torch.Tensor, T: int, sr: int, fps: int) -> torch.Tensor:
    valid = torch.round(audio_lengths.to(torch.float32) * fps / sr).long()
    return torch.arange(T)[None, :] < valid[:, None]


@torch.no_grad()
def evaluate_baseline(
    model,
    examples,
    batch_size: int = 4,
    scale: float = 1000.0,
    own_style: bool = False,
    sr: int = SAMPLE_RATE,
    fps: int = FPS,
) -> dict:
    """Reconstruction MSE (mm^2) per sequence with the best-fitting training style (or its own style).
    The encoder runs once per batch (on the cached clean features when the examples carry them); all styles
    are decoded together (`decode_styles`)."""
    model.eval()
    best, chosen = [], []
    for s in range(0, len(examples), batch_size):
        part = examples[s : s + batch_size]
        b = collate([e.as_dict() for e in part], sr, fps)
        feats = model.features(
            b["audio"], b["num_frames"], b["audio_lengths"], b.get("features"), b.get("feature_lengths")
        )
        fm = frame_mask(b["audio_lengths"], b["num_frames"], sr, fps)
        m = b["mask"].float()
        if own_style:
            y = model.decode(feats, b["style"], b["template"], fm).unsqueeze(0)  # (1,B,T,V,3)
        else:
            y = decode_styles(model, feats, b["template"], range(model.n_styles), fm)  # (K,B,T,V,3)
        err = (((y - b["vertices"].unsqueeze(0)) * scale) ** 2).mean(dim=(3, 4))  # (K,B,T)
        errs = (err * m).sum(2) / m.sum(1)  # (K,B)
        v, k = errs.min(0)
        best += v.tolist()
        chosen += k.tolist()
    return {"val_recon": float(np.mean(best)), "val_styles": chosen, "n_val": len(best)}


def train_baseline(
    kind: str,
    corpus: Path,
    out: Path,
    cfg: TrainConfig | None = None,
    model_cfg: ModelConfig | None = None,
    baseline_cfg: BaselineConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    log=print,
    w_vel: float | None = None,
) -> dict:
    corpus, out = Path(corpus), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig.from_dict(cfg.to_dict()) if cfg is not None else TrainConfig()  # a copy: fields are overridden
    ckpt = None
    if resume and (out / "last.pt").exists():
        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        meta = json.loads((out / "config.json").read_text())
        if meta.get("kind") != kind:
            raise ValueError(f"{out} holds a {meta.get('kind')!r} run, not {kind!r}")
        model_cfg = ModelConfig.from_dict(meta["model"])
        baseline_cfg = BaselineConfig.from_dict(meta["baseline"])
        saved = TrainConfig.from_dict(meta["train"])
        saved.minutes, saved.epochs, saved.threads = cfg.minutes, cfg.epochs, cfg.threads
        cfg = saved
    else:
        cfg.use_lip_loss, cfg.w_lip = False, 0.0
        cfg.w_vel = DEFAULT_W_VEL[kind] if w_vel is None else float(w_vel)
    baseline_cfg = baseline_cfg or BaselineConfig(kind)
    baseline_cfg.kind = kind
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed if ckpt is None else cfg.seed + 1000 + int(ckpt["epoch"]))

    data, model_cfg = training_data(corpus, model_cfg, cfg, log)
    model = build_baseline(model_cfg, baseline_cfg)
    opt, aug, counters = prepare_optimizer(model, cfg, ckpt, out, log)

    data.topology.save(out / "topology.npz")
    meta = {
        "kind": kind,
        "model": model_cfg.to_dict(),
        "baseline": baseline_cfg.to_dict(),
        "train": cfg.to_dict(),
        "styles": data.style_names,
        "phones": PHONES,
        "corpus": str(corpus),
        "topology": data.topology.name,
        "fps": data.fps,
        "sample_rate": data.sample_rate,
        "num_parameters": model.num_parameters(),
    }
    (out / "config.json").write_text(json.dumps(meta, indent=2))

    train_ex, val_ex, own_style = validation_examples(data, cfg, log)

    def compute_loss(model, b):
        out_d = model(
            b["audio"],
            b["num_frames"],
            b["style"],
            b["template"],
            audio_lengths=b["audio_lengths"],
            features=b.get("features"),
            feature_lengths=b.get("feature_lengths"),
        )
        losses = imitator_loss(
            out_d["vertices"], b["vertices"], b["mask"], None, cfg.w_mse, cfg.w_vel, 0.0, cfg.loss_scale
        )
        total = losses.pop("total")
        losses.pop("lip")
        phone = phone_loss(out_d, b, cfg)
        if phone is not None:
            losses["phone"] = phone
            total = total + cfg.w_phone * phone
        losses["total"] = total  # logged as train_total: including the phone term
        return total, losses

    return run_epochs(
        model,
        opt,
        aug,
        cfg,
        data,
        train_ex,
        val_ex,
        own_style,
        rng,
        out,
        counters,
        compute_loss,
        evaluate_baseline,
        dict(
            kind=kind,
            model_config=model_cfg.to_dict(),
            baseline_config=baseline_cfg.to_dict(),
            train_config=cfg.to_dict(),
            styles=data.style_names,
        ),
        progress,
        log,
        name=kind,
    )
