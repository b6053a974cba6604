"""The `imitator` command line, one small module per command group: data (corpus tools), training (train, adapt,
export, ship), serving (the API and fleet worker) and offline animation. Each command imports its heavy modules
lazily, so `imitator --help` stays fast and commands that only need the runtime never import torch. The benchmarks
have their own entry point, `python -m benchmarks` (they live in the source checkout and are not installed)."""

from __future__ import annotations

import typer

from imitator import __version__

from . import animate, data, serving, training

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Imitator: personalised speech-driven 3D facial animation."
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"imitator {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Imitator: personalised speech-driven 3D facial animation."""


for _group in (data, training, serving, animate):  # the order `imitator --help` lists them in
    app.registered_commands += _group.app.registered_commands

# `imitator livelink`: the Live Link Face bridge lives with the client it streams through
from imitator.client.livelink import register as _register_livelink  # noqa: E402

_register_livelink(app)

if __name__ == "__main__":
    app()
