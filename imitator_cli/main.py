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


if __name__ == "__main__":
    app()
