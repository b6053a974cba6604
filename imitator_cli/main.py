"""The `imitator` command line. Each command imports its heavy modules lazily, so
`imitator --help` stays fast and commands that only need the runtime never import torch."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Imitator: personalised speech-driven 3D facial animation.")


@app.command("build-template")
def build_template(out: Path = typer.Option(Path("assets/topology_mediapipe.npz"), help="Where to write the topology asset.")):
    """Rebuild the default face topology/template from mediapipe on skimage's astronaut photo."""
    from face.build_template import build_and_save
    build_and_save(out)


@app.command()
def synth(out: Path = typer.Argument(..., help="Output corpus directory."),
          speakers: int = typer.Option(24, help="Number of synthetic speakers (split 2/3 train, 1/6 val, 1/6 test)."),
          sequences: int = typer.Option(40, help="Sequences per speaker."),
          seed: int = typer.Option(0, help="Random seed; the same seed gives the same corpus."),
          workers: int = typer.Option(2, help="Parallel worker processes.")):
    """Generate the synthetic talking-face corpus (real TTS audio + articulatory rig motion)."""
    from corpus.synth import SynthConfig, generate_corpus
    generate_corpus(SynthConfig(out=out, speakers=speakers, sequences=sequences, seed=seed, workers=workers))


@app.command()
def label(corpus: Path = typer.Argument(..., help="Corpus directory (synthetic or converted VOCASET)."),
          workers: int = typer.Option(2, help="Parallel worker processes."),
          report: Optional[Path] = typer.Option(None, help="Write the aligner-accuracy report (JSON) here.")):
    """Automatic lip-closure labelling: pocketsphinx alignment + minimum lip distance before each m/b/p."""
    from corpus.labelling import label_corpus
    label_corpus(corpus, workers=workers, report_path=report)


@app.command()
def serve(host: Optional[str] = typer.Option(None, help="Bind address (default: IMITATOR_HOST or 127.0.0.1)."),
          port: Optional[int] = typer.Option(None, help="Port (default: IMITATOR_PORT or 8000)."),
          data_dir: Optional[Path] = typer.Option(None, help="Data directory (default: IMITATOR_DATA_DIR)."),
          model_dir: Optional[Path] = typer.Option(None, help="Exported model directory (default: IMITATOR_MODEL_DIR).")):
    """Run the REST API (uvicorn). Settings come from IMITATOR_* environment variables; see the README."""
    from service.cli import serve as run_server
    run_server(host=host, port=port, data_dir=data_dir, model_dir=model_dir)


@app.command()
def vocaset(src: Path = typer.Argument(..., help="VOCASET directory: raw (data_verts.npy, *.pkl) or processed (vertices_npy/, wav/)."),
            out: Path = typer.Argument(..., help="Output corpus directory."),
            lip_mask: Optional[Path] = typer.Option(None, "--lip-mask", help="FLAME_masks.pkl (its 'lips' set becomes the lip vertices)."),
            mesh: Optional[Path] = typer.Option(None, "--mesh", help="FLAME mesh (.obj) for the triangles; without it faces are empty."),
            inner_lip_pair: Optional[str] = typer.Option(None, "--inner-lip-pair", help="UPPER,LOWER inner-lip vertex indices (default: guessed from the lip mask).")):
    """Convert VOCASET to the corpus format: 30 fps, 16 kHz, standard split, synthetic=False."""
    from corpus.vocaset import convert_vocaset
    pair = [int(x) for x in inner_lip_pair.split(",")] if inner_lip_pair else None
    m = convert_vocaset(src, out, lip_mask_path=lip_mask, mesh_path=mesh, inner_lip_pair=pair)
    typer.echo(f"wrote {m.extra.get('sequences', 0)} sequences of {len(m.speakers)} subjects to {out}")


# --- model: training and adaptation (torch; imported lazily) ---------------------------------
@app.command()
def train(corpus: Path = typer.Argument(..., help="Corpus directory (corpus/format.py layout)."),
          out: Path = typer.Option(..., "--out", help="Run directory (config.json, best.pt, last.pt, ...)."),
          minutes: float = typer.Option(55.0, help="Total wall-clock budget in minutes (counted across --resume)."),
          no_lip_loss: bool = typer.Option(False, "--no-lip-loss", help="Train without the lip-contact loss."),
          resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt (optimizer state included)."),
          threads: int = typer.Option(2, help="torch.set_num_threads."),
          batch_size: int = typer.Option(4, help="Sequences per batch (the reference uses 1)."),
          epochs: int = typer.Option(300, help="Upper bound on epochs."),
          lr: float = typer.Option(1e-4, help="Adam learning rate."),
          encoder: str = typer.Option("mel", help="Audio encoder: mel (from scratch) | wav2vec2 (needs --wav2vec2-path)."),
          wav2vec2_path: Optional[Path] = typer.Option(None, help="Local wav2vec2 model directory (no download)."),
          augment: bool = typer.Option(True, "--augment/--no-augment", help="Audio augmentation for real voices."),
          seed: int = typer.Option(0, help="Random seed."),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the rich progress bar.")):
    """Train the Imitator prior autoregressively (best checkpoint by validation reconstruction)."""
    from model.config import ModelConfig, TrainConfig
    from model.train import train as run_train
    cfg = TrainConfig(minutes=minutes, use_lip_loss=not no_lip_loss, threads=threads, batch_size=batch_size,
                      epochs=epochs, lr=lr, augment=augment, seed=seed)
    mcfg = ModelConfig(encoder=encoder, wav2vec2_path=str(wav2vec2_path) if wav2vec2_path else None)
    run_train(corpus, out, cfg, mcfg, resume=resume, progress=progress)


@app.command()
def adapt(model: Path = typer.Option(..., "--model", help="Trained run directory."),
          reference: list[Path] = typer.Option(..., "--reference", help="Reference SEQ.npz (corpus format, .wav beside it); repeatable."),
          more: Optional[list[Path]] = typer.Argument(None, help="More reference SEQ.npz files."),
          out: Path = typer.Option(..., "--out", help="Profile directory to write."),
          threads: int = typer.Option(2, help="torch.set_num_threads."),
          stage1_steps: int = typer.Option(300, help="Style-only steps."),
          stage2_steps: int = typer.Option(300, help="Style + basis steps.")):
    """Two-stage style adaptation from reference clips: writes style.npy, basis.npz, template.npy, profile.json."""
    import json as _json

    from rich.progress import Progress

    from model.adapt import adapt_profile, load_reference
    from model.config import AdaptConfig
    paths = list(reference) + list(more or [])
    clips = [load_reference(p) for p in paths]
    cfg = AdaptConfig(threads=threads, stage1_steps=stage1_steps, stage2_steps=stage2_steps)
    with Progress() as bar:
        task = bar.add_task("adapt", total=1.0)
        def cb(stage: str, frac: float):
            bar.update(task, description=stage, completed=frac)
        adapt_profile(model, clips, out, progress=cb, config=cfg)
    info = _json.loads((out / "profile.json").read_text())
    typer.echo(f"profile written to {out}: {info['n_clips']} clips, {info['seconds']:.1f} s; "
               f"holdout loss generic {info['losses']['generic']['holdout']:.4f} -> "
               f"stage1 {info['losses']['stage1']['holdout']:.4f} -> stage2 {info['losses']['stage2']['holdout']:.4f} "
               f"({info['timings']['total_s']:.1f} s)")


if __name__ == "__main__":
    app()
