"""Audio encoders: 16 kHz waveform (B,S) -> per-motion-frame features (B,T,64).

Two encoders share one interface, `forward(audio, num_frames, audio_lengths=None)`:

* `MelEncoder` (shipped default, trained from scratch): log-mel front end (80 mel, 25 ms
  Hann window, 10 ms hop) computed with a conv1d holding fixed DFT weights (exports to ONNX
  as a plain Conv), per-utterance mean/variance normalisation, a few Conv1d layers at 100 Hz,
  linear interpolation to the T motion frames, a depthwise-conv positional embedding and a
  small TransformerEncoder, then Linear(-> 64). It carries an optional phone-classification
  head (auxiliary loss) on the pre-projection features.
* `WhisperAdapterEncoder`: the frozen Whisper tiny.en encoder (model/whisper.py; 680k hours of real
  speech) at 50 Hz, then a small trainable adapter: Linear(384 -> C), resampling to the motion frames
  on a fixed grid, residual Conv1d blocks, Linear(C -> 64), and the phone head. The frozen part is not
  a submodule (its weights are not in checkpoints: they come from the pinned package), and training
  runs the adapter alone on features cached once per corpus (model/features.py).
* `Wav2Vec2Encoder`: the paper's encoder. The frozen CNN feature extractor runs at 50 Hz; its
  features are linearly interpolated to T frames *before* the wav2vec2 transformer (as in the
  reference implementation), then Linear(hidden -> 64).

`resample_linear` is a gather-based linear interpolation (align_corners=False semantics, like
F.interpolate's default) with a data-dependent output length that exports to ONNX cleanly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from imitator.model.config import ModelConfig
from imitator.runtime.whisper_mel import HOP

# Clips past Whisper's 30 s (WhisperAdapterEncoder.windowed): the runtime's encoder windows, in motion frames
# (runtime/animator.py, Animator's defaults), and its margin of Whisper frames around a window's sampled range.
WINDOW_FRAMES, OVERLAP_FRAMES, CONTEXT_FRAMES, SOURCE_MARGIN = 600, 30, 90, 16


def resample_linear(
    x: torch.Tensor, num_frames: int | torch.Tensor, ratio: float | None = None, offset: float = 0.0
) -> torch.Tensor:
    """(B,N,C) -> (B,T,C) by linear interpolation along time (clamped at the ends).
    ratio None: stretch to fit, position (t + 0.5) * N / T - 0.5 (= F.interpolate(mode='linear')).
    ratio r: fixed rate, position t * r + offset (source frames per output frame), so the
    alignment does not depend on how much padding the batch has."""
    # sizes are kept as tensors (arange of the runtime length) so ONNX tracing keeps them dynamic
    last = torch.arange(x.shape[1], device=x.device)[-1]
    t = torch.arange(num_frames, device=x.device).to(x.dtype)
    if ratio is None:
        pos = (t + 0.5) * ((last + 1).to(x.dtype) / (t[-1] + 1)) - 0.5
    else:
        pos = t * ratio + offset
    pos = torch.minimum(pos.clamp(min=0.0), last.to(x.dtype))
    i0 = pos.floor().long()
    i1 = torch.minimum(i0 + 1, last)
    w = (pos - i0.to(x.dtype)).view(1, -1, 1)
    return x[:, i0] * (1.0 - w) + x[:, i1] * w


def sample_at(x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """(B,N,C) -> (B,T,C): linear interpolation at fractional frame indices `positions` (T,), in [0, N-1]."""
    xp = torch.cat([x, x[:, -1:]], dim=1)  # so i0+1 is always valid (w=0 at the end)
    i0 = positions.floor().long()
    w = (positions - i0.to(x.dtype)).view(1, -1, 1)
    return xp[:, i0] * (1.0 - w) + xp[:, i0 + 1] * w


def mel_filterbank(
    n_mels: int, n_fft: int, sample_rate: int, fmin: float = 0.0, fmax: float | None = None
) -> np.ndarray:
    """HTK-style triangular mel filterbank (n_mels, n_fft//2+1), Slaney-style area normalisation."""
    fmax = fmax or sample_rate / 2

    def hz2mel(f):
        return 2595.0 * np.log10(1.0 + np.asarray(f) / 700.0)

    def mel2hz(m):
        return 700.0 * (10 ** (np.asarray(m) / 2595.0) - 1.0)

    freqs = np.linspace(0, sample_rate / 2, n_fft // 2 + 1)
    edges = mel2hz(np.linspace(hz2mel(fmin), hz2mel(fmax), n_mels + 2))
    fb = np.zeros((n_mels, len(freqs)), np.float64)
    for m in range(n_mels):
        lo, c, hi = edges[m], edges[m + 1], edges[m + 2]
        fb[m] = np.clip(np.minimum((freqs - lo) / (c - lo), (hi - freqs) / (hi - c)), 0, None)
        fb[m] *= 2.0 / (hi - lo)
    return fb.astype(np.float32)


class LogMel(nn.Module):
    """Waveform (B,S) -> log-mel (B,n_mels,N), N = S // hop + 1 (zero 'center' padding).
    STFT = conv1d with fixed windowed-DFT weights; no torch.stft, so ONNX export is trivial."""

    def __init__(self, n_mels=80, n_fft=400, hop=160, sample_rate=16000):
        super().__init__()
        self.n_fft, self.hop = n_fft, hop
        n_bins = n_fft // 2 + 1
        n = np.arange(n_fft)
        window = 0.5 - 0.5 * np.cos(2 * np.pi * n / n_fft)  # periodic Hann
        k = np.arange(n_bins)[:, None]
        ang = 2 * np.pi * k * n[None, :] / n_fft
        w = np.concatenate([np.cos(ang) * window, -np.sin(ang) * window], 0)[:, None, :]
        self.register_buffer("dft", torch.tensor(w, dtype=torch.float32), persistent=False)
        self.register_buffer("fb", torch.tensor(mel_filterbank(n_mels, n_fft, sample_rate)), persistent=False)

    def forward(self, audio: torch.Tensor) -> torch.Tensor:
        x = F.pad(audio.unsqueeze(1), (self.n_fft // 2, self.n_fft // 2))
        spec = F.conv1d(x, self.dft, stride=self.hop)  # (B, 2*bins, N)
        re, im = spec.chunk(2, dim=1)
        power = re * re + im * im
        mel = torch.matmul(self.fb, power)  # (B, n_mels, N)
        return torch.log(mel + 1e-6)


def _frame_mask(lengths: torch.Tensor | None, n: int, total: int) -> torch.Tensor | None:
    """Valid-frame mask (B,n) from per-item sample counts (lengths) given `total` padded samples."""
    if lengths is None:
        return None
    valid = torch.ceil(lengths.to(torch.float32) / total * n).long().clamp(1, n)
    return torch.arange(n, device=lengths.device)[None, :] < valid[:, None]


class EncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer with hand-written attention (reshapes use -1, so the
    legacy ONNX exporter keeps the time axis dynamic; nn.MultiheadAttention bakes it in)."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.qkv, self.out = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        B, d = x.shape[0], x.shape[2]
        q, k, v = self.qkv(self.norm1(x)).view(B, -1, 3, self.h, self.dh).permute(2, 0, 3, 1, 4)
        s = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.dh)  # (B,H,T,T)
        if pad is not None:
            s = s.masked_fill(pad[:, None, None, :], float("-inf"))
        a = torch.matmul(self.drop(torch.softmax(s, -1)), v).transpose(1, 2).reshape(B, -1, d)
        x = x + self.drop(self.out(a))
        return x + self.drop(self.ff(self.norm2(x)))


class MelEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.mel_channels
        self.logmel = LogMel(cfg.n_mels, cfg.n_fft, cfg.hop, cfg.sample_rate)
        self.convs = nn.ModuleList(
            nn.Conv1d(cfg.n_mels if i == 0 else c, c, cfg.mel_kernel, padding=cfg.mel_kernel // 2)
            for i in range(cfg.mel_conv_layers)
        )
        self.conv_norms = nn.ModuleList(nn.LayerNorm(c) for _ in range(cfg.mel_conv_layers))  # per frame
        self.frames_per_motion_frame = cfg.sample_rate / cfg.hop / cfg.fps  # 100 Hz mel -> 30 fps
        self.pos_conv = nn.Conv1d(c, c, 9, padding=4, groups=c)  # length-agnostic positional embedding
        self.layers = nn.ModuleList(
            EncoderLayer(c, cfg.mel_heads, cfg.mel_ff, cfg.mel_dropout) for _ in range(cfg.mel_transformer_layers)
        )
        self.norm = nn.LayerNorm(c)
        self.proj = nn.Linear(c, cfg.d_model)
        self.phone_head = nn.Linear(c, cfg.n_phones) if cfg.n_phones > 0 else None
        self.spec_augment: Callable[[torch.Tensor], torch.Tensor] | None = None  # set by the trainer
        self.last_phone_logits: torch.Tensor | None = None

    def features(self, audio: torch.Tensor, audio_lengths: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised log-mel (B, n_mels, N): per-utterance, per-bin mean/variance over valid frames."""
        mel = self.logmel(audio)
        mask = _frame_mask(audio_lengths, mel.shape[-1], audio.shape[-1])
        if mask is None:
            mean = mel.mean(-1, keepdim=True)
            std = mel.std(-1, keepdim=True)
        else:
            m = mask[:, None, :].to(mel.dtype)
            cnt = m.sum(-1, keepdim=True).clamp(min=2)
            mean = (mel * m).sum(-1, keepdim=True) / cnt
            std = (((mel - mean) ** 2 * m).sum(-1, keepdim=True) / (cnt - 1)).sqrt()
        mel = (mel - mean) / (std + 1e-3)
        if mask is not None:
            mel = mel * mask[:, None, :].to(mel.dtype)
        return mel

    def forward(self, audio: torch.Tensor, num_frames: int, audio_lengths: torch.Tensor | None = None) -> torch.Tensor:
        mel = self.features(audio, audio_lengths)
        if self.training and self.spec_augment is not None:
            mel = self.spec_augment(mel)
        fmask = _frame_mask(audio_lengths, mel.shape[-1], audio.shape[-1])
        h = mel
        for conv, norm in zip(self.convs, self.conv_norms, strict=True):  # local context at 100 Hz
            h = F.gelu(norm(conv(h).transpose(1, 2))).transpose(1, 2)
            if fmask is not None:  # keep padding at zero
                h = h * fmask[:, None, :].to(h.dtype)
        # frame t (time t/fps) reads mel frame t * 100/30 (mel frame k is centred at k * 10 ms)
        h = resample_linear(h.transpose(1, 2), num_frames, self.frames_per_motion_frame)  # (B,T,C)
        pad = None
        if audio_lengths is not None:
            T = num_frames if isinstance(num_frames, int) else h.shape[1]
            valid = torch.round(audio_lengths.to(torch.float32) * self.cfg.fps / self.cfg.sample_rate).long()
            pad = torch.arange(T, device=h.device)[None, :] >= valid[:, None]
            h = h.masked_fill(pad.unsqueeze(-1), 0.0)
        h = h + self.pos_conv(h.transpose(1, 2)).transpose(1, 2)
        for layer in self.layers:
            h = layer(h, pad)
        h = self.norm(h)
        self.last_phone_logits = self.phone_head(h) if self.phone_head is not None else None
        return self.proj(h)


class Wav2Vec2Encoder(nn.Module):
    """Wav2Vec2Model from a local directory; CNN frozen; interpolation to T before the transformer.

    Padding caveat: wav2vec2-base's CNN uses GroupNorm over time and its positional conv spans
    the padding, so a zero-padded item does not encode exactly as it would alone (the reference
    trains with batch 1). Use batch_size 1 for exactness with this encoder."""

    def __init__(self, cfg: ModelConfig, path: str | None = None):
        super().__init__()
        from transformers import Wav2Vec2Config, Wav2Vec2Model

        path = path or cfg.wav2vec2_path
        if cfg.wav2vec2_config is not None:  # rebuilding a trained run: weights come from its checkpoint
            self.wav2vec2 = Wav2Vec2Model(Wav2Vec2Config.from_dict(cfg.wav2vec2_config))
        elif path is not None:
            self.wav2vec2 = Wav2Vec2Model.from_pretrained(str(path), local_files_only=True)
            cfg.wav2vec2_config = self.wav2vec2.config.to_dict()
        else:
            raise ValueError("Wav2Vec2Encoder needs ModelConfig.wav2vec2_path (a local model directory)")
        self.wav2vec2.freeze_feature_encoder()
        if cfg.freeze_wav2vec2_transformer:
            for p in self.wav2vec2.parameters():
                p.requires_grad_(False)
        self.sample_rate, self.fps = cfg.sample_rate, cfg.fps
        hidden = self.wav2vec2.config.hidden_size
        cfg.wav2vec2_hidden = hidden
        self.proj = nn.Linear(hidden, cfg.d_model)
        self.phone_head = None
        self.last_phone_logits = None
        self.spec_augment = None

    def forward(self, audio: torch.Tensor, num_frames: int, audio_lengths: torch.Tensor | None = None) -> torch.Tensor:
        w = self.wav2vec2
        # zero-mean / unit-variance per utterance over the valid samples (Wav2Vec2FeatureExtractor's do_normalize)
        if audio_lengths is None:
            valid = torch.ones_like(audio)
        else:
            valid = (torch.arange(audio.shape[1], device=audio.device)[None, :] < audio_lengths[:, None]).to(
                audio.dtype
            )
        n = valid.sum(1, keepdim=True).clamp(min=1.0)
        mean = (audio * valid).sum(1, keepdim=True) / n
        var = (((audio - mean) * valid) ** 2).sum(1, keepdim=True) / n
        audio = (audio - mean) / torch.sqrt(var + 1e-7) * valid
        feats = w.feature_extractor(audio).transpose(1, 2)  # (B, N50, 512), frozen CNN
        # CNN frame k covers samples [320k, 320k + 400): centre (320k + 200) / 16000 s
        feats = resample_linear(feats, num_frames, self.sample_rate / 320 / self.fps, -200 / 320)  # (B,T,512)
        hidden, _ = w.feature_projection(feats)
        mask = None
        if audio_lengths is not None:
            valid_frames = torch.round(audio_lengths.to(torch.float32) * self.fps / self.sample_rate).long()
            mask = torch.arange(hidden.shape[1], device=audio.device)[None, :] < valid_frames[:, None]  # bool
        hidden = w.encoder(hidden, attention_mask=mask).last_hidden_state
        return self.proj(hidden)


class WhisperAdapterEncoder(nn.Module):
    """audio (B,S) -> (B,T,64): frozen Whisper features (50 Hz, 384-d), then the trainable adapter.

    Whisper output frame k is centred at 20k ms and motion frame t at t/30 s, so frame t samples
    Whisper position t * 5/3 (`frames_per_motion_frame`, a fixed grid: a window of a long clip samples
    the same positions as the whole clip). Each item is encoded alone, unpadded, at its own length
    (Whisper attends over the whole input, so padding would change its features)."""

    def __init__(self, cfg: ModelConfig, whisper: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self._frozen = [whisper]  # a list, not a submodule: not in state_dict, never trained
        c = cfg.adapter_channels
        self.frames_per_motion_frame = 1.0 / (0.02 * cfg.fps)  # 50 Hz -> 30 fps: 5/3
        self.drop = nn.Dropout(cfg.adapter_dropout)
        self.proj_in = nn.Linear(cfg.whisper_dim, c)
        self.norm_in = nn.LayerNorm(c)
        self.convs = nn.ModuleList(
            nn.Conv1d(c, c, cfg.adapter_kernel, padding=cfg.adapter_kernel // 2) for _ in range(cfg.adapter_layers)
        )
        self.conv_norms = nn.ModuleList(nn.LayerNorm(c) for _ in range(cfg.adapter_layers))
        self.norm = nn.LayerNorm(c)
        self.proj = nn.Linear(c, cfg.d_model)
        self.phone_head = nn.Linear(c, cfg.n_phones) if cfg.n_phones > 0 else None
        self.spec_augment = None  # no spectrogram augmentation: the channel is augmented before caching
        self.last_phone_logits: torch.Tensor | None = None

    @property
    def whisper(self) -> nn.Module:
        if self._frozen[0] is None:  # loaded on first use: building a run from config.json needs no weights
            from imitator.model.whisper import WhisperEncoder

            self._frozen[0] = WhisperEncoder.from_ct2(self.cfg.whisper_path)
        return self._frozen[0]

    @torch.no_grad()
    def whisper_features(
        self, audio: torch.Tensor, audio_lengths: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,S) -> Whisper features (B,N,384) and valid lengths (B,): each item alone, unpadded."""
        from imitator.model.whisper import log_mel_torch

        lengths = audio_lengths if audio_lengths is not None else torch.full((audio.shape[0],), audio.shape[1])
        # encode: windowed past Whisper's 30 s (an enrolment clip may be 300 s long), as the runtime windows it
        feats = [
            self.whisper.encode(log_mel_torch(audio[i, : int(n)])[None])[0] for i, n in enumerate(lengths.tolist())
        ]
        n = torch.tensor([f.shape[0] for f in feats])
        out = torch.zeros(len(feats), int(n.max()), feats[0].shape[1])
        for i, f in enumerate(feats):
            out[i, : f.shape[0]] = f
        return out, n

    def adapt(
        self,
        feats: torch.Tensor,
        num_frames: int,
        feature_lengths: torch.Tensor | None = None,
        positions: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The trainable part: Whisper features (B,N,384) -> (B,T,64) at the motion rate. `positions` (T,):
        the fractional feature-frame index each output frame samples, instead of the fixed grid from 0."""
        h = F.gelu(self.norm_in(self.proj_in(self.drop(feats))))  # (B,N,C)
        if positions is None:
            h = resample_linear(h, num_frames, self.frames_per_motion_frame)  # (B,T,C)
        else:
            h = sample_at(h, positions)
        pad = None
        if feature_lengths is not None:
            T = num_frames if isinstance(num_frames, int) else h.shape[1]
            valid = torch.ceil(feature_lengths.to(torch.float32) / self.frames_per_motion_frame).long()
            pad = torch.arange(T, device=h.device)[None, :] >= valid[:, None]
            h = h.masked_fill(pad.unsqueeze(-1), 0.0)
        for conv, norm in zip(self.convs, self.conv_norms, strict=True):
            h = h + F.gelu(norm(conv(self.drop(h).transpose(1, 2)).transpose(1, 2)))
            if pad is not None:
                h = h.masked_fill(pad.unsqueeze(-1), 0.0)
        h = self.norm(h)
        self.last_phone_logits = self.phone_head(h) if self.phone_head is not None else None
        return self.proj(h)

    def forward(self, audio: torch.Tensor, num_frames: int, audio_lengths: torch.Tensor | None = None) -> torch.Tensor:
        lengths = audio_lengths if audio_lengths is not None else torch.full((audio.shape[0],), audio.shape[1])
        n_source = [-(-(int(n) // HOP) // 2) for n in lengths.tolist()]
        if max(n_source) > self.whisper.n_ctx:
            if audio.shape[0] != 1:
                raise ValueError("audio longer than Whisper's 30 s is encoded one clip at a time, not in a batch")
            return self.windowed(audio[0, : int(lengths[0])], num_frames)
        feats, n = self.whisper_features(audio, audio_lengths)
        return self.adapt(feats, num_frames, n if audio_lengths is not None else None)

    @torch.no_grad()
    def windowed(
        self,
        audio: torch.Tensor,
        num_frames: int,
        window: int = WINDOW_FRAMES,
        overlap: int = OVERLAP_FRAMES,
        context: int = CONTEXT_FRAMES,
    ) -> torch.Tensor:
        """One clip longer than Whisper's 30 s (S,) -> (1,T,64), encoded as the runtime encodes it
        (runtime/animator.py, encode / encode_all: the same windows, context, margins, sampling positions and
        raised-cosine crossfade), since Whisper's positional table has no rows past 30 s. The phone head's
        output is crossfaded as probabilities, as the runtime's is; last_phone_logits holds their log."""
        from imitator.model.whisper import log_mel_torch

        mel = log_mel_torch(audio)[None]  # floored at the whole clip's maximum
        n_source = -(-mel.shape[-1] // 2)
        T = int(num_frames)
        t = torch.arange(T, dtype=torch.float32)
        positions = torch.clamp(
            t * torch.tensor(self.frames_per_motion_frame, dtype=torch.float32), 0.0, float(n_source - 1)
        )
        ramp = (0.5 - 0.5 * torch.cos(math.pi * (torch.arange(overlap, dtype=torch.float64) + 0.5) / overlap)).to(
            torch.float32
        )[:, None]
        feats = probs = None
        s = 0
        while True:
            e = min(T, s + window)
            c0, c1 = max(0, s - context), min(T, e + context)
            pos = positions[c0:c1]
            m0 = max(0, int(math.floor(float(pos[0]))) - SOURCE_MARGIN)
            m1 = min(n_source, int(math.ceil(float(pos[-1]))) + SOURCE_MARGIN + 2)
            f = self.adapt(self.whisper(mel[..., 2 * m0 : 2 * m1]), c1 - c0, None, pos - float(m0))[0, s - c0 : e - c0]
            p = (
                torch.softmax(self.last_phone_logits[0, s - c0 : e - c0], -1)
                if self.last_phone_logits is not None
                else None
            )
            if feats is None:
                feats = f.new_empty(T, f.shape[1])
                feats[s:e] = f
                probs = None if p is None else p.new_empty(T, p.shape[1])
                if p is not None:
                    probs[s:e] = p
            else:
                feats[s : s + overlap] = (1 - ramp) * feats[s : s + overlap] + ramp * f[:overlap]
                feats[s + overlap : e] = f[overlap:]
                if p is not None:
                    probs[s : s + overlap] = (1 - ramp) * probs[s : s + overlap] + ramp * p[:overlap]
                    probs[s + overlap : e] = p[overlap:]
            if e == T:
                break
            s = e - overlap
        self.last_phone_logits = None if probs is None else torch.log(probs.clamp_min(1e-30))[None]
        return feats[None]


def build_audio_encoder(cfg: ModelConfig) -> nn.Module:
    if cfg.encoder == "mel":
        return MelEncoder(cfg)
    if cfg.encoder == "whisper":
        return WhisperAdapterEncoder(cfg)
    if cfg.encoder == "wav2vec2":
        return Wav2Vec2Encoder(cfg)
    raise ValueError(f"unknown encoder {cfg.encoder!r} (expected 'mel', 'whisper' or 'wav2vec2')")


def encode_audio(
    audio_encoder: nn.Module,
    audio: torch.Tensor | None,
    num_frames: int,
    audio_lengths: torch.Tensor | None = None,
    features: torch.Tensor | None = None,
    feature_lengths: torch.Tensor | None = None,
) -> torch.Tensor:
    """(B,T,d) motion-rate features, for Imitator and the baselines alike: from the waveform `audio` (B,S), or,
    with the frozen Whisper encoder, by its trainable adapter alone from cached features (B,N,384;
    model/features.py), so training pays only the adapter's cost per step."""
    if features is None:
        return audio_encoder(audio, num_frames, audio_lengths)
    if not hasattr(audio_encoder, "adapt"):
        raise ValueError(f"cached encoder features need the Whisper encoder, not {type(audio_encoder).__name__}")
    return audio_encoder.adapt(features, num_frames, feature_lengths)
