"""`imitator animate`: audio -> 3D face animation offline, on the service's onnxruntime runtime (no torch)."""

from __future__ import annotations

from pathlib import Path

import typer

from imitator.assets import default_model_dir
from imitator.face.gestures import GestureConfig

from .options import config_default

app = typer.Typer()

OUTPUT_FORMATS = {".glb": "glb", ".npz": "npz", ".json": "phones", ".csv": "livelink", ".vrma": "vrma"}


@app.command()
def animate(
    audio: Path = typer.Argument(..., help="Speech: wav, flac, ogg/opus, mp3, m4a/aac or webm."),
    out: Path = typer.Option(
        ..., "--out", help="Output file: .glb, .npz, .json (phones and words with times) or .csv (Live Link Face)."
    ),
    fmt: str | None = typer.Option(
        None,
        "--format",
        help="glb | npz | phones | arkit | livelink | visemes | vrma (default: from --out's extension).",
    ),
    compress: bool = typer.Option(
        False, "--compress", help="GLB: the mesh with KHR_mesh_quantization (about half the bytes)."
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
    model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),  # noqa: B008
    threads: int = typer.Option(1, help="onnxruntime threads."),
    gestures: bool = typer.Option(
        True, "--gestures/--no-gestures", help="Blinks, gaze, brows and head motion timed to the speech (default on)."
    ),
    seed: int = typer.Option(config_default(GestureConfig, "seed"), "--seed", help="The gestures' random seed."),
    blink_rate: float = typer.Option(
        config_default(GestureConfig, "blink_rate"), "--blink-rate", help="Scales the blink rate (0-3)."
    ),
    head: float = typer.Option(config_default(GestureConfig, "head"), "--head", help="Scales head motion (0-3)."),
    brows: float = typer.Option(config_default(GestureConfig, "brows"), "--brows", help="Scales brow motion (0-3)."),
    gaze: float = typer.Option(config_default(GestureConfig, "gaze"), "--gaze", help="Scales gaze shifts (0-3)."),
    emotion: str | None = typer.Option(
        None,
        "--emotion",
        help="NAME[:INTENSITY]: neutral (default), joy, sadness, anger, surprise, fear, disgust; intensity 0-1.",
    ),
    emotion_file: Path | None = typer.Option(
        None, "--emotion-file", help='JSON keyframes [{"t": 0.0, "emotion": "joy", "intensity": 0.6}, ...].'
    ),
    valence: float | None = typer.Option(None, "--valence", help="Emotion as valence (-1..1), with --arousal."),
    arousal: float | None = typer.Option(None, "--arousal", help="Emotion as arousal (-1..1), with --valence."),
):
    """Audio -> 3D face animation offline, on the same onnxruntime runtime as the service (no torch)."""
    import json as _json

    from imitator.face.emotion import EmotionError
    from imitator.face.gestures import GestureConfigError
    from imitator.runtime.audio import AudioError, decode_audio
    from imitator.runtime.inference import AnimateOptions, Runtime, text_alignment_of
    from imitator.runtime.living import emotion_from_field, gestures_from_field
    from imitator.runtime.outputs import FORMATS, TARGETS, render

    fmt = fmt or OUTPUT_FORMATS.get(out.suffix.lower())
    if fmt not in FORMATS:
        raise typer.BadParameter(f"--out must end in .glb, .npz, .json or .csv, or pass --format {'|'.join(FORMATS)}")
    if targets not in TARGETS:
        raise typer.BadParameter(f"--targets must be one of {', '.join(TARGETS)}")
    if compress and fmt != "glb":
        raise typer.BadParameter("--compress applies to GLB output only")
    if text is not None and text_file is not None:
        raise typer.BadParameter("give --text or --text-file, not both")
    if text_file is not None:
        try:
            text = text_file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise typer.BadParameter(f"--text-file: {e}") from None
    try:
        config = gestures_from_field(
            {"enabled": gestures, "seed": seed, "blink_rate": blink_rate, "head": head, "brows": brows, "gaze": gaze}
        )
    except GestureConfigError as e:
        raise typer.BadParameter(f"--{e.field.removeprefix('gestures.').replace('_', '-')}: {e}") from None
    given = [n for n, v in (("--emotion", emotion), ("--emotion-file", emotion_file)) if v is not None]
    if valence is not None or arousal is not None:
        given.append("--valence/--arousal")
    if len(given) > 1:
        raise typer.BadParameter(
            f"give one of --emotion, --emotion-file, --valence/--arousal, not {' and '.join(given)}"
        )
    try:
        if emotion_file is not None:
            try:
                spec = _json.loads(emotion_file.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as e:
                raise typer.BadParameter(f"--emotion-file: {e}") from None
            keys = emotion_from_field(spec)
        elif valence is not None or arousal is not None:
            keys = emotion_from_field({"valence": valence, "arousal": arousal})
        else:
            keys = emotion_from_field(emotion)
    except EmotionError as e:
        raise typer.BadParameter(f"{given[0] if given else '--emotion'}: {e}") from None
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
        raise typer.Exit(2) from None
    from imitator.runtime.text_alignment import TranscriptError

    runtime = Runtime.load(model_dir, threads=threads)
    try:
        anim = runtime.animate(samples, profile, AnimateOptions(text=text, gestures=config, emotion=keys))
    except TranscriptError as e:
        raise typer.BadParameter(f"--text: {e}") from None
    alignment = text_alignment_of(anim)
    from imitator.runtime.outputs import FormatUnavailable

    try:
        data = render(fmt, anim, alignment, targets=targets, compress=compress)
    except FormatUnavailable as e:
        raise typer.BadParameter(str(e)) from None
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    typer.echo(f"wrote {out}: {anim.vertices.shape[0]} frames at {anim.fps} fps ({len(data) / 1e6:.2f} MB)")
    if alignment is not None:
        typer.echo(f"text alignment: {_json.dumps(alignment.summary())}")
