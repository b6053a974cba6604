"""`imitator` serving commands: the REST API and the fleet-mode enrolment worker."""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer()


@app.command()
def serve(
    host: str | None = typer.Option(None, help="Bind address (default: IMITATOR_HOST or 127.0.0.1)."),
    port: int | None = typer.Option(None, help="Port (default: IMITATOR_PORT or 8000)."),
    data_dir: Path | None = typer.Option(None, help="Data directory (default: IMITATOR_DATA_DIR)."),
    model_dir: Path | None = typer.Option(None, help="Exported model directory (default: IMITATOR_MODEL_DIR)."),
):
    """Run the REST API (uvicorn). Settings come from IMITATOR_* environment variables; see the README."""
    from imitator.service.cli import serve as run_server

    run_server(host=host, port=port, data_dir=data_dir, model_dir=model_dir)


@app.command()
def worker(threads: int | None = typer.Option(None, min=1, help="Jobs run at once (default: IMITATOR_WORKERS).")):
    """Fleet mode: run enrolment jobs from the queue (IMITATOR_QUEUE_URL, IMITATOR_DATABASE_URL; docs/fleet.md)."""
    from imitator.service.fleet_worker import main as run_worker

    raise typer.Exit(run_worker(threads))
