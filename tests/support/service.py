"""Shared helpers for the service tests (no tests here): a real uvicorn server on a free loopback
port in a background thread, a fake exported-model directory, and audio/clip generators."""

from __future__ import annotations

import io
import json
import os
import socket
import struct
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from harness.audio import speech as speech_like  # noqa: F401  (speech-like audio; shared with the benchmarks)
from harness.audio import wav_bytes  # noqa: F401  (16-bit PCM WAV; shared with the benchmarks)

SR = 16000
KEY_A = "test-key-alpha"
KEY_B = "test-key-bravo"
FAKE_V = 30


def make_fake_model_dir(root: Path, num_vertices: int = FAKE_V) -> Path:
    """metadata.json + topology.npz only: enough for enrolment validation; not loadable by the Animator."""
    from harness.fake_corpus import fake_topology

    d = Path(root) / "fake_model"
    d.mkdir(parents=True, exist_ok=True)
    fake_topology(num_vertices).save(d / "topology.npz")
    (d / "metadata.json").write_text(
        json.dumps(
            {"model_version": "fake", "fps": 30, "sample_rate": SR, "topology": "fake", "num_basis": 64, "files": {}}
        )
    )
    return d


def settings_for(tmp: Path, model_dir: Path, **kw):
    from imitator.service.settings import Settings

    run_dir = Path(tmp) / "fake_run"  # enrolment needs a training run dir; the test pipelines never read it
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text("{}")
    base = dict(data_dir=tmp / "data", model_dir=model_dir, api_keys=[KEY_A, KEY_B], workers=1, run_dir=run_dir)
    base.update(kw)
    return Settings(**base)


@contextmanager
def running_server(settings, announce=None):
    """Start the real app under uvicorn on 127.0.0.1:<free port>; yields the base URL."""
    import uvicorn

    from imitator.service.app import create_app

    app = create_app(settings, announce=announce or (lambda m: None))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    from imitator.service.cli import uvicorn_config

    server = uvicorn.Server(uvicorn_config(app, settings, log_level="warning", lifespan="on"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    deadline = time.time() + 30
    while not server.started:
        if not t.is_alive() or time.time() > deadline:
            raise RuntimeError("server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        t.join(timeout=20)
        sock.close()


def auth(key: str = KEY_A) -> dict:
    return {"Authorization": f"Bearer {key}"}


def float_wav_bytes(samples: np.ndarray, sr: int = SR) -> bytes:
    """IEEE-float WAV (format 3): can carry NaN."""
    data = np.asarray(samples, "<f4").tobytes()
    fmt = struct.pack("<HHIIHH", 3, 1, sr, sr * 4, 4, 32)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(data)) + data
    return b"RIFF" + struct.pack("<I", len(body)) + body


def clip_npz(
    seconds: float = 4.0,
    fps: float = 30,
    num_vertices: int = FAKE_V,
    template: bool = True,
    scale: float = 1.0,
    nan: bool = False,
    seed: int = 0,
    drop=(),
    **extra,
) -> bytes:
    rng = np.random.default_rng(seed)
    T = int(round(seconds * fps))
    tpl = (rng.standard_normal((num_vertices, 3)) * 0.03).astype(np.float32)
    verts = tpl[None] + 0.002 * rng.standard_normal((T, num_vertices, 3)).astype(np.float32)
    verts = (verts * scale).astype(np.float32)
    if nan:
        verts[T // 2, 3, 1] = np.nan
    arrays = {"vertices": verts, "fps": np.float32(fps)}
    if template:
        arrays["template"] = tpl
    arrays.update(extra)
    for k in drop:
        arrays.pop(k, None)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def fail_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Enrolment pipeline for tests: reports progress, then fails like a bad adaptation would."""
    progress("adapting: stage1", 0.3)
    raise ValueError("reference clip too static to adapt (test pipeline)")


def crash_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Enrolment pipeline for tests: the worker process dies mid-adaptation."""
    progress("adapting: stage1", 0.2)
    os._exit(3)


def copy_generic_pipeline(run_dir, model_dir, clips, out_dir, progress, **kw):
    """Enrolment pipeline for tests: 'adapts' by copying the generic motion decoder and basis."""
    import shutil

    progress("adapting: stage1", 0.5)
    for name in ("motion_decoder.onnx", "basis.npz"):
        shutil.copy(Path(model_dir) / name, Path(out_dir) / name)
    progress("exporting", 0.9)


TINY_MODEL_CONFIG = dict(
    encoder="mel",
    n_styles=2,
    d_model=32,
    heads=2,
    ff=32,
    n_motion_layers=1,
    n_mels=40,
    mel_channels=32,
    mel_conv_layers=1,
    mel_transformer_layers=1,
    mel_heads=2,
    mel_ff=32,
    n_phones=0,
)
TINY_ADAPT_CONFIG = {"stage1_steps": 6, "stage2_steps": 6, "threads": 1, "patience": 100}


_TINY: dict = {}


def tiny_model() -> tuple[Path, Path]:
    """build_tiny_model once per test session (in a temp dir removed at exit)."""
    if "paths" not in _TINY:
        import atexit
        import shutil
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="imitator-tiny-model-"))
        atexit.register(shutil.rmtree, root, True)
        _TINY["paths"] = build_tiny_model(root)
    return _TINY["paths"]


def build_tiny_model(root: Path, num_vertices: int = FAKE_V) -> tuple[Path, Path]:
    """A random-init run (export.random_run) exported with export.model: (run_dir, model_dir).
    Built in a subprocess so the test process itself does not need torch loaded."""
    import subprocess
    import sys

    root = Path(root)
    code = f"""
from pathlib import Path
from imitator.model.config import ModelConfig
from harness.fake_corpus import fake_topology
from harness.random_run import make_random_run
from imitator.export.model import export_model
run = make_random_run(Path({str(root / "run")!r}), ModelConfig(**{TINY_MODEL_CONFIG!r}),
                      topology=fake_topology({num_vertices}))
export_model(run, Path({str(root / "export")!r}), progress=lambda *a, **k: None)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"tiny model build failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return root / "run", root / "export"


def runtime_available() -> bool:
    import importlib.util

    return all(
        importlib.util.find_spec(m) is not None
        for m in ("imitator.runtime.animator", "imitator.export.model", "imitator.model.adapt")
    )


def standby_pids(data_dir: Path) -> list[int]:
    """Live standby enrolment workers (service/standby.py) of the dispatcher with this data directory."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if (
            b"imitator.service.worker" in argv
            and b"--standby" in argv
            and str(data_dir).encode() in argv
            and state != "Z"
        ):
            found.append(int(proc.name))
    return found
