"""Training of the baselines (`imitator train-baseline faceformer|voca CORPUS --out RUN`).

Same recipe as model/train.py wherever the method allows, so comparisons measure the decoders:
the same audio-encoder type (`build_audio_encoder`, mel by default) with the same auxiliary phone
cross-entropy (`w_phone`, an encoder-level aid, not part of the motion loss), the same corpus
batching (length-bucketed, masked, batch 4), waveform augmentation + SpecAugment, Adam with the same
lr / cosine-decay options, gradient clipping, wall-clock budget across resumes, validation with the
best-fitting training style per val sequence (`val_recon`, mm^2) and the best checkpoint by it.

Motion losses (errors in mm, `loss_scale` 1000):
  * faceformer: MSE only (FaceFormer's loss); trained autoregressively through the KV-cached loop.
  * voca: MSE + 10 x velocity (VOCA's position 1.0 / velocity 10.0 weights).
No lip-closure loss for either (it is Imitator's contribution).

Run directory: config.json ("kind", "model", "baseline", "train", "styles", "num_parameters", ...),
topology.npz, best.pt, last.pt (with optimizer state, for --resume), train_log.jsonl.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from model.augment import augment_example
from model.baselines import build_baseline, decode_styles
from model.baselines.config import BaselineConfig
from model.config import ModelConfig, TrainConfig
from model.data import CorpusData, batch_indices, collate, random_crop
from model.losses import imitator_loss
from model.phones import IGNORE, PHONES
from model.train import _progress, _save, optimizer_step, prepare_optimizer

DEFAULT_W_VEL = {"faceformer": 0.0, "voca": 10.0}


def frame_mask(audio_lengths: torch.Tensor, T: int, sr: int, fps: int) -> torch.Tensor:
    valid = torch.round(audio_lengths.to(torch.float32) * fps / sr).long()
    return torch.arange(T)[None, :] < valid[:, None]


@torch.no_grad()
def evaluate_baseline(model, examples, batch_size: int = 4, scale: float = 1000.0, own_style: bool = False,
                      sr: int = 16000, fps: int = 30) -> dict:
    """Reconstruction MSE (mm^2) per sequence with the best-fitting training style (or its own style).
    The encoder runs once per batch; all styles are decoded together (`decode_styles`)."""
    model.eval()
    best, chosen = [], []
    for s in range(0, len(examples), batch_size):
        part = examples[s:s + batch_size]
        b = collate([e.as_dict() for e in part], sr, fps)
        feats = model.features(b["audio"], b["num_frames"], b["audio_lengths"])
        fm = frame_mask(b["audio_lengths"], b["num_frames"], sr, fps)
        m = b["mask"].float()
        if own_style:
            y = model.decode(feats, b["style"], b["template"], fm).unsqueeze(0)        # (1,B,T,V,3)
        else:
            y = decode_styles(model, feats, b["template"], range(model.n_styles), fm)   # (K,B,T,V,3)
        err = (((y - b["vertices"].unsqueeze(0)) * scale) ** 2).mean(dim=(3, 4))       # (K,B,T)
        errs = (err * m).sum(2) / m.sum(1)                                              # (K,B)
        v, k = errs.min(0)
        best += v.tolist()
        chosen += k.tolist()
    return {"val_recon": float(np.mean(best)), "val_styles": chosen, "n_val": len(best)}


def train_baseline(kind: str, corpus: Path, out: Path, cfg: TrainConfig | None = None,
                   model_cfg: ModelConfig | None = None, baseline_cfg: BaselineConfig | None = None,
                   resume: bool = False, progress: bool = True, log=print, w_vel: float | None = None) -> dict:
    corpus, out = Path(corpus), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig.from_dict(cfg.to_dict()) if cfg is not None else TrainConfig()   # a copy: fields are overridden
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

    data = CorpusData(corpus, splits=("train", "val"))
    if not data.examples["train"]:
        raise ValueError(f"{corpus} has no training sequences")
    model_cfg = model_cfg or ModelConfig()
    model_cfg.num_vertices, model_cfg.n_styles = data.num_vertices, data.n_styles
    model_cfg.fps, model_cfg.sample_rate = data.fps, data.sample_rate
    model = build_baseline(model_cfg, baseline_cfg)
    opt, aug, (epoch, step, elapsed, best_val, best_epoch) = prepare_optimizer(model, cfg, ckpt, out, log)

    data.topology.save(out / "topology.npz")
    meta = {"kind": kind, "model": model_cfg.to_dict(), "baseline": baseline_cfg.to_dict(), "train": cfg.to_dict(),
            "styles": data.style_names, "phones": PHONES, "corpus": str(corpus), "topology": data.topology.name,
            "fps": data.fps, "sample_rate": data.sample_rate, "num_parameters": model.num_parameters()}
    (out / "config.json").write_text(json.dumps(meta, indent=2))

    train_ex, val_ex = data.examples["train"], data.examples["val"]
    if cfg.val_max_sequences > 0:
        val_ex = val_ex[:cfg.val_max_sequences]
    own_style = not val_ex
    if own_style:
        log("no val speakers: validating on training sequences with their own styles")
        val_ex = train_ex[:max(1, cfg.val_max_sequences or 16)]
    budget = cfg.minutes * 60.0
    lengths = [e.num_frames for e in train_ex]
    n_batches = len(batch_indices(lengths, cfg.batch_size, np.random.default_rng(0)))
    t_start = time.time() - elapsed
    val_time = 0.0
    stop = False
    summary = {}

    def state():
        return dict(model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch, step=step,
                    elapsed_s=time.time() - t_start, best_val=best_val, best_epoch=best_epoch, kind=kind,
                    model_config=model_cfg.to_dict(), baseline_config=baseline_cfg.to_dict(),
                    train_config=cfg.to_dict(), styles=data.style_names)

    with _progress(progress) as bar:
        task = bar.add_task(kind, total=n_batches, info="")
        while epoch < cfg.epochs and not stop:
            model.train()
            bar.reset(task, total=n_batches, description=f"{kind} epoch {epoch + 1}")
            sums, n = {}, 0
            for idx in batch_indices(lengths, cfg.batch_size, rng):
                if time.time() - t_start + val_time > budget:
                    stop = True
                    break
                items = []
                for i in idx:
                    ex = random_crop(train_ex[i].as_dict(), cfg.max_frames, rng, data.sample_rate, data.fps)
                    if cfg.augment:
                        ex = augment_example(ex, rng, aug, data.sample_rate, data.fps)
                    items.append(ex)
                b = collate(items, data.sample_rate, data.fps)
                out_d = model(b["audio"], b["num_frames"], b["style"], b["template"], audio_lengths=b["audio_lengths"])
                losses = imitator_loss(out_d["vertices"], b["vertices"], b["mask"], None,
                                       cfg.w_mse, cfg.w_vel, 0.0, cfg.loss_scale)
                total = losses.pop("total")
                losses.pop("lip")
                logits = out_d["phone_logits"]
                if logits is not None and cfg.w_phone > 0 and (b["phones"] != IGNORE).any():
                    losses["phone"] = F.cross_entropy(logits.reshape(-1, logits.shape[-1]),
                                                      b["phones"].reshape(-1), ignore_index=IGNORE)
                    total = total + cfg.w_phone * losses["phone"]
                losses["total"] = total
                optimizer_step(model, opt, total, cfg, (time.time() - t_start) / budget)
                step += 1
                n += 1
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                bar.update(task, advance=1, info=f"loss {float(total.detach()):.4f}")
            if n == 0 and stop:
                break
            epoch += 1 if not stop else 0
            if stop or epoch % cfg.val_every == 0 or epoch >= cfg.epochs:
                t0 = time.time()
                ev = evaluate_baseline(model, val_ex, cfg.batch_size, cfg.loss_scale, own_style,
                                       data.sample_rate, data.fps)
                val_time = time.time() - t0
                elapsed = time.time() - t_start
                rec = {"epoch": epoch, "step": step, "elapsed_s": round(elapsed, 1), "partial_epoch": stop,
                       "val_s": round(val_time, 1), **{f"train_{k}": v / max(n, 1) for k, v in sums.items()}, **ev}
                improved = ev["val_recon"] < best_val
                if improved:
                    best_val, best_epoch = ev["val_recon"], epoch
                rec["best_val"] = best_val
                with open(out / "train_log.jsonl", "a") as f:
                    f.write(json.dumps(rec) + "\n")
                st = state()
                if improved:
                    _save(out / "best.pt", **st)
                _save(out / "last.pt", **st)
                (bar.console.log if progress else log)(
                    f"{kind} epoch {epoch}{' + partial (time budget)' if stop else ''}: "
                    f"train {rec.get('train_total', float('nan')):.4f}  val_recon {ev['val_recon']:.4f} mm^2 "
                    f"(best {best_val:.4f} @ {best_epoch})")
                summary = rec
    if not (out / "best.pt").exists():          # budget ended before the first validation
        ev = evaluate_baseline(model, val_ex, cfg.batch_size, cfg.loss_scale, own_style, data.sample_rate, data.fps)
        best_val, best_epoch = ev["val_recon"], epoch
        st = state()
        _save(out / "best.pt", **st)
        _save(out / "last.pt", **st)
    return summary
