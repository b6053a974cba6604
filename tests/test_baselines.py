"""Baselines (model/baselines): FaceFormer-style and VOCA-style shapes, zero-init, the periodic ALiBi
bias, exact KV cache vs naive prefix recomputation, padding, training, loading, CLI, evaluate row."""

import json
import math

import numpy as np
import pytest
import torch

from harness.fake_corpus import make_fake_corpus
from imitator.model.baselines import Baseline, build_baseline, decode_styles, load_baseline
from imitator.model.baselines.config import BaselineConfig
from imitator.model.baselines.faceformer import FaceFormer, alibi_slopes, periodic_bias
from imitator.model.baselines.train import evaluate_baseline, train_baseline
from imitator.model.config import ModelConfig, TrainConfig
from imitator.model.data import CorpusData, collate
from imitator.model.losses import imitator_loss

torch.set_num_threads(1)

SMALL = dict(encoder="mel", mel_channels=32, mel_transformer_layers=1, mel_ff=64, mel_conv_layers=2)


def small_cfg(**kw):
    return ModelConfig(**SMALL, num_vertices=30, n_styles=3, **kw)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_fake_corpus(tmp_path_factory.mktemp("corpus"), n_train=3, n_val=1, n_test=1, seqs_per_speaker=3)


@pytest.fixture(scope="module")
def batch(corpus):
    data = CorpusData(corpus, splits=("train",))
    return collate([e.as_dict() for e in data.examples["train"][:3]])


@pytest.mark.parametrize("kind", ["faceformer", "voca"])
def test_shapes_and_zero_init_gives_template(kind, batch):
    torch.manual_seed(0)
    m = build_baseline(small_cfg(), BaselineConfig(kind)).eval()
    with torch.no_grad():
        out = m(batch["audio"], batch["num_frames"], batch["style"], batch["template"], batch["audio_lengths"])
    y = out["vertices"]
    assert y.shape == (3, batch["num_frames"], 30, 3)
    assert torch.equal(y, batch["template"].unsqueeze(1).expand_as(y))
    assert out["phone_logits"].shape == (3, batch["num_frames"], 40)
    p = m.num_parameters()
    assert p["total"] == p["audio_encoder"] + p["decoder"] > 0


def test_alibi_slopes_and_bias_by_hand():
    assert torch.allclose(alibi_slopes(4), torch.tensor([1 / 4, 1 / 16, 1 / 64, 1 / 256]))
    slopes = torch.tensor([1.0, 0.5])
    b = periodic_bias(torch.arange(5), torch.arange(5), slopes, period=2)
    inf = float("-inf")
    # B(i,j) = -floor((i-j)/2) for j <= i
    want = torch.tensor(
        [[0, inf, inf, inf, inf], [0, 0, inf, inf, inf], [-1, 0, 0, inf, inf], [-1, -1, 0, 0, inf], [-2, -1, -1, 0, 0]]
    )
    assert torch.equal(b[0], want) and torch.equal(b[1], want * 0.5)
    # FaceFormer's init_biased_mask construction (ported) gives the same matrix
    L, p, s4 = 7, 3, alibi_slopes(4)
    bias = torch.arange(start=0, end=L, step=p).unsqueeze(1).repeat(1, p).view(-1) // p
    bias = -torch.flip(bias, dims=[0])
    alibi = torch.zeros(L, L)
    for i in range(L):
        alibi[i, : i + 1] = bias[-(i + 1) :]
    alibi = s4.view(-1, 1, 1) * alibi.unsqueeze(0)
    mask = (torch.triu(torch.ones(L, L)) == 1).transpose(0, 1)
    mask = mask.float().masked_fill(mask == 0, inf).masked_fill(mask == 1, 0.0)
    assert torch.equal(periodic_bias(torch.arange(L), torch.arange(L), s4, p), mask.unsqueeze(0) + alibi)
    # the cached step's row equals the full matrix's last row
    assert torch.equal(
        periodic_bias(torch.tensor([6]), torch.arange(7), s4, p)[:, 0], (mask.unsqueeze(0) + alibi)[:, 6]
    )


def test_faceformer_cache_equals_naive_prefix_recompute():
    torch.manual_seed(0)
    m = FaceFormer(small_cfg(), BaselineConfig("faceformer", period=4)).eval()
    torch.nn.init.normal_(m.out.weight, std=0.05)  # make the fed-back motion matter
    torch.nn.init.normal_(m.out.bias, std=0.05)
    feats = torch.randn(2, 11, 64)
    sv = m.style_vector(torch.tensor([0, 2]))
    with torch.no_grad():
        cached = m.generate(feats, sv)
        naive = m.generate_naive(feats, sv)
        # teacher-forced full pass on the generated tokens reproduces both
        y = cached.view(2, 11, -1)
        tokens = torch.cat([sv.unsqueeze(1), m.motion_map(y[:, :-1]) + sv.unsqueeze(1)], 1)
        full = m.decode_full(tokens, m.cross_out(m.cross_v(feats))).view_as(cached)
    assert cached.abs().max() > 1e-2
    assert (cached - naive).abs().max() < 1e-5 and (cached - full).abs().max() < 1e-5


def test_voca_padded_item_predicts_as_alone(batch):
    torch.manual_seed(0)
    m = build_baseline(small_cfg(), BaselineConfig("voca")).eval()
    torch.nn.init.normal_(m.decoder.weight, std=0.05)
    with torch.no_grad():
        y = m(batch["audio"], batch["num_frames"], batch["style"], batch["template"], batch["audio_lengths"])[
            "vertices"
        ]
        for i in range(3):
            T = int(batch["mask"][i].sum())
            S = int(batch["audio_lengths"][i])
            yi = m(batch["audio"][i : i + 1, :S], T, batch["style"][i : i + 1], batch["template"][i : i + 1])[
                "vertices"
            ]
            assert (y[i, :T] - yi[0]).abs().max() < 1e-5
        # all styles at once == one style at a time
        feats = m.features(batch["audio"], batch["num_frames"], batch["audio_lengths"])
        allk = decode_styles(m, feats, batch["template"], [0, 1, 2])
        one = m.decode(feats, torch.full((3,), 2), batch["template"])
        assert (allk[2] - one).abs().max() < 1e-6


def _loss(model, corpus):
    data = CorpusData(corpus, splits=("train",))
    b = collate([e.as_dict() for e in data.examples["train"]])
    model.eval()
    with torch.no_grad():
        y = model(b["audio"], b["num_frames"], b["style"], b["template"], b["audio_lengths"])["vertices"]
    return float(imitator_loss(y, b["vertices"], b["mask"], None, 1.0, 0.0, 0.0, 1000.0)["mse"])


@pytest.mark.parametrize("kind", ["faceformer", "voca"])
@pytest.mark.slow
def test_training_reduces_loss_writes_run_and_loads(kind, corpus, tmp_path):
    # zero-init output = the template, already a good fit of the fake corpus's ~1 mm motion; the first
    # Adam steps overshoot (the output layer is in metres), so the test checks the descent after that
    lr = {"faceformer": 1e-4, "voca": 1e-3}[kind]
    cfg = TrainConfig(epochs=10, minutes=1, threads=1, lr=lr, augment=False, batch_size=3, seed=0)
    run = tmp_path / kind
    train_baseline(kind, corpus, run, cfg, ModelConfig(**SMALL), progress=False, log=lambda *a: None)
    for f in ("best.pt", "last.pt", "config.json", "topology.npz", "train_log.jsonl"):
        assert (run / f).exists(), f
    meta = json.loads((run / "config.json").read_text())
    assert meta["kind"] == kind and meta["styles"] == ["train0", "train1", "train2"]
    assert meta["train"]["w_vel"] == {"faceformer": 0.0, "voca": 10.0}[kind] and meta["train"]["use_lip_loss"] is False
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 10 and log[-1]["step"] == 30 and all(np.isfinite(r["val_recon"]) for r in log)
    assert log[-1]["train_mse"] < 0.5 * log[0]["train_mse"], [r["train_mse"] for r in log]
    best = torch.load(run / "best.pt", weights_only=False)
    assert best["best_val"] == min(r["val_recon"] for r in log) and best["kind"] == kind
    bl = load_baseline(run, "last")
    assert isinstance(bl, Baseline) and bl.kind == kind
    assert _loss(bl.model, corpus) < 0.5 * log[0]["train_mse"]
    data = CorpusData(corpus, splits=("test",))
    e = data.examples["test"][0]
    y = bl.predict(e.audio, e.template, 1)
    assert y.shape == (e.num_frames, 30, 3) and np.isfinite(y).all()
    allk = bl.predict_styles(e.audio, e.template)
    assert allk.shape == (3, e.num_frames, 30, 3) and np.abs(allk[1] - y).max() < 1e-5
    assert np.abs(bl.predict_naive(e.audio, e.template, 1) - y).max() < 1e-5
    ev = evaluate_baseline(bl.model, data.examples["test"])
    assert ev["n_val"] == 3 and all(0 <= k < 3 for k in ev["val_styles"])


@pytest.mark.slow
def test_cli_train_baseline_and_evaluate_row(corpus, tmp_path):
    from typer.testing import CliRunner

    from benchmarks.quality import _load_test_speakers, baseline_best_style_row
    from imitator.cli import app
    from imitator.corpus import format as cf

    run = tmp_path / "voca"
    res = CliRunner().invoke(
        app,
        [
            "train-baseline",
            "voca",
            str(corpus),
            "--out",
            str(run),
            "--minutes",
            "0.2",
            "--epochs",
            "1",
            "--threads",
            "1",
            "--lr",
            "1e-3",
            "--lr-final-ratio",
            "0.1",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    meta = json.loads((run / "config.json").read_text())
    assert meta["kind"] == "voca" and meta["train"]["lr"] == 1e-3 and meta["train"]["lr_final_ratio"] == 0.1
    bad = CliRunner().invoke(app, ["train-baseline", "meshtalk", str(corpus), "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0
    _, speakers = _load_test_speakers(corpus, 1, 20)
    row = baseline_best_style_row("voca", run, speakers, cf.read_topology(corpus))
    assert row["method"] == "voca-best-style" and row["style"] in meta["styles"]
    assert math.isfinite(row["l2_lip_mm"]) and math.isfinite(row["l2_face_mm"])


# -- the shipped encoder: frozen Whisper features read from the corpus's cache (model/features.py) -------------

WHISPER_SMALL = dict(encoder="whisper", adapter_channels=32, adapter_layers=1)


@pytest.fixture(scope="module")
def whisper_corpus(tmp_path_factory):
    """A fake corpus with its Whisper feature cache built (clean + 1 channel variant), as `imitator features` does."""
    from imitator.model import features

    root = make_fake_corpus(tmp_path_factory.mktemp("wcorpus"), n_train=2, n_val=1, n_test=1, seqs_per_speaker=6)
    cache = features.build(root, variants=1, seed=0, workers=1, progress=False, log=lambda *a: None)
    return root, cache, _cache_files(cache)


@pytest.fixture(scope="module")
def whisper_runs(whisper_corpus, tmp_path_factory):
    """Imitator, its no-lip-loss ablation and both baselines, 2 epochs each from the feature cache. The runs'
    Whisper weights path does not exist, so any Whisper call while training would raise WhisperWeightsError."""
    from imitator.model.train import train

    corpus = whisper_corpus[0]
    root = tmp_path_factory.mktemp("wruns")
    absent = str(root / "absent" / "model.bin")
    cfg = dict(epochs=2, minutes=1, threads=1, lr=1e-3, batch_size=4, feature_variants=1, seed=0)
    quiet = dict(progress=False, log=lambda *a: None)
    runs = {}
    for kind in ("voca", "faceformer"):
        runs[kind] = root / kind
        train_baseline(
            kind, corpus, runs[kind], TrainConfig(**cfg), ModelConfig(**WHISPER_SMALL, whisper_path=absent), **quiet
        )
    for name, lip in (("imitator", True), ("nolip", False)):
        runs[name] = root / name
        tcfg = TrainConfig(**cfg, use_lip_loss=lip)
        train(corpus, runs[name], tcfg, ModelConfig(**WHISPER_SMALL, whisper_path=absent), **quiet)
    return runs


def _cache_files(cache):
    return {p.relative_to(cache): p.stat().st_mtime_ns for p in sorted(cache.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("kind", ["faceformer", "voca"])
def test_whisper_baseline_trains_from_the_feature_cache_without_the_encoder(kind, whisper_corpus, whisper_runs):
    from imitator.model.whisper import WhisperWeightsError

    corpus, cache, before = whisper_corpus
    run = whisper_runs[kind]
    meta = json.loads((run / "config.json").read_text())
    assert meta["kind"] == kind and meta["model"]["encoder"] == "whisper"
    assert meta["train"]["feature_variants"] == 1 and meta["train"]["augment"] is True
    # the weights really are absent: the encoder cannot have been built while training
    with pytest.raises(WhisperWeightsError):
        _ = load_baseline(run).model.audio_encoder.whisper
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    # 12 training sequences in batches of 4: 3 steps per epoch
    assert [r["epoch"] for r in log] == [1, 2] and log[-1]["step"] == 6
    assert all(np.isfinite(r["val_recon"]) and np.isfinite(r["train_mse"]) for r in log)
    assert log[0]["train_phone"] > 0  # the adapter's phone head is trained, as in model/train.py
    # the cache `imitator features` wrote is the one read: no new cache, no file rewritten
    assert [p.name for p in (corpus / ".features").iterdir()] == [cache.name]
    assert _cache_files(cache) == before and len(before) == 1 + 24  # meta.json + one file per sequence


@pytest.mark.parametrize("kind", ["faceformer", "voca"])
def test_cached_features_decode_as_the_live_encoder(kind, whisper_corpus, whisper_runs):
    """Training's view (the cached clean features) and evaluation's (Whisper on the waveform) agree, up to the
    cache's float16, so a baseline is trained on what it is scored on."""
    from imitator.model import features

    corpus, cache, _ = whisper_corpus
    bl = load_baseline(whisper_runs[kind])
    bl.model.cfg.whisper_path = None  # evaluation encodes the audio live: the installed weights
    e = CorpusData(corpus, splits=("test",)).examples["test"][0]
    live = bl.predict(e.audio, e.template, 1, num_frames=e.num_frames)
    f = torch.from_numpy(np.asarray(features.load(cache, e.speaker, e.name)[0], np.float32))[None]
    with torch.no_grad():
        y = bl.model.decode(
            bl.model.features(None, e.num_frames, features=f), torch.tensor([1]), torch.from_numpy(e.template)[None]
        )
    motion = np.abs(live - e.template[None]).max()
    assert motion > 1e-5  # the trained decoder moves the face: the comparison is not template vs template
    assert np.abs(y[0].numpy() - live).max() < 1e-3 * motion  # measured ~5e-5; a channel variant: ~0.1


def test_cached_features_need_the_whisper_encoder():
    m = build_baseline(small_cfg(), BaselineConfig("voca"))
    with pytest.raises(ValueError, match="Whisper"):
        m.features(None, 10, features=torch.zeros(1, 17, 384))


# -- the quality table: every row from one call, each with its training --------------------------------------

ALL_ROWS = [
    "generic-best-style",
    "voca-best-style",
    "faceformer-best-style",
    "imitator-1ref",
    "imitator-4ref",
    "imitator-4ref-style-only",
    "imitator-4ref-no-lip-loss",
]


def _with_installed_weights(run, dst):
    """A copy of a run trained without the weights, pointed at the installed ones: evaluation encodes audio live."""
    import shutil

    shutil.copytree(run, dst)
    meta = json.loads((dst / "config.json").read_text())
    meta["model"]["whisper_path"] = None
    (dst / "config.json").write_text(json.dumps(meta))
    return dst


def test_quality_table_has_every_row_with_its_training(whisper_corpus, whisper_runs, tmp_path):
    from benchmarks.quality import EvalConfig, run_evaluation, training_budget
    from imitator.model.config import AdaptConfig

    runs = {k: _with_installed_weights(r, tmp_path / k) for k, r in whisper_runs.items()}
    out = tmp_path / "results"
    cfg = EvalConfig(
        corpus=whisper_corpus[0],
        run=runs["imitator"],
        run_no_lip=runs["nolip"],
        baseline_runs={"voca": runs["voca"], "faceformer": runs["faceformer"]},
        out_dir=out,
        pool=4,
        ref_counts=(1, 4),
        threads=1,
        adapt=AdaptConfig(stage1_steps=3, stage2_steps=3, holdout_every=1),
    )
    res = run_evaluation(cfg, log=lambda *a: None)
    assert [r["method"] for r in res["rows"]] == ALL_ROWS
    source = {"voca-best-style": "voca", "faceformer-best-style": "faceformer", "imitator-4ref-no-lip-loss": "nolip"}
    for r in res["rows"]:
        assert r["training"] == training_budget(runs[source.get(r["method"], "imitator")]), r["method"]
        assert r["training"]["minutes"] == 1 and r["training"]["epochs"] == 2 and r["training"]["steps"] == 6
        assert all(np.isfinite(r[m]) for m in ("l2_lip_mm", "lipsync_mm", "closure_recall"))
    assert json.loads((out / "quality.json").read_text())["rows"] == res["rows"]
    md = (out / "quality.md").read_text()
    table = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert [line.split(" | ")[0][2:] for line in table] == ALL_ROWS
    assert all(line.endswith("| 1 / 0.0 min, 2 ep |") for line in table), table
    assert "beats voca on every lip column" in md and "beats faceformer on every lip column" in md
    assert "The lip-contact loss raises closure recall" in md and "not measured" not in md
    assert (out / "lip_distance_adaptation.png").stat().st_size > 0


def test_paper_claims_on_the_mel_era_table():
    from pathlib import Path

    from benchmarks.quality import paper_claims

    rows = json.loads(Path("benchmarks/results/quality_mel_era.json").read_text())["rows"]
    voca, faceformer, lip = paper_claims(rows)
    assert voca.startswith("- Imitator (4 refs) beats voca on every lip column: holds;")
    assert faceformer.startswith("- Imitator (4 refs) beats faceformer on every lip column: holds;")
    assert lip == "- The lip-contact loss raises closure recall: holds (0.747 with it vs 0.701 without, 4 refs)."
    # a baseline that closes the lips more often than Imitator breaks the first claim on that column only
    worse = [dict(r, closure_recall=0.8) if r["method"] == "voca-best-style" else r for r in rows]
    assert "does not hold (not better on closure_recall)" in paper_claims(worse)[0]
    assert paper_claims(worse)[1] == faceformer
    # rows that are missing are said to be missing, and unequal budgets are named
    partial = [dict(r, training={"minutes": 40 if "imitator" in r["method"] else 45}) for r in rows[:1] + rows[3:8]]
    lines = paper_claims(partial)
    assert lines[0].endswith("not measured (no `voca-best-style` row).")
    assert lines[2].endswith("not measured (no `imitator-4ref-no-lip-loss` row).")
    assert lines[3] == "- The rows' training budgets differ (40, 45 min)."
