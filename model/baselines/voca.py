"""VOCA-style baseline (Cudeiro et al. 2019), rebuilt on the project's audio encoder type. Not autoregressive.

    audio (B,S) --audio encoder (Imitator's type: frozen Whisper + adapter, or mel)--> a (B,T,64), zeroed on padded
    frames
    for each frame t: window a[t-8 .. t+7] (16 frames, zeros beyond the sequence), subject one-hot
    concatenated to every window frame -> 4 x [Conv1d(k3, stride 2) + LeakyReLU] (16 -> 1)
    -> [flat ; one-hot] -> fc 128 (tanh) -> fc 50 (linear) -> decoder Linear(50 -> V*3), zero-initialised
    -> template + offsets

As in VOCA: the subject condition enters the encoder input and again before the fully connected
layers; the decoder is linear (VOCA initialises it from PCA of the training meshes; here it starts at
zero, so the first prediction is the template). Deviation: VOCA windows DeepSpeech features, here the
window is over the (contextual) encoder features, so both baselines and Imitator share one encoder type.

Loss: position MSE + 10 x velocity MSE (VOCA's weights: position 1.0, velocity 10.0), both on errors in mm
(`TrainConfig.loss_scale`), the same scale as Imitator's losses. Padded frames are zeroed before
windowing, so a padded item predicts exactly as it would alone.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from imitator.model.audio_encoder import build_audio_encoder, encode_audio
from imitator.model.baselines.config import BaselineConfig
from imitator.model.config import ModelConfig


class VOCA(nn.Module):
    def __init__(self, cfg: ModelConfig, bcfg: BaselineConfig | None = None):
        super().__init__()
        self.cfg, self.bcfg = cfg, bcfg or BaselineConfig("voca")
        self.n_styles, self.V, self.W = cfg.n_styles, cfg.num_vertices, self.bcfg.window
        self.audio_encoder = build_audio_encoder(cfg)
        chans = [cfg.d_model + cfg.n_styles, *self.bcfg.voca_channels]
        self.convs = nn.ModuleList(
            nn.Conv1d(a, b, 3, stride=2, padding=1) for a, b in zip(chans[:-1], chans[1:], strict=True)
        )
        L = self.W
        for _ in self.convs:
            L = (L + 2 - 3) // 2 + 1
        self.fc1 = nn.Linear(chans[-1] * L + cfg.n_styles, self.bcfg.voca_fc)
        self.fc2 = nn.Linear(self.bcfg.voca_fc, self.bcfg.voca_bottleneck)
        self.decoder = nn.Linear(self.bcfg.voca_bottleneck, self.V * 3)
        nn.init.zeros_(self.decoder.weight)
        nn.init.zeros_(self.decoder.bias)

    def features(self, audio, num_frames: int, audio_lengths=None, features=None, feature_lengths=None) -> torch.Tensor:
        """(B,T,d) from the waveform, or from cached Whisper `features` (model.audio_encoder.encode_audio)."""
        return encode_audio(self.audio_encoder, audio, num_frames, audio_lengths, features, feature_lengths)

    def _onehot(self, style: torch.Tensor) -> torch.Tensor:
        if style.dtype in (torch.long, torch.int32, torch.int64):
            return F.one_hot(style, self.n_styles).to(torch.float32)
        return style.to(torch.float32)

    def offsets(self, feats: torch.Tensor, style: torch.Tensor, frame_mask: torch.Tensor | None = None) -> torch.Tensor:
        """feats (B,T,d), style ids (B,) or one-hot (B,n), frame_mask (B,T) bool -> offsets (B,T,V,3)."""
        B, T, d = feats.shape
        if frame_mask is not None:
            feats = feats * frame_mask.unsqueeze(-1).to(feats.dtype)
        left = self.W // 2
        x = F.pad(feats.transpose(1, 2), (left, self.W - 1 - left))  # (B,d,T+W-1)
        win = x.unfold(2, self.W, 1)  # (B,d,T,W): frames t-8..t+7
        oh = self._onehot(style).to(feats.dtype)
        win = torch.cat([win, oh.view(B, -1, 1, 1).expand(B, self.n_styles, T, self.W)], 1)
        h = win.permute(0, 2, 1, 3).reshape(B * T, d + self.n_styles, self.W)
        for conv in self.convs:
            h = F.leaky_relu(conv(h), 0.2)
        h = torch.cat([h.flatten(1), oh.repeat_interleave(T, 0)], 1)
        h = self.fc2(torch.tanh(self.fc1(h)))
        return self.decoder(h).view(B, T, self.V, 3)

    def decode(self, feats, style, template, frame_mask=None) -> torch.Tensor:
        return template.unsqueeze(1) + self.offsets(feats, style, frame_mask)

    def forward(
        self, audio, num_frames: int, style, template, audio_lengths=None, features=None, feature_lengths=None
    ) -> dict:
        feats = self.features(audio, num_frames, audio_lengths, features, feature_lengths)
        mask = None
        if audio_lengths is not None:
            valid = torch.round(audio_lengths.to(torch.float32) * self.cfg.fps / self.cfg.sample_rate).long()
            mask = torch.arange(num_frames)[None, :] < valid[:, None]
        tpl = template.unsqueeze(0) if template.dim() == 2 else template
        return {
            "vertices": self.decode(feats, style, tpl, mask),
            "phone_logits": getattr(self.audio_encoder, "last_phone_logits", None),
        }

    def num_parameters(self) -> dict:
        enc = sum(p.numel() for p in self.audio_encoder.parameters())
        tot = sum(p.numel() for p in self.parameters())
        return {"audio_encoder": enc, "decoder": tot - enc, "total": tot}
