"""Style adaptation tests: stage 1 changes only the style, stage 2 also the basis and beats the
generic model on the reference; templates, reference loading, CLI, timing."""

import json
import time

import numpy as np
import pytest
import torch

from harness.fake_corpus import make_fake_corpus
from imitator.model.adapt import ReferenceClip, adapt_profile, estimate_template, load_reference
from imitator.model.config import AdaptConfig, ModelConfig, TrainConfig
from imitator.model.imitator import load_run
from imitator.model.train import train

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    corpus = make_fake_corpus(root / "corpus", n_train=3, n_val=1, n_test=1, seqs_per_speaker=4, seconds=(3.5, 4.5))
    train(
        corpus,
        root / "run",
        TrainConfig(epochs=6, minutes=1, threads=1, lr=2e-3, batch_size=4),
        ModelConfig(encoder="mel", mel_channels=32, mel_transformer_layers=1, mel_ff=64, mel_conv_layers=2),
        progress=False,
        log=lambda *a: None,
    )
    refs = sorted(p for p in (corpus / "test0").glob("seq*.npz") if ".labels" not in p.name)
    return root / "run", refs


def test_stage1_changes_only_style(run, tmp_path):
    run_dir, refs = run
    clips = [load_reference(p) for p in refs]
    out = adapt_profile(run_dir, clips, tmp_path / "p1", config=AdaptConfig(stage2_steps=0, threads=1))
    model, _ = load_run(run_dir)
    md = model.motion_decoder
    info = json.loads((out / "profile.json").read_text())
    k0 = info["init_style"]["index"]
    assert k0 == int(np.argmin(info["init_style"]["losses"]))
    style = np.load(out / "style.npy")
    assert style.shape == (64,)
    init = md.style.weight[:, k0].detach().numpy()
    assert np.abs(style - init).max() > 1e-4  # style moved
    z = np.load(out / "basis.npz")
    V = md.num_vertices
    assert np.array_equal(z["weight"], md.basis.weight.detach().numpy())  # basis untouched
    assert np.array_equal(z["bias"], md.basis.bias.detach().numpy().reshape(V, 3))
    assert z["basis"].shape == (64, V, 3)
    assert np.allclose(z["basis"][5], md.basis.weight.detach().numpy()[:, 5].reshape(V, 3))
    assert info["losses"]["stage1"]["holdout"] <= info["losses"]["generic"]["holdout"]


def test_two_stage_adaptation_beats_generic_model(run, tmp_path):
    run_dir, refs = run
    clips = [load_reference(p) for p in refs]
    steps = []
    t = time.time()
    out = adapt_profile(
        run_dir, clips, tmp_path / "p2", progress=lambda s, f: steps.append(s), config=AdaptConfig(threads=1)
    )
    elapsed = time.time() - t
    info = json.loads((out / "profile.json").read_text())
    L = info["losses"]
    assert L["stage2"]["fit"] < 0.5 * L["generic"]["fit"]
    assert L["stage2"]["holdout"] < L["stage1"]["holdout"] <= L["generic"]["holdout"]
    model, _ = load_run(run_dir)
    assert not np.array_equal(np.load(out / "basis.npz")["weight"], model.motion_decoder.basis.weight.detach().numpy())
    assert info["n_clips"] == 4 and info["holdout"] == "last clip" and info["template_source"] == ["given"] * 4
    assert {"visemes", "stage1", "stage2", "done"} <= set(steps)
    assert np.allclose(np.load(out / "template.npy"), clips[0].template)
    assert elapsed < 60, elapsed
    # the refined profile reproduces a reference clip better than the generic model
    c = clips[0]
    z = np.load(out / "basis.npz")
    md = model.motion_decoder
    md.basis.weight.data = torch.from_numpy(z["weight"])
    md.basis.bias.data = torch.from_numpy(z["bias"].reshape(-1))
    y = model.generate(c.audio, c.template, style_vec=np.load(out / "style.npy"), num_frames=len(c.vertices))
    generic, _ = load_run(run_dir)
    y0 = generic.generate(c.audio, c.template, style=info["init_style"]["index"], num_frames=len(c.vertices))
    assert np.mean((y - c.vertices) ** 2) < np.mean((y0 - c.vertices) ** 2)


def test_single_clip_without_template(run, tmp_path):
    run_dir, refs = run
    c = load_reference(refs[0])
    out = adapt_profile(
        run_dir,
        [ReferenceClip(vertices=c.vertices, audio=c.audio)],
        tmp_path / "p3",
        config=AdaptConfig(stage1_steps=20, stage2_steps=20, threads=1),
    )
    info = json.loads((out / "profile.json").read_text())
    assert info["template_source"] == ["median"] and info["holdout"].startswith("last 25%")
    assert np.allclose(np.load(out / "template.npy"), estimate_template(c.vertices))


def test_bad_topology_is_rejected(run, tmp_path):
    run_dir, refs = run
    with pytest.raises(ValueError, match="topology"):
        adapt_profile(
            run_dir, [ReferenceClip(np.zeros((30, 7, 3), np.float32), np.zeros(16000, np.float32))], tmp_path / "bad"
        )


@pytest.mark.slow
def test_cli_adapt(run, tmp_path):
    from typer.testing import CliRunner

    from imitator.cli import app

    run_dir, refs = run
    res = CliRunner().invoke(
        app,
        [
            "adapt",
            "--model",
            str(run_dir),
            "--reference",
            str(refs[0]),
            str(refs[1]),
            "--out",
            str(tmp_path / "prof"),
            "--threads",
            "1",
            "--stage1-steps",
            "10",
            "--stage2-steps",
            "10",
        ],
    )
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "prof" / "profile.json").read_text())
    assert info["n_clips"] == 2
    # the profile is usable at once: `imitator animate --profile` needs no separate export step
    assert (tmp_path / "prof" / "motion_decoder.onnx").exists() and info["model_version"]
    from imitator.export.model import export_model

    model_dir = export_model(run_dir, tmp_path / "model", progress=lambda *a: None)
    res = CliRunner().invoke(
        app,
        [
            "animate",
            str(refs[0].with_suffix(".wav")),
            "--out",
            str(tmp_path / "a.glb"),
            "--model",
            str(model_dir),
            "--profile",
            str(tmp_path / "prof"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "a.glb").read_bytes()[:4] == b"glTF"


def test_reference_closures_are_the_low_local_minima_of_the_lip_gap():
    from imitator.model.adapt import reference_closures

    T, pair = 40, (0, 1)
    gap_mm = np.full(T, 8.0)
    for c, g in ((5, 0.2), (14, 1.4), (25, 3.0), (33, 0.0)):  # 25 is a minimum but not closed
        gap_mm[c - 2 : c + 3] = [6.0, 4.5, g, 4.5, 6.0]
    v = np.zeros((T, 2, 3))
    v[:, 1, 1] = gap_mm / 1000.0
    assert reference_closures(v, pair, max_gap_mm=1.5).tolist() == [5, 14, 33]
    assert reference_closures(v, pair, max_gap_mm=3.5).tolist() == [5, 14, 25, 33]


def test_lip_term_uses_the_references_closures(run, tmp_path):
    from imitator.face.topology import Topology
    from imitator.model.adapt import reference_closures

    run_dir, refs = run
    clips = [load_reference(p) for p in refs]
    pair = Topology.load(run_dir / "topology.npz").inner_lip_pair
    gap = 1000.0  # the fake corpus's lips need not seal: count every local minimum of the gap
    expected = sum(len(reference_closures(c.vertices, pair, gap)) for c in clips)
    assert expected > 0
    base = dict(threads=1, stage1_steps=40, stage2_steps=40, closure_gap_mm=gap)
    with_lip = adapt_profile(run_dir, clips, tmp_path / "lip", config=AdaptConfig(w_lip=50.0, **base))
    without = adapt_profile(run_dir, clips, tmp_path / "nolip", config=AdaptConfig(w_lip=0.0, **base))
    info = json.loads((with_lip / "profile.json").read_text())
    assert info["lip_term"] == {"weight": 50.0, "reference_closures": expected}
    assert "50 * lip" in info["losses"]["units"]
    assert json.loads((without / "profile.json").read_text())["lip_term"] is None
    assert np.abs(np.load(with_lip / "style.npy") - np.load(without / "style.npy")).max() > 1e-5


def _sentences_with_pauses(seconds=(2.5, 3.0, 2.2), pause=0.4, sr=16000, seed=0):
    """Noise 'sentences' with short word gaps inside, separated by real pauses."""
    rng = np.random.default_rng(seed)
    parts, starts = [np.zeros(int(0.3 * sr), np.float32)], []
    for s in seconds:
        n = int(s * sr)
        x = (0.1 * rng.standard_normal(n)).astype(np.float32)
        for g in range(1, int(s / 0.5)):  # 60 ms word gaps are not pauses
            x[int(g * 0.5 * sr) : int((g * 0.5 + 0.06) * sr)] = 0
        starts.append(sum(map(len, parts)) / sr)
        parts += [x, np.zeros(int(pause * sr), np.float32)]
    return np.concatenate(parts), starts


def test_pauses_found_and_long_clip_split_into_sentences():
    from imitator.model.adapt import split_long_clip
    from imitator.model.split import SplitRule, pause_centres, split_points

    audio, starts = _sentences_with_pauses()
    sr, fps = 16000, 30
    pauses = pause_centres(audio, sr)
    assert len(pauses) == 2  # between the sentences; not leading/trailing, not word gaps
    for p, nxt in zip(pauses, starts[1:], strict=True):
        assert nxt - 0.4 < p < nxt  # inside the pause before the next sentence
    T = int(round(len(audio) / sr * fps))
    verts = np.random.default_rng(1).standard_normal((T, 5, 3)).astype(np.float32)
    pieces = split_long_clip(ReferenceClip(verts, audio, template=verts[0]), fps, sr)
    assert len(pieces) == 3
    assert sum(len(p.vertices) for p in pieces) == T
    np.testing.assert_array_equal(np.concatenate([p.vertices for p in pieces]), verts)
    for p in pieces:
        assert abs(len(p.audio) / sr - len(p.vertices) / fps) < 1.5 / fps and p.template is not None
    # pieces never shorter than the rule's minimum; short clips stay whole
    assert split_points(8.0, np.array([0.5, 4.0, 7.6]), SplitRule(min_piece_s=2.0)) == [4.0]
    assert split_points(5.0, np.array([2.5]), SplitRule(only_longer_than_s=6.0)) == []
    short = ReferenceClip(verts[:120], audio[: 4 * sr])
    assert split_long_clip(short, fps, sr) == [short]


def test_one_long_clip_is_adapted_as_sentence_references(run, tmp_path):
    run_dir, refs = run
    clips = [load_reference(p) for p in refs[:3]]
    gap = np.zeros(int(0.4 * 16000), np.float32)
    joined = ReferenceClip(
        np.concatenate([c.vertices for c in clips]),
        np.concatenate([np.concatenate([c.audio[: round(len(c.vertices) / 30 * 16000)], gap]) for c in clips])[
            : round(sum(len(c.vertices) for c in clips) / 30 * 16000)
        ],
        template=clips[0].template,
    )
    out = adapt_profile(
        run_dir, [joined], tmp_path / "joined", config=AdaptConfig(threads=1, stage1_steps=10, stage2_steps=10)
    )
    info = json.loads((out / "profile.json").read_text())
    assert info["n_uploaded_clips"] == 1 and info["n_clips"] >= 2 and info["holdout"] == "last clip"
    assert abs(sum(info["clip_seconds"]) - len(joined.vertices) / 30) < 5e-3  # rounded to ms
    unsplit = adapt_profile(
        run_dir,
        [joined],
        tmp_path / "unsplit",
        config=AdaptConfig(threads=1, stage1_steps=10, stage2_steps=10, split_long_clip=False),
    )
    assert json.loads((unsplit / "profile.json").read_text())["n_clips"] == 1


def test_gain_is_reported_and_a_useless_adaptation_keeps_the_generic_basis(run, tmp_path):
    run_dir, refs = run
    clips = [load_reference(p) for p in refs]
    out = adapt_profile(run_dir, clips, tmp_path / "g", config=AdaptConfig(threads=1, stage1_steps=30, stage2_steps=30))
    gain = json.loads((out / "profile.json").read_text())["gain"]
    assert gain["adapted"] and gain["basis"] == "adapted"
    assert gain["holdout_loss_profile"] < gain["holdout_loss_generic"] and gain["relative_change"] < 0
    # zero learning rates: neither stage can improve the held-out loss -> the profile is the generic style
    out = adapt_profile(
        run_dir,
        clips,
        tmp_path / "z",
        config=AdaptConfig(threads=1, stage1_steps=5, stage2_steps=5, lr_style=0.0, lr_basis=0.0),
    )
    info = json.loads((out / "profile.json").read_text())
    assert info["gain"]["basis"] == "generic" and "generic style" in info["gain"]["note"]
    model, _ = load_run(run_dir)
    md = model.motion_decoder
    assert np.array_equal(np.load(out / "basis.npz")["weight"], md.basis.weight.detach().numpy())
    k0 = info["init_style"]["index"]
    np.testing.assert_allclose(np.load(out / "style.npy"), md.style.weight[:, k0].detach().numpy(), atol=1e-7)


def test_template_sealing_closes_an_open_neutral_and_keeps_the_rest():
    from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig
    from imitator.face.topology import default_topology
    from imitator.model.adapt import seal_template

    topo = default_topology()
    pair = topo.inner_lip_pair
    c = np.zeros(len(CONTROLS))
    c[CONTROL_INDEX["jaw"]], c[CONTROL_INDEX["smile_l"]], c[CONTROL_INDEX["smile_r"]] = 0.5, 0.6, 0.6
    smiling = Rig(topo.template).deform(c[None])[0].astype(np.float32)  # lips ~9 mm apart at rest
    assert np.linalg.norm(smiling[pair[0]] - smiling[pair[1]]) > 8e-3
    sealed, how = seal_template(smiling, pair)
    assert how["sealed"] and how["inner_gap_mm_before"] > 8 and how["inner_gap_mm_after"] < 1.0
    assert np.linalg.norm(sealed[pair[0]] - sealed[pair[1]]) < 1e-3
    assert np.abs(sealed - smiling)[topo.rigid_vertices].max() < 1e-4  # the skull does not move
    # an already neutral face barely changes
    again, _ = seal_template(topo.template, pair)
    assert np.abs(again - topo.template).max() < 0.5e-3
    # other topologies are left alone (the rig is built on the MediaPipe mesh)
    odd = np.random.default_rng(0).standard_normal((30, 3)).astype(np.float32)
    same, how = seal_template(odd, (0, 1))
    assert not how["sealed"] and np.array_equal(same, odd)


@pytest.mark.parametrize("w_lip", [0.0, 5.0])
def test_basis_loss_equals_the_loss_on_the_built_prediction(w_lip):
    """model/basis_loss.py is the training loss rewritten in coefficient space: the same value and the same
    gradients as imitator_loss on template + basis(coef), with padding masked out and uneven clip lengths."""
    import torch.nn.functional as F

    from imitator.model.basis_loss import BasisLoss
    from imitator.model.losses import imitator_loss

    g = torch.Generator().manual_seed(3)
    B, T, V, K = 3, 23, 40, 8
    y = torch.randn(B, T, V, 3, generator=g) * 4e-3
    tpl = torch.randn(B, V, 3, generator=g) * 0.05
    y = y + tpl.unsqueeze(1)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 17:] = False  # a shorter clip, padded
    mask[2, 5:] = False
    lip_w = torch.rand(B, T, generator=g) * mask
    coef = (torch.randn(B, T, K, generator=g)).requires_grad_(True)
    W = (torch.randn(3 * V, K, generator=g) * 1e-3).requires_grad_(True)
    b = (torch.randn(3 * V, generator=g) * 1e-3).requires_grad_(True)

    def reference():
        pred = tpl.unsqueeze(1) + F.linear(coef, W, b).view(B, T, V, 3)
        return imitator_loss(pred, y, mask, lip_w, 1.0, 10.0, w_lip, 1000.0)["total"]

    want = reference()
    grads_want = torch.autograd.grad(want, [coef, W, b])
    loss = BasisLoss(y, tpl, mask, lip_w, 1.0, 10.0, w_lip, 1000.0)
    got = loss(coef, W, b)
    grads_got = torch.autograd.grad(got, [coef, W, b])
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    for gw, gg in zip(grads_want, grads_got, strict=True):
        assert torch.allclose(gg, gw, rtol=1e-4, atol=1e-6 * float(gw.abs().max()))
    # a basis that is not trained (stage 1) reuses its projection and still gives the same loss
    W_fixed, b_fixed = W.detach().clone(), b.detach().clone()
    first, second = loss(coef, W_fixed, b_fixed), loss(coef * 0.5, W_fixed, b_fixed)
    pred2 = tpl.unsqueeze(1) + F.linear(coef * 0.5, W_fixed, b_fixed).view(B, T, V, 3)
    assert float(first.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    assert float(second.detach()) == pytest.approx(
        float(imitator_loss(pred2, y, mask, lip_w, 1.0, 10.0, w_lip, 1000.0)["total"].detach()), rel=1e-5
    )


def test_adaptation_adam_matches_torch_adam():
    """model/adam.py (used so that an enrolment does not import torch._dynamo) takes torch.optim.Adam's steps."""
    from imitator.model.adam import Adam

    g = torch.Generator().manual_seed(5)
    target = torch.randn(16, 8, generator=g)
    ours = [torch.randn(16, 8, generator=g).requires_grad_(True), torch.randn(8, generator=g).requires_grad_(True)]
    theirs = [p.detach().clone().requires_grad_(True) for p in ours]
    start = [p.detach().clone() for p in ours]
    opt_ours = Adam([{"params": [ours[0]], "lr": 5e-3}, {"params": [ours[1]], "lr": 2e-4}])
    opt_theirs = torch.optim.Adam([{"params": [theirs[0]], "lr": 5e-3}, {"params": [theirs[1]], "lr": 2e-4}])
    for _ in range(30):
        for params, opt in ((ours, opt_ours), (theirs, opt_theirs)):
            opt.zero_grad()
            (((params[0] + params[1]) - target) ** 4).sum().backward()
            opt.step()
    # the steps did something ...
    assert all(float((p - p0).abs().max()) > 1e-3 for p, p0 in zip(ours, start, strict=True))
    for a, b in zip(ours, theirs, strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7)  # ... and the same thing
