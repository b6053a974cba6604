"""Training tests on a tiny fake corpus: data/batching, loss decreases, run files, resume, CLI."""

import json

import numpy as np
import pytest
import torch

from harness.fake_corpus import make_fake_corpus
from imitator.model.config import ModelConfig, TrainConfig
from imitator.model.data import CorpusData, batch_indices, collate
from imitator.model.imitator import Imitator, load_run
from imitator.model.losses import imitator_loss
from imitator.model.train import evaluate, train

torch.set_num_threads(1)

SMALL = dict(encoder="mel", mel_channels=32, mel_transformer_layers=1, mel_ff=64, mel_conv_layers=2)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_fake_corpus(tmp_path_factory.mktemp("corpus"), n_train=3, n_val=1, n_test=1, seqs_per_speaker=3)


def test_data_styles_splits_and_batches(corpus):
    data = CorpusData(corpus)
    assert data.style_names == ["train0", "train1", "train2"]
    assert [e.style for e in data.examples["train"]] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert all(e.style == -1 for e in data.examples["val"] + data.examples["test"])
    for e in data.examples["train"]:
        assert len(e.audio) == round(e.num_frames * 16000 / 30) and e.has_labels and e.lip_weights.max() > 0
    b = collate([e.as_dict() for e in data.examples["train"][:3]])
    T = max(e.num_frames for e in data.examples["train"][:3])
    assert b["vertices"].shape == (3, T, 30, 3) and b["audio"].shape == (3, round(T * 16000 / 30))
    assert b["mask"].sum(1).tolist() == [e.num_frames for e in data.examples["train"][:3]]
    batches = batch_indices([e.num_frames for e in data.examples["train"]], 4, np.random.default_rng(0))
    assert sorted(i for bb in batches for i in bb) == list(range(9))


def test_training_reduces_loss_and_writes_run(corpus, tmp_path):
    torch.manual_seed(0)
    data = CorpusData(corpus, splits=("train",))
    cfg = TrainConfig(epochs=12, minutes=2, threads=1, lr=2e-3, augment=False, batch_size=3, seed=0)
    mcfg = ModelConfig(**SMALL)

    def train_loss(model):
        model.eval()
        b = collate([e.as_dict() for e in data.examples["train"]])
        with torch.no_grad():
            out = model.forward_autoregressive(
                b["audio"], b["num_frames"], b["style"], b["template"], audio_lengths=b["audio_lengths"]
            )
        return float(imitator_loss(out["vertices"], b["vertices"], b["mask"], b["lip_weights"], scale=1000.0)["total"])

    torch.manual_seed(cfg.seed)
    before = train_loss(Imitator(ModelConfig(**SMALL, num_vertices=30, n_styles=3)))
    run = tmp_path / "run"
    train(corpus, run, cfg, mcfg, progress=False, log=lambda *a: None)
    for f in ("best.pt", "last.pt", "config.json", "topology.npz", "train_log.jsonl"):
        assert (run / f).exists(), f
    model, meta = load_run(run, "last")
    assert meta["styles"] == ["train0", "train1", "train2"] and meta["model"]["num_vertices"] == 30
    assert meta["train"]["lr"] == 2e-3
    after = train_loss(model)
    assert after < 0.7 * before, (before, after)
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 12 and log[-1]["step"] == 36
    assert all(np.isfinite(r["val_recon"]) for r in log)
    best = torch.load(run / "best.pt", weights_only=False)
    assert best["best_val"] == min(r["val_recon"] for r in log)

    # resume: continues from last.pt with the optimizer state, appends to the log
    cfg2 = TrainConfig(epochs=14, minutes=2, threads=1)
    train(corpus, run, cfg2, resume=True, progress=False, log=lambda *a: None)
    log2 = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert len(log2) == 14 and log2[-1]["epoch"] == 14 and log2[-1]["step"] == 42
    last = torch.load(run / "last.pt", weights_only=False)
    assert last["train_config"]["lr"] == 2e-3 and "state" in last["optimizer"]


@pytest.mark.slow
def test_time_budget_stops_training(corpus, tmp_path):
    train(
        corpus,
        tmp_path / "run",
        TrainConfig(epochs=1000, minutes=0.05, threads=1),
        ModelConfig(**SMALL),
        progress=False,
        log=lambda *a: None,
    )
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert last["epoch"] < 1000 and (tmp_path / "run" / "best.pt").exists()


def test_evaluate_picks_best_training_style(corpus, tmp_path):
    data = CorpusData(corpus)
    torch.manual_seed(0)
    m = Imitator(ModelConfig(**SMALL, num_vertices=30, n_styles=3))
    torch.nn.init.normal_(m.motion_decoder.basis.weight, std=1e-3)
    ev = evaluate(m, data.examples["val"])
    assert ev["n_val"] == 3 and all(0 <= k < 3 for k in ev["val_styles"])
    assert np.isfinite(ev["val_recon"]) and np.isfinite(ev["val_recon_mean_style"])
    # the chosen style is the best of the training styles for every sequence
    for k in range(3):
        for e in data.examples["val"]:
            e.style = k
        assert ev["val_recon"] <= evaluate(m, data.examples["val"], own_style=True)["val_recon"] + 1e-6


@pytest.mark.slow
def test_cli_train(corpus, tmp_path):
    from typer.testing import CliRunner

    from imitator.cli import app

    res = CliRunner().invoke(
        app,
        [
            "train",
            str(corpus),
            "--out",
            str(tmp_path / "run"),
            "--minutes",
            "0.1",
            "--epochs",
            "1",
            "--no-lip-loss",
            "--threads",
            "1",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["train"]["use_lip_loss"] is False
