"""`imitator` training commands (torch; imported lazily): feature cache, training, baselines, adaptation,
ONNX export, shipping the default model and its expression basis."""

from __future__ import annotations

from pathlib import Path

import typer

from imitator.assets import default_model_dir, default_run_dir
from imitator.model.config import AdaptConfig, ModelConfig, TrainConfig

from .options import config_default as _default

app = typer.Typer()


def _check_channel(name: str) -> str:
    from imitator.model.augment import CHANNEL_PRESETS

    if name not in CHANNEL_PRESETS:
        raise typer.BadParameter(f"unknown channel preset {name!r}: one of {', '.join(CHANNEL_PRESETS)}")
    return name


@app.command()
def features(
    corpus: Path = typer.Argument(..., help="Corpus directory."),
    variants: int = typer.Option(
        _default(TrainConfig, "feature_variants"),
        min=0,
        help="Channel-augmented copies per sequence (codecs, telephone, reverb, noise, gain).",
    ),
    channel: str = typer.Option(
        _default(TrainConfig, "feature_channel"),
        "--channel",
        help="Recording-chain preset of the augmented copies: default | wide (model.augment.channel_preset).",
    ),
    seed: int = typer.Option(_default(TrainConfig, "seed"), help="Augmentation seed (part of the cache key)."),
    workers: int = typer.Option(2, min=1, help="Parallel worker processes (one torch thread each)."),
):
    """Cache the frozen Whisper encoder's features of every sequence once (training reads them; `train`
    builds the cache itself when it is missing)."""
    from imitator.model.features import build

    _check_channel(channel)
    build(corpus, variants=variants, seed=seed, workers=workers, channel=channel, log=typer.echo)


@app.command()
def train(
    corpus: Path = typer.Argument(..., help="Corpus directory (corpus/format.py layout)."),
    out: Path = typer.Option(..., "--out", help="Run directory (config.json, best.pt, last.pt, ...)."),
    minutes: float = typer.Option(
        _default(TrainConfig, "minutes"), help="Total wall-clock budget in minutes (counted across --resume)."
    ),
    no_lip_loss: bool = typer.Option(False, "--no-lip-loss", help="Train without the lip-contact loss."),
    w_lip: float = typer.Option(
        _default(TrainConfig, "w_lip"), "--w-lip", min=0.0, help="Weight of the lip-contact loss (the paper: 5)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt (optimizer state included)."),
    threads: int = typer.Option(_default(TrainConfig, "threads"), help="torch.set_num_threads."),
    batch_size: int = typer.Option(
        _default(TrainConfig, "batch_size"), help="Sequences per batch (the reference uses 1)."
    ),
    epochs: int = typer.Option(_default(TrainConfig, "epochs"), help="Upper bound on epochs."),
    lr: float = typer.Option(_default(TrainConfig, "lr"), help="Adam learning rate."),
    lr_final_ratio: float = typer.Option(
        _default(TrainConfig, "lr_final_ratio"),
        help="Cosine-decay the lr over the time budget to lr * this (1 = constant).",
    ),
    encoder: str = typer.Option(
        _default(ModelConfig, "encoder"),
        help=(
            "Audio encoder: whisper (frozen Whisper tiny.en + adapter; features cached once) | mel (from scratch) | "
            "wav2vec2 (needs --wav2vec2-path)."
        ),
    ),
    wav2vec2_path: Path | None = typer.Option(None, help="Local wav2vec2 model directory (no download)."),
    augment: bool = typer.Option(
        _default(TrainConfig, "augment"), "--augment/--no-augment", help="Audio augmentation for real voices."
    ),
    seed: int = typer.Option(_default(TrainConfig, "seed"), help="Random seed."),
    feature_variants: int = typer.Option(
        _default(TrainConfig, "feature_variants"),
        min=0,
        help="Whisper encoder: channel-augmented copies per sequence in the feature cache.",
    ),
    feature_channel: str = typer.Option(
        _default(TrainConfig, "feature_channel"),
        help="Whisper encoder: recording-chain preset of those copies (default | wide).",
    ),
    exclude_family: list[str] | None = typer.Option(
        None, "--exclude-family", help="Leave out speakers of this synthesiser family (e.g. kokoro); repeatable."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the rich progress bar."),
):
    """Train the Imitator prior autoregressively (best checkpoint by validation reconstruction)."""
    from imitator.model.train import train as run_train

    cfg = TrainConfig(
        minutes=minutes,
        use_lip_loss=not no_lip_loss,
        w_lip=w_lip,
        threads=threads,
        batch_size=batch_size,
        epochs=epochs,
        lr=lr,
        lr_final_ratio=lr_final_ratio,
        augment=augment,
        seed=seed,
        feature_variants=feature_variants,
        feature_channel=_check_channel(feature_channel),
        exclude_families=tuple(exclude_family or ()),
    )
    mcfg = ModelConfig(encoder=encoder, wav2vec2_path=str(wav2vec2_path) if wav2vec2_path else None)
    run_train(corpus, out, cfg, mcfg, resume=resume, progress=progress)


@app.command("train-baseline")
def train_baseline_cmd(
    kind: str = typer.Argument(..., help="faceformer | voca"),
    corpus: Path = typer.Argument(..., help="Corpus directory (corpus/format.py layout)."),
    out: Path = typer.Option(..., "--out", help="Run directory (config.json with kind, best.pt, last.pt, ...)."),
    minutes: float = typer.Option(
        _default(TrainConfig, "minutes"), help="Total wall-clock budget in minutes (counted across --resume)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt."),
    threads: int = typer.Option(_default(TrainConfig, "threads"), help="torch.set_num_threads."),
    batch_size: int = typer.Option(_default(TrainConfig, "batch_size"), help="Sequences per batch."),
    epochs: int = typer.Option(_default(TrainConfig, "epochs"), help="Upper bound on epochs."),
    lr: float = typer.Option(_default(TrainConfig, "lr"), help="Adam learning rate."),
    lr_final_ratio: float = typer.Option(
        _default(TrainConfig, "lr_final_ratio"),
        help="Cosine-decay the lr over the time budget to lr * this (1 = constant).",
    ),
    w_vel: float | None = typer.Option(None, help="Velocity-loss weight (default: faceformer 0, voca 10)."),
    augment: bool = typer.Option(
        _default(TrainConfig, "augment"), "--augment/--no-augment", help="Audio augmentation (as imitator train)."
    ),
    seed: int = typer.Option(_default(TrainConfig, "seed"), help="Random seed."),
    feature_variants: int = typer.Option(
        _default(TrainConfig, "feature_variants"), min=0, help="As imitator train: cached channel-augmented copies."
    ),
    feature_channel: str = typer.Option(
        _default(TrainConfig, "feature_channel"), help="As imitator train: their recording-chain preset."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the rich progress bar."),
):
    """Train a FaceFormer-style or VOCA-style baseline on the same audio encoder type and recipe (model/baselines)."""
    from imitator.model.baselines.config import KINDS

    if kind not in KINDS:
        raise typer.BadParameter(f"kind must be one of {', '.join(KINDS)}")
    from imitator.model.baselines.train import train_baseline

    cfg = TrainConfig(
        minutes=minutes,
        threads=threads,
        batch_size=batch_size,
        epochs=epochs,
        lr=lr,
        lr_final_ratio=lr_final_ratio,
        augment=augment,
        seed=seed,
        feature_variants=feature_variants,
        feature_channel=_check_channel(feature_channel),
    )
    train_baseline(kind, corpus, out, cfg, resume=resume, progress=progress, w_vel=w_vel)


@app.command()
def adapt(
    model: Path = typer.Option(..., "--model", help="Trained run directory."),
    reference: list[Path] = typer.Option(
        ..., "--reference", help="Reference SEQ.npz (corpus format, .wav beside it); repeatable."
    ),
    more: list[Path] | None = typer.Argument(None, help="More reference SEQ.npz files."),
    out: Path = typer.Option(..., "--out", help="Profile directory to write."),
    threads: int = typer.Option(_default(AdaptConfig, "threads"), help="torch.set_num_threads."),
    stage1_steps: int = typer.Option(_default(AdaptConfig, "stage1_steps"), help="Style-only steps."),
    stage2_steps: int = typer.Option(_default(AdaptConfig, "stage2_steps"), help="Style + basis steps."),
):
    """Two-stage style adaptation from reference clips: writes the profile (style, basis, template,
    profile.json) and its ONNX motion decoder, so `imitator animate --profile OUT` uses it directly."""
    import json as _json

    from rich.progress import Progress

    from imitator.model.adapt import adapt_profile, load_reference

    paths = list(reference) + list(more or [])
    clips = [load_reference(p) for p in paths]
    cfg = AdaptConfig(threads=threads, stage1_steps=stage1_steps, stage2_steps=stage2_steps)
    with Progress() as bar:
        task = bar.add_task("adapt", total=1.0)

        def cb(stage: str, frac: float):
            bar.update(task, description=stage, completed=frac)

        adapt_profile(model, clips, out, progress=cb, config=cfg)
        bar.update(task, description="exporting", completed=1.0)
        from imitator.export.profile import export_profile

        export_profile(model, out)
    info = _json.loads((out / "profile.json").read_text())
    typer.echo(
        f"profile written to {out}: {info['n_clips']} clips, {info['seconds']:.1f} s; "
        f"holdout loss generic {info['losses']['generic']['holdout']:.4f} -> "
        f"stage1 {info['losses']['stage1']['holdout']:.4f} -> stage2 {info['losses']['stage2']['holdout']:.4f} "
        f"({info['timings']['total_s']:.1f} s)"
    )


@app.command("export")
def export_cmd(
    src: Path = typer.Argument(
        ..., help="Trained run directory (config.json, best.pt), or an adapted profile directory."
    ),
    out: Path | None = typer.Option(
        None, "--out", help="Model directory to write (runs only; a profile is exported in place)."
    ),
    run: Path | None = typer.Option(
        None, "--run", help="For a profile: the run it was adapted from (default: profile.json's source_model)."
    ),
    which: str = typer.Option("best", help="Checkpoint: best or last."),
    style: str | None = typer.Option(None, help="Bake this training style (index or name) instead of the mean style."),
    decoder_mode: str | None = typer.Option(None, help="Force 'loop' or 'step' (default: the faster one, measured)."),
):
    """Export to ONNX for the runtime: a run -> DIR (encoder, viseme decoder step + Loop, motion decoder, basis,
    topology, metadata.json); a profile -> its motion_decoder.onnx + basis.npz."""
    import json as _json

    from imitator.export.model import export_model
    from imitator.export.profile import export_profile

    if (src / "style.npy").exists():  # an adapted profile
        if run is None:
            info = _json.loads((src / "profile.json").read_text()) if (src / "profile.json").exists() else {}
            if not info.get("source_model"):
                raise typer.BadParameter("profile.json has no source_model; pass --run RUN")
            run = Path(info["source_model"])
        export_profile(run, src, which)
        typer.echo(f"profile {src} exported (motion_decoder.onnx, basis.npz) from {run}")
        return
    if out is None:
        raise typer.BadParameter("--out DIR is required when exporting a run")
    st = int(style) if style is not None and style.isdigit() else style
    export_model(src, out, which=which, style=st, decoder_mode=decoder_mode, progress=typer.echo)


@app.command()
def ship(
    run: Path = typer.Argument(..., help="Trained run directory."),
    corpus: Path = typer.Option(
        ..., "--corpus", help="The corpus it was trained on (its val speakers pick the generic style)."
    ),
    out: Path = typer.Option(default_run_dir(), "--out", help="Where the shipped model goes."),
):
    """Package a run as the shipped default model: slim checkpoint, generic style chosen on val, ONNX export."""
    from imitator.shipping.ship import ship as run_ship

    run_ship(run, corpus, out, log=typer.echo)


@app.command("expression-basis")
def expression_basis(
    corpus: Path = typer.Option(..., "--corpus", help="Corpus whose training speakers' motion spans the basis."),
    model: Path = typer.Option(
        default_model_dir(), "--model", help="Exported model directory to add expression_basis.npz to."
    ),
    components: int = typer.Option(40, min=1, help="Principal components kept."),
):
    """Add the expression basis that video enrolment's 2-D -> 3-D lift uses to an exported model (`ship` does this)."""
    from imitator.shipping.ship import add_expression_basis

    if not (model / "metadata.json").exists():
        raise typer.BadParameter(f"{model} is not an exported model directory (no metadata.json)")
    add_expression_basis(model, corpus, components, log=typer.echo)
