"""`imitator animate`: audio -> 3D face animation offline, on the service's onnxruntime runtime (no torch)."""

from __future__ import annotations

from pathlib import Path

import typer

from imitator.assets import default_model_dir

app = typer.Typer()

OUTPUT_FORMATS = {".glb": "glb", ".npz": "npz", ".json": "phones", ".csv": "livelink"}


@app.command()
def animate(
    audio: Path = typer.Argument(..., help="Speech: wav, flac, ogg/opus, mp3, m4a/aac or webm."),
    out: Path = typer.Option(
        ..., "--out", help="Output file: .glb, .npz, .json (phones and words with times) or .csv (Live Link Face)."
    ),
    fmt: str | None = typer.Option(
        None, "--format", help="glb | npz | phones | arkit | livelink | visemes (default: from --out's extension)."
    ),
    targets: str = typer.Option(
        "basis", "--targets", help="GLB morph targets: basis (exact) or arkit (the 52 ARKit-named shapes)."
    ),
    profile: Path | None = typer.Option(
        None, "--profile", help="Exported profile directory (default: the generic style)."
    ),
    text: str | None = typer.Option(
        None, "--text", help="The transcript: every m/b/p then closes on its aligned phones."
    ),
    text_file: Path | None = typer.Option(None, "--text-file", help="Read the transcript from this UTF-8 file."),
    model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
    threads: int = typer.Option(1, help="onnxruntime threads."),
):
    """Audio -> 3D face animation offline, on the same onnxruntime runtime as the service (no torch)."""
    import json as _json

    from imitator.runtime.animator import Animator
    from imitator.runtime.audio import AudioError, decode_audio
    from imitator.runtime.outputs import FORMATS, TARGETS, render

    fmt = fmt or OUTPUT_FORMATS.get(out.suffix.lower())
    if fmt not in FORMATS:
        raise typer.BadParameter(f"--out must end in .glb, .npz, .json or .csv, or pass --format {'|'.join(FORMATS)}")
    if targets not in TARGETS:
        raise typer.BadParameter(f"--targets must be one of {', '.join(TARGETS)}")
    if text is not None and text_file is not None:
        raise typer.BadParameter("give --text or --text-file, not both")
    if text_file is not None:
        try:
            text = text_file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise typer.BadParameter(f"--text-file: {e}") from None
    if not (model_dir / "metadata.json").exists():
        raise typer.BadParameter(
            f"{model_dir} is not an exported model (no metadata.json); run `imitator export RUN --out DIR`"
        )
    if profile is not None and not (profile / "motion_decoder.onnx").exists():
        raise typer.BadParameter(
            f"{profile} has no motion_decoder.onnx; run `imitator export {profile} --run RUN` first"
        )
    try:
        samples = decode_audio(audio, max_seconds=None)
    except AudioError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    animator = Animator(model_dir, threads=threads)
    alignment = None
    if text is None:
        anim = animator.animate(samples, profile_dir=profile)
    else:
        from imitator.runtime.text_alignment import TranscriptAligner, TranscriptError, animate_with_text

        try:
            anim, alignment = animate_with_text(animator, TranscriptAligner(), samples, text, profile_dir=profile)
        except TranscriptError as e:
            raise typer.BadParameter(f"--text: {e}") from None
    from imitator.runtime.outputs import FormatUnavailable

    try:
        data = render(fmt, anim, alignment, targets=targets)
    except FormatUnavailable as e:
        raise typer.BadParameter(str(e)) from None
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    typer.echo(f"wrote {out}: {anim.vertices.shape[0]} frames at {anim.fps} fps ({len(data) / 1e6:.2f} MB)")
    if alignment is not None:
        typer.echo(f"text alignment: {_json.dumps(alignment.summary())}")
