"""Torch modules and helpers that turn the model's parts into ONNX graphs (eval mode, pure functions of
tensors). export/model.py and export/profile.py call these; the runtime never sees them."""

from __future__ import annotations

import hashlib
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from imitator.runtime.animator import mel_positions  # the runtime's exact sampling grid (numpy only)

OPSET = 17


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def model_version(run_dir: Path, which: str = "best") -> str:
    """RUN-<first 12 hex of the checkpoint's sha256>: names the exported model and every profile made from it."""
    run_dir = Path(run_dir)
    ckpt = run_dir / f"{which}.pt"
    return f"{run_dir.name}-{sha256_file(ckpt)[:12]}" if ckpt.exists() else run_dir.name


class Frontend(nn.Module):
    def __init__(self, encoder):
        super().__init__()
        self.logmel = encoder.logmel

    def forward(self, audio):
        return self.logmel(audio)


@contextmanager
def sampling_at(positions: torch.Tensor):
    """Inside: model.audio_encoder.resample_linear samples exactly `positions` (fractional source-frame
    indices, computed by the runtime's `mel_positions`), so a traced encoder takes them as an input."""
    import imitator.model.audio_encoder as ae

    def gather(x, num_frames, *args, **kwargs):  # x (B,N,C) -> (B,T,C)
        xp = torch.cat([x, x[:, -1:]], dim=1)  # so i0+1 is always valid (w=0 at the end)
        i0 = positions.floor().long()
        w = (positions - i0.to(x.dtype)).view(1, -1, 1)
        return xp[:, i0] * (1.0 - w) + xp[:, i0 + 1] * w

    orig = ae.resample_linear
    ae.resample_linear = gather
    try:
        yield
    finally:
        ae.resample_linear = orig


def with_phone_probs(encoder, features):
    """(features, phone probabilities (1,T,n_phones)) from the encoder's phone head (the class order is
    corpus.phones.PHONES); a zero-width placeholder when the encoder has no head. The runtime uses them for
    phone timings without a transcript and for visemes."""
    logits = encoder.last_phone_logits
    if logits is None:
        return features, features[..., :0]
    return features, torch.softmax(logits, -1)


class EncoderBody(nn.Module):
    """MelEncoder.forward after the per-utterance normalisation, with explicit sampling positions.

    It runs the encoder's own `forward` with two hooks: `features` returns the given (already
    normalised) log-mel, and resample_linear samples the given positions (`sampling_at`). So the
    convolutions, norms, positional conv, transformer layers and projection are the model's code."""

    def __init__(self, encoder):
        super().__init__()
        self.enc = encoder

    def forward(self, mel, positions):
        enc = self.enc
        had_features = "features" in enc.__dict__
        enc.features = lambda audio, audio_lengths=None: audio
        try:
            with sampling_at(positions):
                return with_phone_probs(enc, enc.forward(mel, int(positions.shape[0]), None))
        finally:
            if not had_features:
                del enc.features


class WhisperFrozen(nn.Module):
    """The frozen Whisper encoder alone: normalised log-mel (1,80,N) -> (1, ceil(N/2), 384). Its file is the
    same for every model trained on this encoder, so re-shipping a model does not re-ship 33 MB."""

    def __init__(self, encoder):
        super().__init__()
        self.whisper = encoder.whisper  # registered here, so its weights become the graph's initializers

    def forward(self, mel):
        return self.whisper(mel)


class WhisperStreamStep(nn.Module):
    """The frozen Whisper encoder as a streaming step (WhisperEncoder.forward_cached): new frames attend to
    the keys/values kept for earlier ones. Its own file beside whisper_encoder.onnx (same weights)."""

    def __init__(self, whisper):
        super().__init__()
        self.whisper = whisper

    def forward(self, mel, take, positions, past_k, past_v):
        return self.whisper.forward_cached(mel, take, positions, past_k, past_v)


class WhisperStreamBatchStep(nn.Module):
    """WhisperStreamStep for a batch of streams in one call (runtime/stream_batch.py): the same weights and
    the same arithmetic as WhisperEncoder.forward_cached, with a batch axis and each stream's own number of
    kept frames.

    mel (B,80,M), take (n,): the same frames of every stream's convolution output (a batch groups blocks of
    one shape); positions (B,n): each stream's positional rows; past_k/past_v (B,P,L,h,dh): each stream's
    kept keys/values, left-aligned and zero-padded to the longest; past_len (B,): how many of the P are
    that stream's. Padded keys get a softmax weight of exactly 0, so a stream's frames are its own
    forward_cached's, but for summation order. -> features (B,n,d), keys and values (B,n,L,h,dh)."""

    def __init__(self, whisper):
        super().__init__()
        self.whisper = whisper

    def forward(self, mel, take, positions, past_k, past_v, past_len):
        import math

        import torch.nn.functional as F

        w = self.whisper
        x = F.gelu(w.conv1(mel))
        x = F.gelu(w.conv2(x)).transpose(1, 2)
        x = x[:, take] + w.pos[positions]  # (B,n,d)
        b, _, d = x.shape
        P = past_k.shape[1]
        kept = torch.arange(P, device=x.device)[None, :] < past_len[:, None]  # (B,P)
        keep = torch.cat([kept, torch.ones_like(x[:, :, 0], dtype=torch.bool)], 1)  # the new frames: all kept
        bias = torch.zeros(keep.shape, dtype=x.dtype).masked_fill(~keep, float("-inf"))[:, None, None, :]
        ks, vs = [], []
        for i, blk in enumerate(w.blocks):
            h = blk.heads
            dh = d // h
            pk = past_k[:, :, i].permute(0, 2, 1, 3)  # (B,h,P,dh)
            pv = past_v[:, :, i].permute(0, 2, 1, 3)
            q, k, v = blk.qkv(blk.attn_ln(x)).view(b, -1, 3, h, dh).permute(2, 0, 3, 1, 4)
            keys, values = torch.cat([pk, k], 2), torch.cat([pv, v], 2)
            a = torch.softmax(torch.matmul(q, keys.transpose(-1, -2)) / math.sqrt(dh) + bias, -1)
            x = x + blk.out(torch.matmul(a, values).transpose(1, 2).reshape(b, -1, d))
            x = x + blk.fc2(F.gelu(blk.fc1(blk.ffn_ln(x))))
            ks.append(k.permute(0, 2, 1, 3))  # (B,n,h,dh)
            vs.append(v.permute(0, 2, 1, 3))
        return w.ln_post(x), torch.stack(ks, 2), torch.stack(vs, 2)


class WhisperAdapterBody(nn.Module):
    """The trainable adapter: Whisper features (1,N,384), positions (T,) (fractional Whisper-frame
    indices) -> features (1,T,64), phone probabilities (1,T,P); the encoder's own `adapt`, traced."""

    def __init__(self, encoder):
        super().__init__()
        self.enc = encoder

    def forward(self, feats, positions):
        with sampling_at(positions):
            return with_phone_probs(self.enc, self.enc.adapt(feats, int(positions.shape[0]), None))


class Step(nn.Module):
    def __init__(self, dec):
        super().__init__()
        self.dec = dec

    def forward(self, prev, audio_t, t, k_cache, v_cache):
        return self.dec.step(prev, audio_t, t, k_cache, v_cache)


class PositionalEncoding(nn.Module):
    """The viseme decoder's sinusoidal encoding for a vector of positions (T,) -> (T,d)."""

    def __init__(self, d: int):
        super().__init__()
        self.d = d

    def forward(self, positions):
        from imitator.model.viseme_decoder import sinusoidal_pe

        return sinusoidal_pe(positions, self.d).to(torch.float32)


class BakedMotion(nn.Module):
    def __init__(self, md, style_vec: torch.Tensor, template: torch.Tensor):
        super().__init__()
        self.md = md
        self.register_buffer("style_vec", style_vec.reshape(1, -1).float())
        self.register_buffer("template", template.reshape(1, 1, -1, 3).float())

    def forward(self, visemes):
        coef = self.md.coefficients(visemes, self.style_vec)
        return coef, self.template + self.md.displacement(coef)


def mel_grid(encoder) -> dict:
    """How motion frame t samples the encoder's source frames (100 Hz mel features, or 50 Hz Whisper
    frames): {"ratio": r, "offset": o} means position t*r + o (fixed rate; the encoder's
    frames_per_motion_frame), {"ratio": None} means stretch-to-fit (t+0.5)*N/T-0.5; positions are clamped
    to [0, N-1]. Stored in metadata.json for the runtime."""
    r = getattr(encoder, "frames_per_motion_frame", None)
    return {"ratio": None if r is None else float(r), "offset": 0.0}


def check_mel_grid(grid: dict) -> None:
    """The runtime's positions must be the ones model.audio_encoder.resample_linear uses."""
    from imitator.model.audio_encoder import resample_linear

    for N, T in ((101, 30), (1001, 300), (997, 301), (55, 17)):
        ramp = torch.arange(N, dtype=torch.float32).view(1, N, 1)
        ref = resample_linear(ramp, T, grid["ratio"]) if grid["ratio"] is not None else resample_linear(ramp, T)
        err = float(np.abs(ref[0, :, 0].numpy() - mel_positions(N, T, grid)).max())
        if err > 1e-3:
            raise RuntimeError(f"runtime mel sampling grid differs from the model's resample_linear by {err}")


def export_onnx(module: nn.Module, args: tuple, path: Path, input_names, output_names, dynamic_axes):
    module.eval()
    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # the fused encoder-layer kernel has no ONNX symbolic
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                args,
                str(path),
                dynamo=False,
                opset_version=OPSET,
                input_names=input_names,
                output_names=output_names,
                dynamic_axes=dynamic_axes,
                do_constant_folding=True,
            )
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)
    module.eval()  # export restores the wrapper's (train) mode on the children; keep everything in eval


def export_motion(md, style_vec: torch.Tensor, template: np.ndarray, out: Path) -> None:
    baked = BakedMotion(md, style_vec, torch.as_tensor(np.asarray(template, np.float32))).eval()
    export_onnx(
        baked,
        (torch.zeros(1, 7, md.style.weight.shape[0]),),
        out,
        ["visemes"],
        ["coefficients", "vertices"],
        {"visemes": {1: "T"}, "coefficients": {1: "T"}, "vertices": {1: "T"}},
    )
