"""Autoregressive training of the Imitator prior (`imitator train CORPUS --out RUN`).

* No teacher forcing: every step decodes the whole sequence autoregressively, feeding back the
  decoder's own outputs, with the key/value cache (O(T) instead of the reference's O(T^2)).
* Loss (model/losses.py): 1 * MSE + 10 * velocity + 5 * lip (errors in mm), plus an auxiliary
  0.1 * phone cross-entropy on the mel encoder's phone head.
* Adam, lr 1e-4 (the paper's). Batches of `batch_size` (default 4, length-bucketed and masked)
  instead of the reference's batch 1: 4x fewer optimizer steps per epoch, but one step of 4
  sequences costs far less than 4 single steps on CPU.
* Validation: val speakers have no training style, so each val sequence is scored with the
  *best-fitting training style* (visemes are style-free, so they are computed once and only the
  cheap motion decoder runs per style); `val_recon` = mean over sequences of the lowest MSE (mm^2).
  This mirrors adaptation's stage-1 initialisation. The mean-style score is logged too.
  The best checkpoint by `val_recon` is kept as RUN/best.pt.
* Time budget: `minutes` is the total across resumes (stored in the checkpoint); training stops
  when the next validation would no longer fit.
* Run directory: config.json, topology.npz, best.pt, last.pt (with optimizer state, for
  --resume), train_log.jsonl (one JSON line per validation).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from imitator.constants import FPS, SAMPLE_RATE
from imitator.corpus.phones import IGNORE, PHONES
from imitator.model.augment import AugmentConfig, SpecAugment, augment_example
from imitator.model.config import ModelConfig, TrainConfig
from imitator.model.data import CorpusData, batch_indices, collate, random_crop
from imitator.model.imitator import Imitator
from imitator.model.losses import imitator_loss


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        disable=not enabled,
    )


@torch.no_grad()
def evaluate(
    model: Imitator,
    examples,
    batch_size: int = 4,
    scale: float = 1000.0,
    own_style: bool = False,
    sr: int = SAMPLE_RATE,
    fps: int = FPS,
) -> dict:
    """Reconstruction MSE (mm^2) per sequence with the best-fitting training style (or its own style)."""
    model.eval()
    md = model.motion_decoder
    eye = torch.eye(md.n_styles)
    best, mean_style, chosen = [], [], []
    for s in range(0, len(examples), batch_size):
        part = examples[s : s + batch_size]
        b = collate([e.as_dict() for e in part], sr, fps)
        vis = model.visemes(
            b["audio"], b["num_frames"], b["audio_lengths"], b.get("features"), b.get("feature_lengths")
        )
        m = b["mask"].float()

        def per_seq(sv, *, vis=vis, b=b, m=m):
            y = md(vis, sv, b["template"])
            err = (((y - b["vertices"]) * scale) ** 2).mean(dim=(2, 3))
            return (err * m).sum(1) / m.sum(1)

        if own_style:
            errs = per_seq(md.style_vector(b["style"])).unsqueeze(1)
        else:
            errs = torch.stack([per_seq(md.style(eye[k]).expand(len(part), -1)) for k in range(md.n_styles)], 1)
        v, k = errs.min(1)
        best += v.tolist()
        chosen += k.tolist()
        mean_style += per_seq(md.style.weight.mean(1).expand(len(part), -1)).tolist()
    return {
        "val_recon": float(np.mean(best)),
        "val_recon_mean_style": float(np.mean(mean_style)),
        "val_styles": chosen,
        "n_val": len(best),
    }


def prepare_optimizer(model, cfg: TrainConfig, ckpt: dict | None, out: Path, log):
    """Adam, augmentation (SpecAugment on the encoder when it has the hook) and, on --resume, the
    model/optimizer state and counters from the checkpoint. Shared with the baselines.
    Returns (optimizer, AugmentConfig, (epoch, step, elapsed_s, best_val, best_epoch))."""
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    aug = AugmentConfig(speed_range=tuple(cfg.speed_range))
    if cfg.augment and hasattr(model.audio_encoder, "spec_augment"):
        model.audio_encoder.spec_augment = SpecAugment(aug, seed=cfg.seed)
    if ckpt is None:
        (out / "train_log.jsonl").write_text("")
        return opt, aug, (0, 0, 0.0, float("inf"), -1)
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    counters = (ckpt["epoch"], ckpt["step"], ckpt["elapsed_s"], ckpt["best_val"], ckpt["best_epoch"])
    log(f"resumed from {out / 'last.pt'}: epoch {counters[0]}, step {counters[1]}, {counters[2] / 60:.1f} min used")
    return opt, aug, counters


def optimizer_step(model, opt, total, cfg: TrainConfig, budget_fraction: float) -> None:
    """One Adam step: lr schedule (cosine decay over the wall-clock budget, which is what ends
    training, when cfg.lr_final_ratio < 1), backward, gradient clipping. Shared with the baselines."""
    if cfg.lr_final_ratio < 1.0:
        frac = min(1.0, budget_fraction)
        r = cfg.lr_final_ratio + (1 - cfg.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * frac))
        for g in opt.param_groups:
            g["lr"] = cfg.lr * r
    opt.zero_grad(set_to_none=True)
    total.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()


def _save(path: Path, **state):
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def training_data(
    corpus: Path, model_cfg: ModelConfig | None, cfg: TrainConfig | None = None, log=print
) -> tuple[CorpusData, ModelConfig]:
    """The corpus's train and val splits, and the model config completed from them (vertices, styles,
    rates). With the frozen Whisper encoder, its features are cached first (once; model/features.py).
    Shared with the baselines."""
    model_cfg = model_cfg or ModelConfig()
    features_dir = None
    if model_cfg.encoder == "whisper":
        from imitator.model import features

        cfg = cfg or TrainConfig()
        # one cache whatever `augment` says: without augmentation training reads its clean variant (0)
        features_dir = features.build(
            corpus,
            variants=cfg.feature_variants,
            seed=cfg.seed,
            workers=max(1, cfg.threads),
            channel=cfg.feature_channel,
            log=log,
        )
    data = CorpusData(
        corpus,
        splits=("train", "val"),
        features_dir=features_dir,
        exclude_families=tuple(cfg.exclude_families) if cfg is not None else (),
    )
    if not data.examples["train"]:
        raise ValueError(f"{corpus} has no training sequences")
    model_cfg.num_vertices, model_cfg.n_styles = data.num_vertices, data.n_styles
    model_cfg.fps, model_cfg.sample_rate = data.fps, data.sample_rate
    return data, model_cfg


def validation_examples(data: CorpusData, cfg: TrainConfig, log) -> tuple[list, list, bool]:
    """(train examples, validation examples, own_style). Without val speakers the training sequences
    are validated with their own styles. Shared with the baselines."""
    train_ex, val_ex = data.examples["train"], data.examples["val"]
    if cfg.val_max_sequences > 0:
        val_ex = val_ex[: cfg.val_max_sequences]
    own_style = not val_ex
    if own_style:
        log("no val speakers: validating on training sequences with their own styles")
        val_ex = train_ex[: max(1, cfg.val_max_sequences or 16)]
    return train_ex, val_ex, own_style


def phone_loss(out_d: dict, batch: dict, cfg: TrainConfig):
    """The auxiliary phone cross-entropy on the encoder's phone head, or None (no head, w_phone 0, or
    no labelled frame in the batch)."""
    logits = out_d["phone_logits"]
    if logits is None or cfg.w_phone <= 0 or not (batch["phones"] != IGNORE).any():
        return None
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), batch["phones"].reshape(-1), ignore_index=IGNORE)


def run_epochs(
    model,
    opt,
    aug: AugmentConfig,
    cfg: TrainConfig,
    data: CorpusData,
    train_ex,
    val_ex,
    own_style: bool,
    rng,
    out: Path,
    counters: tuple,
    compute_loss,
    evaluate_fn,
    extra_state: dict,
    progress: bool,
    log,
    name: str = "",
) -> dict:
    """The training loop shared by Imitator and the baselines: length-bucketed batches with crops and
    augmentation, `compute_loss(model, batch) -> (total, losses to log)`, an optimizer step, and every
    `val_every` epochs (or when the wall-clock budget ends) validation with `evaluate_fn`, a
    train_log.jsonl line and the best/last checkpoints (model, optimizer, counters, ``extra_state``).
    Returns the last validation record."""
    epoch, step, elapsed, best_val, best_epoch = counters
    budget = cfg.minutes * 60.0
    lengths = [e.num_frames for e in train_ex]
    n_batches = len(batch_indices(lengths, cfg.batch_size, np.random.default_rng(0)))
    t_start = time.time() - elapsed
    val_time = 0.0
    stop = False
    summary = {}
    prefix = f"{name} " if name else ""

    def checkpoint(best_val, best_epoch):
        return dict(
            model=model.state_dict(),
            optimizer=opt.state_dict(),
            epoch=epoch,
            step=step,
            elapsed_s=time.time() - t_start,
            best_val=best_val,
            best_epoch=best_epoch,
            **extra_state,
        )

    def validate():
        return evaluate_fn(model, val_ex, cfg.batch_size, cfg.loss_scale, own_style, data.sample_rate, data.fps)

    with _progress(progress) as bar:
        task = bar.add_task(name or "train", total=n_batches, info="")
        while epoch < cfg.epochs and not stop:
            model.train()
            bar.reset(task, total=n_batches, description=f"{prefix}epoch {epoch + 1}")
            sums, n = {}, 0
            for idx in batch_indices(lengths, cfg.batch_size, rng):
                if time.time() - t_start + val_time > budget:
                    stop = True
                    break
                items = []
                for i in idx:
                    e = train_ex[i]
                    if e.features is not None:  # channel augmentation was done when the features were cached
                        items.append(e.as_dict(int(rng.integers(0, e.variants + 1)) if cfg.augment else 0))
                        continue
                    ex = random_crop(e.as_dict(), cfg.max_frames, rng, data.sample_rate, data.fps)
                    if cfg.augment:
                        ex = augment_example(ex, rng, aug, data.sample_rate, data.fps)
                    items.append(ex)
                total, losses = compute_loss(model, collate(items, data.sample_rate, data.fps))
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
                ev = validate()
                val_time = time.time() - t0
                rec = {
                    "epoch": epoch,
                    "step": step,
                    "elapsed_s": round(time.time() - t_start, 1),
                    "partial_epoch": stop,
                    "val_s": round(val_time, 1),
                    **{f"train_{k}": v / max(n, 1) for k, v in sums.items()},
                    **ev,
                }
                improved = ev["val_recon"] < best_val
                if improved:
                    best_val, best_epoch = ev["val_recon"], epoch
                rec["best_val"] = best_val
                with open(out / "train_log.jsonl", "a") as f:
                    f.write(json.dumps(rec) + "\n")
                state = checkpoint(best_val, best_epoch)
                if improved:
                    _save(out / "best.pt", **state)
                _save(out / "last.pt", **state)
                (bar.console.log if progress else log)(
                    f"{prefix}epoch {epoch}{' + partial (time budget)' if stop else ''}: "
                    f"train {rec.get('train_total', float('nan')):.4f}  val_recon {ev['val_recon']:.4f} mm^2 "
                    f"(best {best_val:.4f} @ {best_epoch})"
                )
                summary = rec
    if not (out / "best.pt").exists():  # budget ended before the first validation
        state = checkpoint(validate()["val_recon"], epoch)
        _save(out / "best.pt", **state)
        _save(out / "last.pt", **state)
    return summary


def train(
    corpus: Path,
    out: Path,
    cfg: TrainConfig | None = None,
    model_cfg: ModelConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    log=print,
) -> dict:
    corpus, out = Path(corpus), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg or TrainConfig()
    ckpt = None
    if resume and (out / "last.pt").exists():
        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        meta = json.loads((out / "config.json").read_text())
        model_cfg = ModelConfig.from_dict(meta["model"])
        saved = TrainConfig.from_dict(meta["train"])
        saved.minutes, saved.epochs, saved.threads = cfg.minutes, cfg.epochs, cfg.threads
        cfg = saved
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed if ckpt is None else cfg.seed + 1000 + int(ckpt["epoch"]))

    data, model_cfg = training_data(corpus, model_cfg, cfg, log)
    model = Imitator(model_cfg)
    if model_cfg.encoder == "wav2vec2" and cfg.batch_size > 1:
        log("note: wav2vec2-base does not encode zero-padded items exactly; the reference uses batch_size 1")
    opt, aug, counters = prepare_optimizer(model, cfg, ckpt, out, log)

    data.topology.save(out / "topology.npz")
    meta = {
        "model": model_cfg.to_dict(),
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
    use_lip = cfg.use_lip_loss and any(e.has_labels for e in train_ex)
    if cfg.use_lip_loss and not use_lip:
        log("warning: no <seq>.labels.npz in the corpus; the lip loss is inactive (run `imitator label`)")

    def compute_loss(model, b):
        out_d = model.forward_autoregressive(
            b["audio"],
            b["num_frames"],
            b["style"],
            b["template"],
            audio_lengths=b["audio_lengths"],
            features=b.get("features"),
            feature_lengths=b.get("feature_lengths"),
        )
        losses = imitator_loss(
            out_d["vertices"],
            b["vertices"],
            b["mask"],
            b["lip_weights"] if use_lip else None,
            cfg.w_mse,
            cfg.w_vel,
            cfg.w_lip if use_lip else 0.0,
            cfg.loss_scale,
        )
        total = losses["total"]  # logged as train_total: the motion loss, without the phone term
        phone = phone_loss(out_d, b, cfg)
        if phone is not None:
            losses["phone"] = phone
            total = total + cfg.w_phone * phone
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
        evaluate,
        dict(model_config=model_cfg.to_dict(), train_config=cfg.to_dict(), styles=data.style_names),
        progress,
        log,
    )
