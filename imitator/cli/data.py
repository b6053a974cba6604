"""`imitator` data commands: the face template, the synthetic corpus, lip-closure labels, VOCASET conversion."""

from __future__ import annotations

from pathlib import Path

import typer

from imitator.assets import default_topology_path
from imitator.corpus.config import SynthConfig  # plain dataclasses: no torch, no TTS

from .options import config_default as _default

app = typer.Typer()


@app.command("build-template")
def build_template(out: Path = typer.Option(default_topology_path(), help="Where to write the topology asset.")):
    """Rebuild the default face topology/template from mediapipe on skimage's astronaut photo."""
    from imitator.face.build_template import build_and_save

    build_and_save(out)


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Output corpus directory."),
    speakers: int = typer.Option(
        _default(SynthConfig, "speakers"),
        min=2,
        help="Number of synthetic speakers (split 2/3 train, 1/6 val, 1/6 test; at least 2: one train, one test).",
    ),
    sequences: int = typer.Option(_default(SynthConfig, "sequences"), min=1, help="Sequences per speaker."),
    seed: int = typer.Option(_default(SynthConfig, "seed"), help="Random seed; the same seed gives the same corpus."),
    workers: int = typer.Option(_default(SynthConfig, "workers"), min=1, help="Parallel worker processes."),
    kokoro_speakers: int = typer.Option(
        _default(SynthConfig, "kokoro_speakers"),
        min=0,
        help="Extra training speakers with Kokoro neural voices (0: none).",
    ),
    kokoro_val_speakers: int = typer.Option(
        _default(SynthConfig, "kokoro_val_speakers"),
        min=0,
        help="Extra validation speakers with held-out Kokoro voices.",
    ),
    rates: str = typer.Option(
        ",".join(f"{r:g}" for r in _default(SynthConfig, "train_rate_range")),
        help="LO,HI speaking-rate range of training sequences (1,1: each speaker's base rate).",
    ),
):
    """Generate the synthetic talking-face corpus (real TTS audio + articulatory rig motion)."""
    from imitator.corpus.synth import generate_corpus

    try:
        lo, hi = (float(x) for x in rates.split(","))
    except ValueError:
        raise typer.BadParameter("--rates must be LO,HI, e.g. 0.6,1.5") from None
    if not 0.3 <= lo <= hi <= 3.0:
        raise typer.BadParameter("--rates must satisfy 0.3 <= LO <= HI <= 3.0")
    generate_corpus(
        SynthConfig(
            out=out,
            speakers=speakers,
            sequences=sequences,
            seed=seed,
            workers=workers,
            kokoro_speakers=kokoro_speakers,
            kokoro_val_speakers=kokoro_val_speakers,
            train_rate_range=(lo, hi),
        )
    )


@app.command()
def label(
    corpus: Path = typer.Argument(..., help="Corpus directory (synthetic or converted VOCASET)."),
    workers: int = typer.Option(2, help="Parallel worker processes."),
    report: Path | None = typer.Option(None, help="Write the aligner-accuracy report (JSON) here."),
):
    """Automatic lip-closure labelling: pocketsphinx alignment + minimum lip distance before each m/b/p."""
    from imitator.corpus.labelling import label_corpus

    label_corpus(corpus, workers=workers, report_path=report)


@app.command()
def vocaset(
    src: Path = typer.Argument(
        ..., help="VOCASET directory: raw (data_verts.npy, *.pkl) or processed (vertices_npy/, wav/)."
    ),
    out: Path = typer.Argument(..., help="Output corpus directory."),
    lip_mask: Path | None = typer.Option(
        None, "--lip-mask", help="FLAME_masks.pkl (its 'lips' set becomes the lip vertices)."
    ),
    mesh: Path | None = typer.Option(
        None, "--mesh", help="FLAME mesh (.obj) for the triangles; without it faces are empty."
    ),
    inner_lip_pair: str | None = typer.Option(
        None, "--inner-lip-pair", help="UPPER,LOWER inner-lip vertex indices (default: guessed from the lip mask)."
    ),
):
    """Convert VOCASET to the corpus format: 30 fps, 16 kHz, standard split, synthetic=False."""
    from imitator.corpus.vocaset import convert_vocaset

    pair = [int(x) for x in inner_lip_pair.split(",")] if inner_lip_pair else None
    m = convert_vocaset(src, out, lip_mask_path=lip_mask, mesh_path=mesh, inner_lip_pair=pair)
    typer.echo(f"wrote {m.extra.get('sequences', 0)} sequences of {len(m.speakers)} subjects to {out}")
