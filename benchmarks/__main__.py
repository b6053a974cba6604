"""The benchmarks' entry point: ``python -m benchmarks NAME`` from the root of a source checkout (the benchmarks
are developer tools that live there and are not installed). Each command imports its benchmark module when it
runs, so ``--help`` stays fast. ``make bench`` runs ``speed``."""

from __future__ import annotations

from pathlib import Path

import typer

from imitator.assets import default_model_dir, default_run_dir
from imitator.model.config import AdaptConfig

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Imitator's benchmarks (results in benchmarks/results/, written up in docs/results.md).",
)


@app.command("speed")
def speed(
    model_dir: Path | None = typer.Option(
        None, "--model", help="Exported model directory (default: assets/default_model, else a random-init model)."
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for speed.json and speed.md."),
    threads: int = typer.Option(1, help="onnxruntime / torch threads (1: one request per core)."),
    long: bool = typer.Option(True, help="Also time 60 s and 300 s clips."),
    wav2vec2: bool = typer.Option(True, help="Also time a wav2vec2-base-sized encoder (random init) for context."),
):
    """Speed benchmark: end-to-end ms for 10 s (decode + models + GLB), naive torch baseline, speedup, 60/300 s, RSS."""
    from benchmarks import speed as mod

    res = mod.run_benchmark(
        model_dir=model_dir, out_dir=out, threads=threads, long=long, wav2vec2=wav2vec2, log=typer.echo
    )
    typer.echo(
        f"e2e_ms_10s {res['e2e_ms_10s']:.1f}  naive_ms_10s {res['naive_ms_10s']:.1f}  "
        f"speedup {res['speedup_vs_naive']:.1f}x  -> {out / 'speed.json'}"
    )


@app.command("formats")
def bench_formats(
    model_dir: Path | None = typer.Option(None, "--model", help="Exported model directory (default: the shipped)."),
    speech_dir: Path = typer.Option(Path("tests/data/real_speech_dev"), "--speech", help="Real clips (X.wav)."),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for formats.json and formats.md."),
):
    """Output sizes: bytes per second of animation for every format, GLB compressions and their vertex error."""
    from benchmarks import formats as mod

    typer.echo(mod.markdown(mod.run(model_dir or default_model_dir(), speech_dir, out, log=typer.echo)))


@app.command("stream")
def bench_stream(
    model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
    speech_dir: Path = typer.Option(
        Path("tests/data/real_speech_dev"), "--speech", help="Real clips with phones (X.wav + X.json)."
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for stream.json and stream.md."),
    threads: int = typer.Option(2, min=1, help="The server's stream threads."),
    parts: str = typer.Option(
        "quality,compute,latency,capacity", help="Which parts to run (comma-separated; also: text)."
    ),
    cores: str = typer.Option("1,2", help="Capacity: the core counts to pin server and clients to (taskset)."),
    settings: str = typer.Option("quick,match", help="quick (300/100) and/or match (700/500)."),
    arrivals: str = typer.Option("random,simultaneous", help="Capacity: how the streams start."),
    levels: str = typer.Option("", help="Capacity: stream counts to try (default: per setting, up to 30 / 48)."),
    repeats: int = typer.Option(3, min=1, help="Capacity: runs per level; a level holds when all of them do."),
    seconds: float = typer.Option(8.0, help="Capacity: audio per stream."),
    clips: int = typer.Option(0, help="Use only the first N clips (0: all; for a smoke run)."),
):
    """Live streaming: quality vs offline on real speech, per-stream compute, latency, capacity on 1 and 2 cores."""
    from benchmarks import stream as mod

    split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
    res = mod.run(
        model_dir,
        speech_dir,
        out_dir=out,
        threads=threads,
        parts=split(parts),
        cores=[int(x) for x in split(cores)],
        settings=split(settings),
        arrivals=split(arrivals),
        levels=[int(x) for x in split(levels)] or None,
        repeats=repeats,
        seconds=seconds,
        clips_limit=clips or None,
        log=typer.echo,
    )
    typer.echo(mod.markdown(res))


@app.command("video")
def bench_video(
    run: Path = typer.Option(
        default_run_dir(),
        "--run",
        help="Trained run (config.json + best.pt) for the profile comparison and the upload-to-ready time; "
        "skipped (and said so) when missing.",
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for video.json and video.md."),
    seconds: float = typer.Option(20.0, help="Length of the synthetic enrolment clip."),
    corpus: Path = typer.Option(Path("data/corpus"), help="Corpus whose test speakers provide the sentences."),
    speakers: int = typer.Option(4, min=1, help="How many of the corpus's test speakers get a fixture clip."),
    n_eval: int = typer.Option(8, help="Held-out sentences for the profile comparison."),
    stage1_steps: int | None = typer.Option(None, help="Override AdaptConfig.stage1_steps (smoke runs only)."),
    stage2_steps: int | None = typer.Option(None, help="Override AdaptConfig.stage2_steps (smoke runs only)."),
    w_lip: float | None = typer.Option(
        None, "--w-lip", help="Override AdaptConfig.w_lip (0: the paper's adaptation loss)."
    ),
):
    """Video enrolment benchmark on synthetic astronaut videos (known ground truth), one per test speaker:
    tracking accuracy (lifted and mediapipe-3-D geometry), profiles from video vs from the true mesh
    (l2_lip_mm, lipsync_mm), upload-to-ready time."""
    from benchmarks import video as mod

    run_benchmark = mod.run_benchmark
    cfg = None
    if stage1_steps is not None or stage2_steps is not None or w_lip is not None:
        over = {
            k: v
            for k, v in (("stage1_steps", stage1_steps), ("stage2_steps", stage2_steps), ("w_lip", w_lip))
            if v is not None
        }
        cfg = AdaptConfig.from_dict(over)
    res = run_benchmark(
        run=run,
        out_dir=out,
        seconds=seconds,
        corpus=corpus,
        n_eval=n_eval,
        log=typer.echo,
        adapt_config=cfg,
        speakers=speakers,
    )
    t = res["tracking"]
    typer.echo(
        f"lip-gap r {t['lip_gap_correlation']:.3f}  mediapipe {t['mediapipe_ms_per_frame']:.1f} ms/frame  "
        f"profile: {'measured' if res['profile'].get('available') else 'not measured'}  -> {out / 'video.json'}"
    )


@app.command("enrol")
def bench_enrol(
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for enrol.json and enrol.md."),
    speakers: int = typer.Option(8, min=2, help="Fresh synthetic speakers (the last one has a smiling identity)."),
    refs: int = typer.Option(4, min=1, help="Reference sentences per enrolment."),
    held_out: int = typer.Option(6, min=1, help="Held-out sentences scored per speaker."),
    seed: int = typer.Option(7717, help="Seed of the fresh speakers and their sentences (the corpus uses 0)."),
    threads: int = typer.Option(2, help="IMITATOR_THREADS for the service."),
    video: bool = typer.Option(
        True, "--video/--no-video", help="Also enrol each speaker from a rendered talking video."
    ),
):
    """Personalisation through the real HTTP service: fresh synthetic speakers enrolled from separate clips
    and from one joined clip, held-out sentences scored against the generic style (L2 lip, lip-sync,
    closure recall), upload-to-ready time."""
    from benchmarks import enrol as mod

    res = mod.run(
        out_dir=out,
        speakers=speakers,
        refs=refs,
        held_out=held_out,
        seed=seed,
        threads=threads,
        video=video,
        log=typer.echo,
    )
    for label, s in res["summary"].items():
        typer.echo(
            f"{label}: L2 lip cut {s['mean_l2_lip_cut']:.1%}, lip-sync cut {s['mean_lipsync_cut']:.1%}, "
            f"min closure recall {s['min_closure_recall']:.2f}, max ready {s['max_upload_to_ready_s']:.1f} s"
        )
    typer.echo(f"-> {out / 'enrol.json'}")


@app.command("service")
def bench_service(
    requests: int = typer.Option(
        20, "--requests", min=1, help="Sequential POST /v1/animations requests (after one warm-up)."
    ),
    concurrency: int = typer.Option(32, "--concurrency", min=1, help="Concurrent requests from the load generator."),
    seconds: float = typer.Option(10.0, "--seconds", min=0.5, help="Length of the speech audio per request."),
    threads: int = typer.Option(1, help="IMITATOR_THREADS for the service (onnxruntime threads per animation)."),
    max_concurrent: int = typer.Option(1, help="IMITATOR_MAX_CONCURRENT_ANIMATIONS for the service."),
    model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for service.json and service.md."),
):
    """Service benchmark: starts the real API on loopback; idle RSS, torch-not-loaded check, sequential
    10 s audio -> GLB latency (p50/p90/p99), and concurrent requests (all must succeed)."""
    from benchmarks import service as mod

    res = mod.run_benchmark(
        out_dir=out,
        requests=requests,
        concurrency=concurrency,
        seconds=seconds,
        model_dir=model_dir,
        threads=threads,
        max_concurrent=max_concurrent,
        log=typer.echo,
    )
    s, c = res["sequential"]["post_ms"], res["concurrent"]
    typer.echo(
        f"idle RSS {res['rss']['after_warmup']['rss_mb']} MB  sequential p50 {s['p50']} ms  "
        f"concurrent {c['ok']}/{c['requests']} ok, p99 {c['latency_ms'].get('p99')} ms  -> {out / 'service.json'}"
    )
    missed = [k for k, v in res["checks"].items() if not v]
    if missed:
        typer.echo(f"not met: {missed}", err=True)
    if not (res["checks"]["torch_not_loaded"] and res["checks"]["concurrent_all_ok"]):
        raise typer.Exit(1)  # correctness failures; missed performance targets are only reported


@app.command("fleet")
def bench_fleet(
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for fleet.json and fleet.md."),
    animations: int = typer.Option(200, min=4, help="Animations in the fault run."),
    enrolments: int = typer.Option(16, min=2, help="Enrolments in the fault run."),
    profiles: int = typer.Option(8, min=1, help="Profiles the fault run's enrolments go to."),
    concurrency: int = typer.Option(4, min=1, help="Concurrent animation clients."),
):
    """Fleet mode on real PostgreSQL, RabbitMQ, `imitator serve` replicas and `imitator worker`s: animation
    throughput with 1 and 2 replicas, enrolment throughput with 1 and 2 workers, and the fault run (a worker and a
    replica kill -9'd, the broker restarted with rabbitmqctl) with its checks, counts and recovery times."""
    from benchmarks import fleet

    res = fleet.run(out, animations=animations, enrolments=enrolments, profiles=profiles, concurrency=concurrency)
    typer.echo(fleet.markdown(res))
    if not all(res["fault_run"]["checks"].values()):
        raise typer.Exit(1)


@app.command("quality")
def evaluate(
    corpus: Path = typer.Argument(..., help="Corpus with test speakers (and labels)."),
    model: Path = typer.Option(..., "--model", help="Trained run (with the lip loss)."),
    model_no_lip: Path | None = typer.Option(None, "--model-no-lip", help="Run trained without the lip term."),
    out: Path = typer.Option(Path("benchmarks/results"), help="Where quality.json/.md and the figure go."),
    pool: int = typer.Option(20, help="Reference pool per test speaker (the rest is evaluation)."),
    threads: int = typer.Option(2, help="torch threads."),
    voca: Path | None = typer.Option(None, "--voca", help="VOCA baseline run (imitator train-baseline voca)."),
    faceformer: Path | None = typer.Option(None, "--faceformer", help="FaceFormer baseline run."),
    baselines_only: bool = typer.Option(
        False,
        "--baselines-only",
        help="Only score --voca/--faceformer and merge their rows into the existing quality.json.",
    ),
):
    """Quality benchmark: generic vs adapted (1/4/10/20 refs), style-only and no-lip-loss ablations."""
    from benchmarks import quality

    EvalConfig, add_baseline_rows, run_evaluation = (
        quality.EvalConfig,
        quality.add_baseline_rows,
        quality.run_evaluation,
    )
    baselines = {k: v for k, v in (("voca", voca), ("faceformer", faceformer)) if v is not None}
    cfg = EvalConfig(
        corpus=corpus,
        run=model,
        run_no_lip=model_no_lip,
        out_dir=out,
        pool=pool,
        threads=threads,
        baseline_runs=baselines,
    )
    if baselines_only:
        if not baselines:
            raise typer.BadParameter("--baselines-only needs --voca and/or --faceformer")
        add_baseline_rows(cfg)
    else:
        run_evaluation(cfg)
    print((out / "quality.md").read_text())


@app.command("arkit")
def bench_arkit(
    model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
    corpus: Path | None = typer.Option(
        Path("data/corpus"), help="Corpus whose test speakers are animated (skipped if missing)."
    ),
    speech_dir: Path | None = typer.Option(
        Path("tests/data/real_speech_dev"), "--speech", help="Real clips with phones (skipped if missing)."
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Where arkit.json/.md go."),
):
    """ARKit-52 weights: reconstruction error of the lips, closures kept, solve time (300 s under 1 s)."""
    from benchmarks import arkit as mod

    res = mod.run(
        model_dir,
        corpus if corpus and corpus.exists() else None,
        speech_dir if speech_dir and speech_dir.exists() else None,
        out_dir=out,
        log=typer.echo,
    )
    typer.echo(mod.markdown(res))


@app.command("real-speech")
def evaluate_speech(
    speech_dir: Path = typer.Argument(
        ..., help="Directory of real clips: X.wav + X.json phones (e.g. ../shared/real-speech-dev)."
    ),
    model: list[str] | None = typer.Option(
        None, "--model", help="LABEL=DIR or DIR of an exported model; repeatable (default: the shipped model)."
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Where real_speech.json/.md go."),
    festival: int = typer.Option(
        16, min=0, help="Fresh festival sentences (the held-out synthesiser family); 0 skips them."
    ),
    threads: int = typer.Option(2, min=1, help="onnxruntime threads."),
    channels: bool = typer.Option(
        True,
        "--channels/--no-channels",
        help="Also score the clips through degraded channels (codecs, telephone, noise, reverb).",
    ),
    text: bool = typer.Option(
        False,
        "--text",
        help="Also score transcript-assisted animation (each clip's .txt / json text; "
        "and another clip's, which must be refused).",
    ),
    corpus: Path | None = typer.Option(
        None,
        "--corpus",
        help="With --text: the corpus whose test speakers give the synthetic L2 lip with and without text.",
    ),
    name: str = typer.Option("real_speech", help="Result file name (without extension)."),
):
    """Real-speech benchmark: closure recall at m/b/p, open-vowel rate and contrast on real clips, and the
    held-out festival family, for each model variant (runtime/ONNX path)."""
    variants = {}
    for spec in model or [f"shipped={default_model_dir()}"]:
        label, _, d = spec.rpartition("=")
        d = Path(d)
        if not (d / "metadata.json").exists():
            raise typer.BadParameter(f"{d} is not an exported model directory (no metadata.json)")
        variants[label or d.name] = d
    from benchmarks import real_speech as mod

    mod.run(
        speech_dir,
        variants,
        out_dir=out,
        festival=festival,
        threads=threads,
        log=typer.echo,
        name=name,
        channels=channels,
        text=text,
        corpus=corpus,
    )
    typer.echo((out / f"{name}.md").read_text())


@app.command("reliability")
def bench_reliability(
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for reliability.json and reliability.md."),
):
    """Chaos suite: issue 17's and issue 35's attacks against a real server (tries, 5xx, hangs, peak RSS, recovery)."""
    from benchmarks import reliability as mod

    res = mod.run_suite(log=typer.echo)
    mod.write(res, out)
    typer.echo(mod.markdown(res))


@app.command("face")
def bench_face(
    model_dir: Path | None = typer.Option(None, "--model", help="Exported model directory (default: the shipped)."),
    speech_dir: Path = typer.Option(
        Path("../shared/real-speech-dev"), "--speech", help="Real clips with phones and split.json (X.wav + X.json)."
    ),
    out: Path = typer.Option(Path("benchmarks/results"), help="Directory for face.json and face.md."),
    festival: int = typer.Option(12, help="Synthetic sentences (festival voices); 0: none."),
    repeats: int = typer.Option(7, min=1, help="Cost: timed repeats (each with a same-run speech-only baseline)."),
    parts: str = typer.Option("behaviour,lips,cost", help="Which parts to run (comma-separated)."),
):
    """The living face (issue 31): blinks at pauses, brows and nods at stress, head/gaze ranges, lips unchanged
    with gestures and each emotion, the layers' cost offline and in the stream."""
    from benchmarks import face as mod

    chosen = tuple(x for x in parts.split(",") if x)
    mod.run(model_dir or default_model_dir(), speech_dir, out, festival, repeats, chosen, log=typer.echo)
    typer.echo((out / "face.md").read_text())


if __name__ == "__main__":
    app(prog_name="python -m benchmarks")
