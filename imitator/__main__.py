"""`python -m imitator ...` is the `imitator` command."""

from imitator.cli import app

app(prog_name="imitator")
