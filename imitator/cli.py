"""The `imitator` command line. Each command imports its heavy modules lazily, so
`imitator --help` stays fast and commands that only need the runtime never import torch."""
from __future__ import annotations

import dataclasses
import importlib
import sys
from pathlib import Path
from typing import Optional

import typer

from imitator import __version__
from imitator.assets import default_model_dir, default_run_dir, default_topology_path
from imitator.corpus.config import SynthConfig               # plain dataclasses: no torch, no TTS
from imitator.model.config import AdaptConfig, ModelConfig, TrainConfig

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Imitator: personalised speech-driven 3D facial animation.")


def _default(config_cls, name: str):
    """A config dataclass's default, so an option's default is never a copy that can drift."""
    f = next(f for f in dataclasses.fields(config_cls) if f.name == name)
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _benchmark(name: str):
    """benchmarks.<name>. The benchmarks are developer tools that live in the source checkout and are
    not installed; run these commands from the checkout's root."""
    try:
        return importlib.import_module(f"benchmarks.{name}")
    except ModuleNotFoundError as e:
        if e.name not in ("benchmarks", f"benchmarks.{name}"):
            raise
        if (Path.cwd() / "benchmarks" / f"{name}.py").exists():
            sys.path.insert(0, str(Path.cwd()))
            return importlib.import_module(f"benchmarks.{name}")
        raise typer.BadParameter("the benchmarks are not installed: run this command from the root of a source "
                                 "checkout (the folder with benchmarks/)") from None


def _version(value: bool):
    if value:
        typer.echo(f"imitator {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit.")):
    """Imitator: personalised speech-driven 3D facial animation."""


@app.command("build-template")
def build_template(out: Path = typer.Option(default_topology_path(), help="Where to write the topology asset.")):
    """Rebuild the default face topology/template from mediapipe on skimage's astronaut photo."""
    from imitator.face.build_template import build_and_save
    build_and_save(out)


@app.command()
def synth(out: Path = typer.Argument(..., help="Output corpus directory."),
          speakers: int = typer.Option(_default(SynthConfig, "speakers"), min=2, help="Number of synthetic speakers (split 2/3 train, 1/6 val, 1/6 test; at least 2: one train, one test)."),
          sequences: int = typer.Option(_default(SynthConfig, "sequences"), min=1, help="Sequences per speaker."),
          seed: int = typer.Option(_default(SynthConfig, "seed"), help="Random seed; the same seed gives the same corpus."),
          workers: int = typer.Option(_default(SynthConfig, "workers"), min=1, help="Parallel worker processes."),
          kokoro_speakers: int = typer.Option(_default(SynthConfig, "kokoro_speakers"), min=0, help="Extra training speakers with Kokoro neural voices (0: none)."),
          kokoro_val_speakers: int = typer.Option(_default(SynthConfig, "kokoro_val_speakers"), min=0, help="Extra validation speakers with held-out Kokoro voices."),
          rates: str = typer.Option(",".join(f"{r:g}" for r in _default(SynthConfig, "train_rate_range")), help="LO,HI speaking-rate range of training sequences (1,1: each speaker's base rate).")):
    """Generate the synthetic talking-face corpus (real TTS audio + articulatory rig motion)."""
    from imitator.corpus.synth import generate_corpus
    try:
        lo, hi = (float(x) for x in rates.split(","))
    except ValueError:
        raise typer.BadParameter("--rates must be LO,HI, e.g. 0.6,1.5") from None
    if not 0.3 <= lo <= hi <= 3.0:
        raise typer.BadParameter("--rates must satisfy 0.3 <= LO <= HI <= 3.0")
    generate_corpus(SynthConfig(out=out, speakers=speakers, sequences=sequences, seed=seed, workers=workers,
                                kokoro_speakers=kokoro_speakers, kokoro_val_speakers=kokoro_val_speakers,
                                train_rate_range=(lo, hi)))


@app.command()
def label(corpus: Path = typer.Argument(..., help="Corpus directory (synthetic or converted VOCASET)."),
          workers: int = typer.Option(2, help="Parallel worker processes."),
          report: Optional[Path] = typer.Option(None, help="Write the aligner-accuracy report (JSON) here.")):
    """Automatic lip-closure labelling: pocketsphinx alignment + minimum lip distance before each m/b/p."""
    from imitator.corpus.labelling import label_corpus
    label_corpus(corpus, workers=workers, report_path=report)


@app.command()
def serve(host: Optional[str] = typer.Option(None, help="Bind address (default: IMITATOR_HOST or 127.0.0.1)."),
          port: Optional[int] = typer.Option(None, help="Port (default: IMITATOR_PORT or 8000)."),
          data_dir: Optional[Path] = typer.Option(None, help="Data directory (default: IMITATOR_DATA_DIR)."),
          model_dir: Optional[Path] = typer.Option(None, help="Exported model directory (default: IMITATOR_MODEL_DIR).")):
    """Run the REST API (uvicorn). Settings come from IMITATOR_* environment variables; see the README."""
    from imitator.service.cli import serve as run_server
    run_server(host=host, port=port, data_dir=data_dir, model_dir=model_dir)


@app.command()
def worker(threads: Optional[int] = typer.Option(None, min=1, help="Jobs run at once (default: IMITATOR_WORKERS).")):
    """Fleet mode: run enrolment jobs from the queue (IMITATOR_QUEUE_URL, IMITATOR_DATABASE_URL; docs/fleet.md)."""
    from imitator.service.fleet_worker import main as run_worker
    raise typer.Exit(run_worker(threads))


@app.command()
def vocaset(src: Path = typer.Argument(..., help="VOCASET directory: raw (data_verts.npy, *.pkl) or processed (vertices_npy/, wav/)."),
            out: Path = typer.Argument(..., help="Output corpus directory."),
            lip_mask: Optional[Path] = typer.Option(None, "--lip-mask", help="FLAME_masks.pkl (its 'lips' set becomes the lip vertices)."),
            mesh: Optional[Path] = typer.Option(None, "--mesh", help="FLAME mesh (.obj) for the triangles; without it faces are empty."),
            inner_lip_pair: Optional[str] = typer.Option(None, "--inner-lip-pair", help="UPPER,LOWER inner-lip vertex indices (default: guessed from the lip mask).")):
    """Convert VOCASET to the corpus format: 30 fps, 16 kHz, standard split, synthetic=False."""
    from imitator.corpus.vocaset import convert_vocaset
    pair = [int(x) for x in inner_lip_pair.split(",")] if inner_lip_pair else None
    m = convert_vocaset(src, out, lip_mask_path=lip_mask, mesh_path=mesh, inner_lip_pair=pair)
    typer.echo(f"wrote {m.extra.get('sequences', 0)} sequences of {len(m.speakers)} subjects to {out}")


# --- model: training and adaptation (torch; imported lazily) ---------------------------------
@app.command()
def features(corpus: Path = typer.Argument(..., help="Corpus directory."),
             variants: int = typer.Option(_default(TrainConfig, "feature_variants"), min=0, help="Channel-augmented copies per sequence (codecs, telephone, reverb, noise, gain)."),
             seed: int = typer.Option(_default(TrainConfig, "seed"), help="Augmentation seed (part of the cache key)."),
             workers: int = typer.Option(2, min=1, help="Parallel worker processes (one torch thread each).")):
    """Cache the frozen Whisper encoder's features of every sequence once (training reads them; `train`
    builds the cache itself when it is missing)."""
    from imitator.model.features import build
    build(corpus, variants=variants, seed=seed, workers=workers, log=typer.echo)



@app.command()
def train(corpus: Path = typer.Argument(..., help="Corpus directory (corpus/format.py layout)."),
          out: Path = typer.Option(..., "--out", help="Run directory (config.json, best.pt, last.pt, ...)."),
          minutes: float = typer.Option(_default(TrainConfig, "minutes"), help="Total wall-clock budget in minutes (counted across --resume)."),
          no_lip_loss: bool = typer.Option(False, "--no-lip-loss", help="Train without the lip-contact loss."),
          w_lip: float = typer.Option(_default(TrainConfig, "w_lip"), "--w-lip", min=0.0, help="Weight of the lip-contact loss (the paper: 5)."),
          resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt (optimizer state included)."),
          threads: int = typer.Option(_default(TrainConfig, "threads"), help="torch.set_num_threads."),
          batch_size: int = typer.Option(_default(TrainConfig, "batch_size"), help="Sequences per batch (the reference uses 1)."),
          epochs: int = typer.Option(_default(TrainConfig, "epochs"), help="Upper bound on epochs."),
          lr: float = typer.Option(_default(TrainConfig, "lr"), help="Adam learning rate."),
          lr_final_ratio: float = typer.Option(_default(TrainConfig, "lr_final_ratio"), help="Cosine-decay the lr over the time budget to lr * this (1 = constant)."),
          encoder: str = typer.Option(_default(ModelConfig, "encoder"), help="Audio encoder: whisper (frozen Whisper tiny.en + adapter; features cached once) | mel (from scratch) | wav2vec2 (needs --wav2vec2-path)."),
          wav2vec2_path: Optional[Path] = typer.Option(None, help="Local wav2vec2 model directory (no download)."),
          augment: bool = typer.Option(_default(TrainConfig, "augment"), "--augment/--no-augment", help="Audio augmentation for real voices."),
          seed: int = typer.Option(_default(TrainConfig, "seed"), help="Random seed."),
          feature_variants: int = typer.Option(_default(TrainConfig, "feature_variants"), min=0, help="Whisper encoder: channel-augmented copies per sequence in the feature cache."),
          exclude_family: Optional[list[str]] = typer.Option(None, "--exclude-family", help="Leave out speakers of this synthesiser family (e.g. kokoro); repeatable."),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the rich progress bar.")):
    """Train the Imitator prior autoregressively (best checkpoint by validation reconstruction)."""
    from imitator.model.train import train as run_train
    cfg = TrainConfig(minutes=minutes, use_lip_loss=not no_lip_loss, w_lip=w_lip, threads=threads, batch_size=batch_size,
                      epochs=epochs, lr=lr, lr_final_ratio=lr_final_ratio, augment=augment, seed=seed,
                      feature_variants=feature_variants, exclude_families=tuple(exclude_family or ()))
    mcfg = ModelConfig(encoder=encoder, wav2vec2_path=str(wav2vec2_path) if wav2vec2_path else None)
    run_train(corpus, out, cfg, mcfg, resume=resume, progress=progress)


@app.command("train-baseline")
def train_baseline_cmd(kind: str = typer.Argument(..., help="faceformer | voca"),
                       corpus: Path = typer.Argument(..., help="Corpus directory (corpus/format.py layout)."),
                       out: Path = typer.Option(..., "--out", help="Run directory (config.json with kind, best.pt, last.pt, ...)."),
                       minutes: float = typer.Option(_default(TrainConfig, "minutes"), help="Total wall-clock budget in minutes (counted across --resume)."),
                       resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt."),
                       threads: int = typer.Option(_default(TrainConfig, "threads"), help="torch.set_num_threads."),
                       batch_size: int = typer.Option(_default(TrainConfig, "batch_size"), help="Sequences per batch."),
                       epochs: int = typer.Option(_default(TrainConfig, "epochs"), help="Upper bound on epochs."),
                       lr: float = typer.Option(_default(TrainConfig, "lr"), help="Adam learning rate."),
                       lr_final_ratio: float = typer.Option(_default(TrainConfig, "lr_final_ratio"), help="Cosine-decay the lr over the time budget to lr * this (1 = constant)."),
                       w_vel: Optional[float] = typer.Option(None, help="Velocity-loss weight (default: faceformer 0, voca 10)."),
                       augment: bool = typer.Option(_default(TrainConfig, "augment"), "--augment/--no-augment", help="Audio augmentation (as imitator train)."),
                       seed: int = typer.Option(_default(TrainConfig, "seed"), help="Random seed."),
                       progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the rich progress bar.")):
    """Train a FaceFormer-style or VOCA-style baseline on the same audio encoder type and recipe (model/baselines)."""
    from imitator.model.baselines.config import KINDS
    if kind not in KINDS:
        raise typer.BadParameter(f"kind must be one of {', '.join(KINDS)}")
    from imitator.model.baselines.train import train_baseline
    cfg = TrainConfig(minutes=minutes, threads=threads, batch_size=batch_size, epochs=epochs, lr=lr,
                      lr_final_ratio=lr_final_ratio, augment=augment, seed=seed)
    train_baseline(kind, corpus, out, cfg, resume=resume, progress=progress, w_vel=w_vel)


@app.command()
def adapt(model: Path = typer.Option(..., "--model", help="Trained run directory."),
          reference: list[Path] = typer.Option(..., "--reference", help="Reference SEQ.npz (corpus format, .wav beside it); repeatable."),
          more: Optional[list[Path]] = typer.Argument(None, help="More reference SEQ.npz files."),
          out: Path = typer.Option(..., "--out", help="Profile directory to write."),
          threads: int = typer.Option(_default(AdaptConfig, "threads"), help="torch.set_num_threads."),
          stage1_steps: int = typer.Option(_default(AdaptConfig, "stage1_steps"), help="Style-only steps."),
          stage2_steps: int = typer.Option(_default(AdaptConfig, "stage2_steps"), help="Style + basis steps.")):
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
    typer.echo(f"profile written to {out}: {info['n_clips']} clips, {info['seconds']:.1f} s; "
               f"holdout loss generic {info['losses']['generic']['holdout']:.4f} -> "
               f"stage1 {info['losses']['stage1']['holdout']:.4f} -> stage2 {info['losses']['stage2']['holdout']:.4f} "
               f"({info['timings']['total_s']:.1f} s)")


# --- runtime / export / bench (owner: runtime) -------------------------------------------------
@app.command("export")
def export_cmd(src: Path = typer.Argument(..., help="Trained run directory (config.json, best.pt), or an adapted profile directory."),
               out: Optional[Path] = typer.Option(None, "--out", help="Model directory to write (runs only; a profile is exported in place)."),
               run: Optional[Path] = typer.Option(None, "--run", help="For a profile: the run it was adapted from (default: profile.json's source_model)."),
               which: str = typer.Option("best", help="Checkpoint: best or last."),
               style: Optional[str] = typer.Option(None, help="Bake this training style (index or name) instead of the mean style."),
               decoder_mode: Optional[str] = typer.Option(None, help="Force 'loop' or 'step' (default: the faster one, measured).")):
    """Export to ONNX for the runtime: a run -> DIR (encoder, viseme decoder step + Loop, motion decoder, basis,
    topology, metadata.json); a profile -> its motion_decoder.onnx + basis.npz."""
    import json as _json
    from imitator.export.model import export_model
    from imitator.export.profile import export_profile
    if (src / "style.npy").exists():                       # an adapted profile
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
def bench(model_dir: Optional[Path] = typer.Option(None, "--model", help="Exported model directory (default: assets/default_model, else a random-init model)."),
          out: Path = typer.Option(Path("benchmarks/results"), help="Directory for speed.json and speed.md."),
          threads: int = typer.Option(1, help="onnxruntime / torch threads (1: one request per core)."),
          long: bool = typer.Option(True, help="Also time 60 s and 300 s clips."),
          wav2vec2: bool = typer.Option(True, help="Also time a wav2vec2-base-sized encoder (random init) for context.")):
    """Speed benchmark: end-to-end ms for 10 s (decode + models + GLB), naive torch baseline, speedup, 60/300 s, RSS."""
    res = _benchmark("speed").run_benchmark(model_dir=model_dir, out_dir=out, threads=threads, long=long, wav2vec2=wav2vec2, log=typer.echo)
    typer.echo(f"e2e_ms_10s {res['e2e_ms_10s']:.1f}  naive_ms_10s {res['naive_ms_10s']:.1f}  "
               f"speedup {res['speedup_vs_naive']:.1f}x  -> {out / 'speed.json'}")


@app.command("bench-stream")
def bench_stream(model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
                 speech_dir: Path = typer.Option(Path("tests/data/real_speech_dev"), "--speech", help="Real clips with phones (X.wav + X.json)."),
                 out: Path = typer.Option(Path("benchmarks/results"), help="Directory for stream.json and stream.md."),
                 threads: int = typer.Option(2, min=1, help="The server's stream threads.")):
    """Live streaming: stream-vs-offline quality on real speech, latency per chunk size, concurrent real-time streams, memory."""
    res = _benchmark("stream").run(model_dir, speech_dir, out_dir=out, threads=threads, log=typer.echo)
    typer.echo(_benchmark("stream").markdown(res))
# --- end runtime / export / bench -------------------------------------------------------------


# --- video enrolment (owner: tracking) --------------------------------------------------------
@app.command("bench-video")
def bench_video(run: Path = typer.Option(default_run_dir(), "--run", help="Trained run (config.json + best.pt) for the profile comparison and the upload-to-ready time; skipped (and said so) when missing."),
                out: Path = typer.Option(Path("benchmarks/results"), help="Directory for video.json and video.md."),
                seconds: float = typer.Option(20.0, help="Length of the synthetic enrolment clip."),
                corpus: Path = typer.Option(Path("data/corpus"), help="Corpus whose test speakers provide the sentences."),
                speakers: int = typer.Option(4, min=1, help="How many of the corpus's test speakers get a fixture clip."),
                n_eval: int = typer.Option(8, help="Held-out sentences for the profile comparison."),
                stage1_steps: Optional[int] = typer.Option(None, help="Override AdaptConfig.stage1_steps (smoke runs only)."),
                stage2_steps: Optional[int] = typer.Option(None, help="Override AdaptConfig.stage2_steps (smoke runs only)."),
                w_lip: Optional[float] = typer.Option(None, "--w-lip", help="Override AdaptConfig.w_lip (0: the paper's adaptation loss).")):
    """Video enrolment benchmark on synthetic astronaut videos (known ground truth), one per test speaker:
    tracking accuracy (lifted and mediapipe-3-D geometry), profiles from video vs from the true mesh
    (l2_lip_mm, lipsync_mm), upload-to-ready time."""
    run_benchmark = _benchmark("video").run_benchmark
    cfg = None
    if stage1_steps is not None or stage2_steps is not None or w_lip is not None:
        over = {k: v for k, v in (("stage1_steps", stage1_steps), ("stage2_steps", stage2_steps), ("w_lip", w_lip))
                if v is not None}
        cfg = AdaptConfig.from_dict(over)
    res = run_benchmark(run=run, out_dir=out, seconds=seconds, corpus=corpus, n_eval=n_eval, log=typer.echo,
                        adapt_config=cfg, speakers=speakers)
    t = res["tracking"]
    typer.echo(f"lip-gap r {t['lip_gap_correlation']:.3f}  mediapipe {t['mediapipe_ms_per_frame']:.1f} ms/frame  "
               f"profile: {'measured' if res['profile'].get('available') else 'not measured'}  -> {out / 'video.json'}")


@app.command("bench-enrol")
def bench_enrol(out: Path = typer.Option(Path("benchmarks/results"), help="Directory for enrol.json and enrol.md."),
                speakers: int = typer.Option(8, min=2, help="Fresh synthetic speakers (the last one has a smiling identity)."),
                refs: int = typer.Option(4, min=1, help="Reference sentences per enrolment."),
                held_out: int = typer.Option(6, min=1, help="Held-out sentences scored per speaker."),
                seed: int = typer.Option(7717, help="Seed of the fresh speakers and their sentences (the corpus uses 0)."),
                threads: int = typer.Option(2, help="IMITATOR_THREADS for the service."),
                video: bool = typer.Option(True, "--video/--no-video", help="Also enrol each speaker from a rendered talking video.")):
    """Personalisation through the real HTTP service: fresh synthetic speakers enrolled from separate clips
    and from one joined clip, held-out sentences scored against the generic style (L2 lip, lip-sync,
    closure recall), upload-to-ready time."""
    res = _benchmark("enrol").run(out_dir=out, speakers=speakers, refs=refs, held_out=held_out, seed=seed,
                                  threads=threads, video=video, log=typer.echo)
    for label, s in res["summary"].items():
        typer.echo(f"{label}: L2 lip cut {s['mean_l2_lip_cut']:.1%}, lip-sync cut {s['mean_lipsync_cut']:.1%}, "
                   f"min closure recall {s['min_closure_recall']:.2f}, max ready {s['max_upload_to_ready_s']:.1f} s")
    typer.echo(f"-> {out / 'enrol.json'}")
# --- end video enrolment ----------------------------------------------------------------------


# --- service benchmark (owner: deploy) -------------------------------------------------------
@app.command("bench-service")
def bench_service(requests: int = typer.Option(20, "--requests", min=1, help="Sequential POST /v1/animations requests (after one warm-up)."),
                  concurrency: int = typer.Option(32, "--concurrency", min=1, help="Concurrent requests from the load generator."),
                  seconds: float = typer.Option(10.0, "--seconds", min=0.5, help="Length of the speech audio per request."),
                  threads: int = typer.Option(1, help="IMITATOR_THREADS for the service (onnxruntime threads per animation)."),
                  max_concurrent: int = typer.Option(1, help="IMITATOR_MAX_CONCURRENT_ANIMATIONS for the service."),
                  model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
                  out: Path = typer.Option(Path("benchmarks/results"), help="Directory for service.json and service.md.")):
    """Service benchmark: starts the real API on loopback; idle RSS, torch-not-loaded check, sequential
    10 s audio -> GLB latency (p50/p90/p99), and concurrent requests (all must succeed)."""
    res = _benchmark("service").run_benchmark(out_dir=out, requests=requests, concurrency=concurrency, seconds=seconds,
                        model_dir=model_dir, threads=threads, max_concurrent=max_concurrent, log=typer.echo)
    s, c = res["sequential"]["post_ms"], res["concurrent"]
    typer.echo(f"idle RSS {res['rss']['after_warmup']['rss_mb']} MB  sequential p50 {s['p50']} ms  "
               f"concurrent {c['ok']}/{c['requests']} ok, p99 {c['latency_ms'].get('p99')} ms  -> {out / 'service.json'}")
    missed = [k for k, v in res["checks"].items() if not v]
    if missed:
        typer.echo(f"not met: {missed}", err=True)
    if not (res["checks"]["torch_not_loaded"] and res["checks"]["concurrent_all_ok"]):
        raise typer.Exit(1)   # correctness failures; missed performance targets are only reported
# --- end service benchmark --------------------------------------------------------------------


@app.command("bench-fleet")
def bench_fleet(out: Path = typer.Option(Path("benchmarks/results"), help="Directory for fleet.json and fleet.md."),
                animations: int = typer.Option(200, min=4, help="Animations in the fault run."),
                enrolments: int = typer.Option(16, min=2, help="Enrolments in the fault run."),
                profiles: int = typer.Option(8, min=1, help="Profiles the fault run's enrolments go to."),
                concurrency: int = typer.Option(4, min=1, help="Concurrent animation clients.")):
    """Fleet mode on real PostgreSQL, RabbitMQ, `imitator serve` replicas and `imitator worker`s: animation
    throughput with 1 and 2 replicas, enrolment throughput with 1 and 2 workers, and the fault run (a worker and a
    replica kill -9'd, the broker restarted with rabbitmqctl) with its checks, counts and recovery times."""
    fleet = _benchmark("fleet")
    res = fleet.run(out, animations=animations, enrolments=enrolments, profiles=profiles, concurrency=concurrency)
    typer.echo(fleet.markdown(res))
    if not all(res["fault_run"]["checks"].values()):
        raise typer.Exit(1)


@app.command()
def evaluate(corpus: Path = typer.Argument(..., help="Corpus with test speakers (and labels)."),
             model: Path = typer.Option(..., "--model", help="Trained run (with the lip loss)."),
             model_no_lip: Optional[Path] = typer.Option(None, "--model-no-lip", help="Run trained without the lip term."),
             out: Path = typer.Option(Path("benchmarks/results"), help="Where quality.json/.md and the figure go."),
             pool: int = typer.Option(20, help="Reference pool per test speaker (the rest is evaluation)."),
             threads: int = typer.Option(2, help="torch threads."),
             voca: Optional[Path] = typer.Option(None, "--voca", help="VOCA baseline run (imitator train-baseline voca)."),
             faceformer: Optional[Path] = typer.Option(None, "--faceformer", help="FaceFormer baseline run."),
             baselines_only: bool = typer.Option(False, "--baselines-only", help="Only score --voca/--faceformer and merge their rows into the existing quality.json.")):
    """Quality benchmark: generic vs adapted (1/4/10/20 refs), style-only and no-lip-loss ablations."""
    quality = _benchmark("quality")
    EvalConfig, add_baseline_rows, run_evaluation = quality.EvalConfig, quality.add_baseline_rows, quality.run_evaluation
    baselines = {k: v for k, v in (("voca", voca), ("faceformer", faceformer)) if v is not None}
    cfg = EvalConfig(corpus=corpus, run=model, run_no_lip=model_no_lip, out_dir=out, pool=pool,
                     threads=threads, baseline_runs=baselines)
    if baselines_only:
        if not baselines:
            raise typer.BadParameter("--baselines-only needs --voca and/or --faceformer")
        add_baseline_rows(cfg)
    else:
        run_evaluation(cfg)
    print((out / "quality.md").read_text())


@app.command("bench-arkit")
def bench_arkit(model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
                corpus: Optional[Path] = typer.Option(Path("data/corpus"), help="Corpus whose test speakers are animated (skipped if missing)."),
                speech_dir: Optional[Path] = typer.Option(Path("tests/data/real_speech_dev"), "--speech", help="Real clips with phones (skipped if missing)."),
                out: Path = typer.Option(Path("benchmarks/results"), help="Where arkit.json/.md go.")):
    """ARKit-52 weights: reconstruction error of the lips, closures kept, solve time (300 s under 1 s)."""
    res = _benchmark("arkit").run(model_dir, corpus if corpus and corpus.exists() else None,
                                  speech_dir if speech_dir and speech_dir.exists() else None, out_dir=out, log=typer.echo)
    typer.echo(_benchmark("arkit").markdown(res))


@app.command("evaluate-speech")
def evaluate_speech(speech_dir: Path = typer.Argument(..., help="Directory of real clips: X.wav + X.json phones (e.g. ../shared/real-speech-dev)."),
                    model: Optional[list[str]] = typer.Option(None, "--model", help="LABEL=DIR or DIR of an exported model; repeatable (default: the shipped model)."),
                    out: Path = typer.Option(Path("benchmarks/results"), help="Where real_speech.json/.md go."),
                    festival: int = typer.Option(16, min=0, help="Fresh festival sentences (the held-out synthesiser family); 0 skips them."),
                    threads: int = typer.Option(2, min=1, help="onnxruntime threads."),
                    channels: bool = typer.Option(True, "--channels/--no-channels", help="Also score the clips through degraded channels (codecs, telephone, noise, reverb)."),
                    text: bool = typer.Option(False, "--text", help="Also score transcript-assisted animation (each clip's .txt / json text; and another clip's, which must be refused)."),
                    corpus: Optional[Path] = typer.Option(None, "--corpus", help="With --text: the corpus whose test speakers give the synthetic L2 lip with and without text."),
                    name: str = typer.Option("real_speech", help="Result file name (without extension).")):
    """Real-speech benchmark: closure recall at m/b/p, open-vowel rate and contrast on real clips, and the
    held-out festival family, for each model variant (runtime/ONNX path)."""
    variants = {}
    for spec in model or [f"shipped={default_model_dir()}"]:
        label, _, d = spec.rpartition("=")
        d = Path(d)
        if not (d / "metadata.json").exists():
            raise typer.BadParameter(f"{d} is not an exported model directory (no metadata.json)")
        variants[label or d.name] = d
    _benchmark("real_speech").run(speech_dir, variants, out_dir=out, festival=festival, threads=threads,
                                  log=typer.echo, name=name, channels=channels, text=text, corpus=corpus)
    typer.echo((out / f"{name}.md").read_text())


OUTPUT_FORMATS = {".glb": "glb", ".npz": "npz", ".json": "phones", ".csv": "livelink"}


@app.command()
def animate(audio: Path = typer.Argument(..., help="Speech: wav, flac, ogg/opus, mp3, m4a/aac or webm."),
            out: Path = typer.Option(..., "--out", help="Output file: .glb, .npz, .json (phones and words with times) or .csv (Live Link Face)."),
            fmt: Optional[str] = typer.Option(None, "--format", help="glb | npz | phones | arkit | livelink | visemes (default: from --out's extension)."),
            targets: str = typer.Option("basis", "--targets", help="GLB morph targets: basis (exact) or arkit (the 52 ARKit-named shapes)."),
            profile: Optional[Path] = typer.Option(None, "--profile", help="Exported profile directory (default: the generic style)."),
            text: Optional[str] = typer.Option(None, "--text", help="The transcript: every m/b/p then closes on its aligned phones."),
            text_file: Optional[Path] = typer.Option(None, "--text-file", help="Read the transcript from this UTF-8 file."),
            model_dir: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory."),
            threads: int = typer.Option(1, help="onnxruntime threads.")):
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
        raise typer.BadParameter(f"{model_dir} is not an exported model (no metadata.json); run `imitator export RUN --out DIR`")
    if profile is not None and not (profile / "motion_decoder.onnx").exists():
        raise typer.BadParameter(f"{profile} has no motion_decoder.onnx; run `imitator export {profile} --run RUN` first")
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


@app.command()
def ship(run: Path = typer.Argument(..., help="Trained run directory."),
         corpus: Path = typer.Option(..., "--corpus", help="The corpus it was trained on (its val speakers pick the generic style)."),
         out: Path = typer.Option(default_run_dir(), "--out", help="Where the shipped model goes.")):
    """Package a run as the shipped default model: slim checkpoint, generic style chosen on val, ONNX export."""
    from imitator.shipping.ship import ship as run_ship
    run_ship(run, corpus, out, log=typer.echo)


@app.command("expression-basis")
def expression_basis(corpus: Path = typer.Option(..., "--corpus", help="Corpus whose training speakers' motion spans the basis."),
                     model: Path = typer.Option(default_model_dir(), "--model", help="Exported model directory to add expression_basis.npz to."),
                     components: int = typer.Option(40, min=1, help="Principal components kept.")):
    """Add the expression basis that video enrolment's 2-D -> 3-D lift uses to an exported model (`ship` does this)."""
    from imitator.shipping.ship import add_expression_basis
    if not (model / "metadata.json").exists():
        raise typer.BadParameter(f"{model} is not an exported model directory (no metadata.json)")
    add_expression_basis(model, corpus, components, log=typer.echo)


if __name__ == "__main__":
    app()
