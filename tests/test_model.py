"""Model-level tests: decoder equivalences, style-free visemes, zero-init basis, losses, encoders."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from imitator.model.audio_encoder import LogMel, MelEncoder, resample_linear
from imitator.model.augment import AugmentConfig, SpecAugment, augment_example, augment_waveform
from imitator.model.config import ModelConfig
from imitator.model.imitator import Imitator
from imitator.model.losses import imitator_loss
from imitator.model.viseme_decoder import VisemeDecoder, sinusoidal_pe

torch.set_num_threads(1)


def small_cfg(**kw):
    base = dict(
        encoder="mel",
        num_vertices=30,
        n_styles=3,
        mel_channels=32,
        mel_transformer_layers=1,
        mel_ff=64,
        mel_conv_layers=2,
    )
    base.update(kw)
    return ModelConfig(**base)


def test_zero_init_basis_gives_exact_template():
    torch.manual_seed(0)
    m = Imitator(small_cfg()).eval()
    tpl = torch.randn(2, 30, 3)
    out = m.forward_autoregressive(torch.randn(2, 16000), 30, torch.tensor([0, 2]), tpl)
    assert out["vertices"].shape == (2, 30, 30, 3)
    assert torch.equal(out["vertices"], tpl.unsqueeze(1).expand(-1, 30, -1, -1))
    assert out["coefficients"].shape == (2, 30, 64)


def test_incremental_equals_full_and_naive_recompute():
    torch.manual_seed(0)
    dec = VisemeDecoder(ModelConfig()).eval()
    B, T = 2, 23
    audio = torch.randn(B, T, 64)
    with torch.no_grad():
        gen = dec.generate(audio)  # cached incremental
        # explicit step API with tensor positions and explicit caches
        k, v = dec.empty_cache(B)
        prev, steps = torch.zeros(B, 64), []
        for t in range(T):
            prev, k, v = dec.step(prev, audio[:, t], torch.tensor(float(t)), k, v)
            steps.append(prev)
        steps = torch.stack(steps, 1)
        assert k.shape == (B, 4, T, 16) and v.shape == (B, 4, T, 16)
        inputs = torch.cat([torch.zeros(B, 1, 64), gen[:, :-1]], 1)  # start token + fed-back outputs
        full = dec(inputs, audio)  # teacher-forced full sequence
        # naive: recompute the whole prefix every frame (the reference implementation's way)
        seq, naive = torch.zeros(B, 1, 64), []
        for t in range(T):
            o = dec(seq, audio[:, : t + 1])[:, -1]
            naive.append(o)
            seq = torch.cat([seq, o.unsqueeze(1)], 1)
        naive = torch.stack(naive, 1)
    assert (gen - steps).abs().max() < 1e-5
    assert (gen - full).abs().max() < 1e-5
    assert (gen - naive).abs().max() < 1e-5


def test_positional_encoding_is_indexed_by_time():
    pe = sinusoidal_pe(torch.arange(5), 64)
    assert pe.shape == (5, 64)
    assert torch.allclose(pe[0, 0::2], torch.zeros(32)) and torch.allclose(pe[0, 1::2], torch.ones(32))
    assert (pe[1] - pe[0]).abs().max() > 0.1  # not the same vector on every frame
    assert torch.allclose(pe[3, 0], torch.sin(torch.tensor(3.0)))
    # same input at every position gives different outputs because of PE
    dec = VisemeDecoder(ModelConfig()).eval()
    with torch.no_grad():
        out = dec(torch.zeros(1, 4, 64), torch.zeros(1, 4, 64))
    assert (out[0, 0] - out[0, 3]).abs().max() > 1e-3


def test_viseme_features_do_not_depend_on_style():
    torch.manual_seed(0)
    m = Imitator(small_cfg()).eval()
    torch.nn.init.normal_(m.motion_decoder.basis.weight, std=0.01)
    style = torch.eye(3)[[0, 1]].clone().requires_grad_(True)
    out = m.forward_autoregressive(torch.randn(2, 8000), 15, style, torch.zeros(30, 3))
    (g_vis,) = torch.autograd.grad(out["visemes"].sum(), style, allow_unused=True, retain_graph=True)
    assert g_vis is None
    (g_y,) = torch.autograd.grad(out["vertices"].sum(), style)
    assert g_y.abs().sum() > 0
    assert not any("style" in n for n, _ in m.viseme_decoder.named_parameters())


def test_losses_on_hand_values():
    pred = torch.zeros(1, 3, 1, 1)
    target = torch.tensor([0.0, 1.0, 3.0]).view(1, 3, 1, 1)
    w = torch.tensor([[0.0, 1.0, 0.5]])
    L = imitator_loss(pred, target, lip_weights=w, w_mse=1, w_vel=10, w_lip=5)
    assert float(L["mse"]) == pytest.approx((0 + 1 + 9) / 3)
    # target velocities 1, 2; predicted 0, 0 -> (1 + 4) / 2
    assert float(L["vel"]) == pytest.approx(2.5)
    assert float(L["lip"]) == pytest.approx((0 + 1 * 1 + 0.5 * 9) / 3)
    assert float(L["total"]) == pytest.approx(10 / 3 + 25 + 5 * 5.5 / 3)
    # masks: a padded frame with a huge error changes nothing
    pred2 = torch.cat([pred, torch.full((1, 1, 1, 1), 100.0)], 1)
    target2 = torch.cat([target, torch.zeros(1, 1, 1, 1)], 1)
    mask = torch.tensor([[True, True, True, False]])
    L2 = imitator_loss(pred2, target2, mask, torch.cat([w, torch.ones(1, 1)], 1), 1, 10, 5)
    for k in ("mse", "vel", "lip", "total"):
        assert float(L2[k]) == pytest.approx(float(L[k]))
    assert float(imitator_loss(pred, target, scale=1000.0)["mse"]) == pytest.approx(1e6 * 10 / 3, rel=1e-5)


def test_resample_linear_matches_interpolate():
    x = torch.randn(2, 50, 7)
    for T in (30, 50, 81, 1):
        ref = F.interpolate(x.transpose(1, 2), size=T, mode="linear", align_corners=False).transpose(1, 2)
        assert torch.allclose(resample_linear(x, T), ref, atol=1e-5)


def test_logmel_matches_torch_stft():
    audio = torch.randn(1, 16000) * 0.1
    lm = LogMel()
    spec = (
        torch.stft(
            audio, 400, 160, window=torch.hann_window(400), center=True, pad_mode="constant", return_complex=True
        ).abs()
        ** 2
    )
    ref = torch.log(torch.matmul(lm.fb, spec) + 1e-6)
    ours = lm(audio)
    assert ours.shape == ref.shape == (1, 80, 101)
    assert (ours - ref).abs().max() < 1e-3


def test_mel_encoder_shapes_padding_and_onnx_export(tmp_path):
    torch.manual_seed(0)
    cfg = small_cfg()
    enc = MelEncoder(cfg).eval()
    audio = torch.randn(2, 16000) * 0.1
    out = enc(audio, 30)
    assert out.shape == (2, 30, 64) and enc.last_phone_logits.shape == (2, 30, 40)
    # a padded item (with lengths) reproduces its unpadded encoding
    short = audio[1:, :8000]
    solo = enc(short, 15)
    padded = enc(torch.cat([audio[:1], F.pad(short, (0, 8000))]), 30, torch.tensor([16000, 8000]))
    assert (padded[1, :15] - solo[0]).abs().max() < 1e-4
    # ONNX export (opset 17, dynamic audio length) matches torch
    import onnxruntime as ort

    class Wrap(torch.nn.Module):
        def __init__(self, e):
            super().__init__()
            self.e = e

        def forward(self, a):
            T = (a.shape[1] * 30 + 8000) // 16000
            return self.e(a, T)

    path = tmp_path / "enc.onnx"
    torch.onnx.export(
        Wrap(enc).eval(),
        (audio[:1],),
        str(path),
        input_names=["audio"],
        output_names=["features"],
        dynamic_axes={"audio": {1: "S"}, "features": {1: "T"}},
        opset_version=17,
        dynamo=False,
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for S in (16000, 24000):
        a = torch.randn(1, S) * 0.1
        got = sess.run(None, {"audio": a.numpy()})[0]
        with torch.no_grad():
            ref = enc(a, (S * 30 + 8000) // 16000).numpy()
        assert got.shape == ref.shape and np.abs(got - ref).max() < 1e-3


@pytest.mark.slow
def test_wav2vec2_encoder_from_tiny_local_config(tmp_path):
    from transformers import Wav2Vec2Config, Wav2Vec2Model

    torch.manual_seed(0)
    wcfg = Wav2Vec2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        conv_dim=(16,) * 7,
        num_conv_pos_embeddings=16,
        num_conv_pos_embedding_groups=2,
        vocab_size=8,
    )
    Wav2Vec2Model(wcfg).save_pretrained(tmp_path / "w2v")
    cfg = small_cfg(encoder="wav2vec2", wav2vec2_path=str(tmp_path / "w2v"))
    m = Imitator(cfg)
    assert cfg.wav2vec2_hidden == 32
    enc = m.audio_encoder
    assert all(not p.requires_grad for p in enc.wav2vec2.feature_extractor.parameters())
    assert any(p.requires_grad for p in enc.wav2vec2.encoder.parameters())
    out = enc(torch.randn(2, 16000) * 0.1, 30)
    assert out.shape == (2, 30, 64)
    y = m.forward_autoregressive(torch.randn(1, 8000), 15, torch.tensor([1]), torch.zeros(30, 3))
    assert y["vertices"].shape == (1, 15, 30, 3)
    # a trained run rebuilds from config.json alone (the wav2vec2 directory is not needed any more)
    import json
    import shutil

    d = json.loads(json.dumps(cfg.to_dict()))
    shutil.rmtree(tmp_path / "w2v")
    m2 = Imitator(ModelConfig.from_dict(d))
    m2.load_state_dict(m.state_dict())
    a = torch.randn(1, 8000) * 0.1
    m.eval(), m2.eval()
    with torch.no_grad():
        assert torch.allclose(m.audio_encoder(a, 15), m2.audio_encoder(a, 15), atol=1e-6)


def test_augmentation_keeps_alignment():
    rng = np.random.default_rng(0)
    T = 60
    ex = {
        "audio": rng.standard_normal(32000).astype(np.float32) * 0.1,
        "vertices": np.zeros((T, 5, 3), np.float32),
        "lip_weights": np.zeros(T, np.float32),
        "phones": np.zeros(T, np.int64),
        "template": np.zeros((5, 3)),
    }
    cfg = AugmentConfig(p_speed=1.0, p_reverb=1.0, p_band=1.0, p_noise=1.0, p_gain=1.0)
    for _ in range(5):
        out = augment_example(ex, rng, cfg)
        T2 = out["vertices"].shape[0]
        assert 50 <= T2 <= 70 and len(out["lip_weights"]) == T2 and len(out["phones"]) == T2
        assert len(out["audio"]) == round(T2 * 16000 / 30)
        assert np.isfinite(out["audio"]).all() and np.abs(out["audio"]).max() <= 1.0
    assert augment_waveform(ex["audio"], rng, cfg).shape == ex["audio"].shape
    mel = torch.randn(3, 80, 100)
    aug = SpecAugment(AugmentConfig(p_vtlp=1.0, p_freq_mask=1.0))(mel)
    assert aug.shape == mel.shape and not torch.equal(aug, mel)


def test_parameter_budget():
    m = Imitator(ModelConfig(num_vertices=468, n_styles=16))
    n = m.num_parameters()
    assert n["total"] < 2_000_000
    assert n["viseme_decoder"] < 60_000
