"""Enrolment clips past Whisper's 30 s (issue 35, item 7: a 33.6 s clip with sound throughout failed with an
IndexError, the positional table indexed past its end). The torch encoder now windows such a clip as the runtime
does (model/audio_encoder.py, WhisperAdapterEncoder.windowed), and clips up to 30 s are encoded as before."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harness.random_run import make_random_run  # noqa: E402
from imitator.model.config import AdaptConfig, ModelConfig  # noqa: E402
from imitator.model.whisper import log_mel_torch  # noqa: E402

SR, FPS = 16000, 30


def pauseless(seconds: float, seed: int = 0) -> np.ndarray:
    """Voiced, syllable-rate speech-like audio whose envelope never falls to silence: no pause to split at."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    phase = 2 * np.pi * np.cumsum(130 + 25 * np.sin(2 * np.pi * 0.4 * t)) / SR
    voiced = sum(np.sin(k * phase) / k for k in range(1, 10))
    env = 0.35 + 0.65 * np.clip(np.sin(2 * np.pi * np.cumsum(4 + np.sin(2 * np.pi * 0.13 * t)) / SR), 0, None)
    return (0.3 * voiced * env + 0.01 * rng.standard_normal(t.size)).astype(np.float32)


@pytest.fixture(scope="module")
def whisper_model(tmp_path_factory):
    from imitator.export.model import export_model
    from imitator.model.imitator import load_run

    root = tmp_path_factory.mktemp("long")
    run = make_random_run(root / "run", ModelConfig(encoder="whisper"), seed=1)
    model_dir = export_model(run, root / "model", progress=lambda *_: None)
    model, _ = load_run(run)
    return run, model_dir, model


@pytest.fixture(scope="module")
def clip60():
    from imitator.model.split import pause_centres

    audio = pauseless(60.0)
    assert len(pause_centres(audio, SR)) == 0  # the adaptation cannot split it: one 60 s piece
    return audio


def test_clips_up_to_30s_are_encoded_exactly_as_before(whisper_model):
    _, _, model = whisper_model
    enc = model.audio_encoder
    audio = pauseless(30.0, seed=2)  # 3000 mel frames: Whisper's whole positional table
    with torch.no_grad():
        mel = log_mel_torch(torch.from_numpy(audio))[None]
        before = enc.adapt(enc.whisper(mel), 900)  # the single pass the encoder always made
        now = model.encode(torch.from_numpy(audio)[None], 900)
        assert torch.equal(now, before)
        assert torch.equal(enc.whisper.encode(mel), enc.whisper(mel))


@pytest.mark.slow
def test_a_60s_pauseless_clip_matches_the_runtime_encoder(whisper_model, clip60):
    from imitator.runtime.animator import Animator, mel_positions

    _, model_dir, model = whisper_model
    T = 60 * FPS
    with torch.no_grad():
        ours = model.encode(torch.from_numpy(clip60)[None], T)[0].numpy()
        ours_p = torch.softmax(model.audio_encoder.last_phone_logits[0], -1).numpy()
    anim = Animator(model_dir, threads=1)
    mel, n_source = anim.encoder_input(clip60)
    theirs, wins = anim.encode_all(mel, mel_positions(n_source, T, anim.meta.get("mel_grid")))
    assert len(wins) == 4 and np.isfinite(ours).all()
    d = anim.d
    assert ours.shape == theirs[:, :d].shape == (T, d)
    assert np.abs(theirs[:, :d]).max() > 0.5  # real features, not zeros, are compared
    # measured: 5.1e-6 (features) and 3.1e-7 (phone probabilities), float32 ONNX against torch
    assert np.abs(ours - theirs[:, :d]).max() < 5e-5
    assert np.abs(ours_p - theirs[:, d:]).max() < 1e-5


@pytest.mark.slow
def test_the_whisper_features_of_a_60s_clip_are_windowed(whisper_model, clip60):
    """The feature cache's path (model/features.py): past 30 s, windows with 3 s of context, crossfaded."""
    _, _, model = whisper_model
    w = model.audio_encoder.whisper
    with torch.no_grad():
        mel = log_mel_torch(torch.from_numpy(clip60))[None]
        f = w.encode(mel)
        assert f.shape == (1, 3000, 384) and torch.isfinite(f).all()
        first = w(mel[..., : 2 * 1166])  # the first window with its context, in one pass
        assert torch.equal(f[:, :950], first[:, :950])


@pytest.mark.slow
def test_adapt_profile_takes_a_60s_pauseless_clip(whisper_model, clip60, tmp_path):
    from imitator.face.topology import Topology
    from imitator.model.adapt import ReferenceClip, adapt_profile
    from imitator.runtime.profile import Profile

    run, _, _ = whisper_model
    tpl = Topology.load(run / "topology.npz").template.astype(np.float32)
    rng = np.random.default_rng(0)
    T = 60 * FPS
    wobble = np.sin(np.arange(T) / FPS * 2 * np.pi * 3)[:, None, None] * 1e-3
    verts = (tpl[None] + wobble * rng.standard_normal(tpl.shape).astype(np.float32)).astype(np.float32)
    out = adapt_profile(
        run,
        [ReferenceClip(verts, clip60, template=tpl)],
        tmp_path / "p",
        config=AdaptConfig(threads=2, stage1_steps=5, stage2_steps=5),
    )
    info = Profile.load(out).info
    assert info["n_clips"] == 1 and abs(info["clip_seconds"][0] - 60.0) < 0.05
