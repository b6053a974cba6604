"""FaceFormer-style baseline (Fan et al. 2022), rebuilt on the project's audio encoder type.

    audio (B,S) --audio encoder (Imitator's type: frozen Whisper + adapter, or mel)--> a (B,T,d)
    tokens: x_0 = s, x_i = motion_map(y_{i-1}) + s   (s = style(one-hot), y = displacement from the template)
    one post-norm transformer decoder layer over x + PPE, causal self-attention with the periodic
    ALiBi bias, diagonal cross-attention on a, then y_i = out(h_i) (zero-initialised) -> template + y

* d = 64, 4 heads, ff 128 (= 2d, FaceFormer's ratio), dropout 0.1 (`ModelConfig.d_model/heads/ff/dropout`).
* Periodic positional encoding (PPE): the sinusoidal encoding of (i mod p), p = 30.
* Temporal bias (ALiBi with period): B_h(i,j) = -floor((i-j)/p) * m_h for j <= i, -inf for j > i;
  slopes m_h = 1/4, 1/16, 1/64, 1/256 (FaceFormer's `get_slopes(4)`); added to the scaled scores.
* Cross-attention uses FaceFormer's VOCASET alignment mask (frame i sees audio frame i only): the
  softmax is over one key and equals 1, so it is exactly out(v(a_i)) (no q/k projections; no
  attention-weight dropout, which on one key could only zero it).
* Loss: MSE only (FaceFormer's), trained autoregressively (no teacher forcing), like Imitator.

KV cache is exact. The bias depends only on i-j and the mask is causal; with one decoder layer the
key/value of position j depend only on token x_j and PE(j mod p), which never change once x_j is
produced. So the cached step (`step` / `generate`) gives the same outputs as the published inference,
which re-runs the decoder over the whole prefix every frame (`generate_naive`, for `python -m benchmarks speed`-style
timing comparisons); tests/test_baselines.py checks < 1e-5 in eval mode. Training uses the cached loop
(O(T) per sequence instead of O(T^2)); with dropout active the two differ only in their dropout draws.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from imitator.model.audio_encoder import build_audio_encoder, encode_audio
from imitator.model.baselines.config import BaselineConfig
from imitator.model.config import ModelConfig
from imitator.model.viseme_decoder import sinusoidal_pe


def alibi_slopes(heads: int) -> torch.Tensor:
    """FaceFormer's get_slopes for a power-of-two head count: start = 2^(-2^-(log2 n - 3)), geometric."""
    start = 2 ** (-(2 ** -(math.log2(heads) - 3)))
    return torch.tensor([start * start**i for i in range(heads)], dtype=torch.float32)


def periodic_bias(q_pos: torch.Tensor, k_pos: torch.Tensor, slopes: torch.Tensor, period: int) -> torch.Tensor:
    """(H, Lq, Lk): -floor((i-j)/p) * m_h where j <= i, -inf where j > i."""
    dist = q_pos[:, None] - k_pos[None, :]  # i - j
    b = -torch.div(dist.clamp(min=0), period, rounding_mode="floor").to(torch.float32)
    b = slopes.view(-1, 1, 1) * b.unsqueeze(0)
    return b.masked_fill((dist < 0).unsqueeze(0), float("-inf"))


class FaceFormer(nn.Module):
    def __init__(self, cfg: ModelConfig, bcfg: BaselineConfig | None = None):
        super().__init__()
        self.cfg, self.bcfg = cfg, bcfg or BaselineConfig("faceformer")
        d, self.h = cfg.d_model, cfg.heads
        self.d, self.dh, self.p = d, d // self.h, self.bcfg.period
        self.n_styles, self.V = cfg.n_styles, cfg.num_vertices
        self.audio_encoder = build_audio_encoder(cfg)  # (B,T,d)
        self.motion_map = nn.Linear(self.V * 3, d)  # FaceFormer's vertice_map
        self.style = nn.Linear(cfg.n_styles, d, bias=False)  # obj_vector
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.cross_v, self.cross_out = nn.Linear(d, d), nn.Linear(d, d)
        self.ff1, self.ff2 = nn.Linear(d, cfg.ff), nn.Linear(cfg.ff, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop, self.attn_drop, self.pe_drop = (nn.Dropout(cfg.dropout) for _ in range(3))
        self.out = nn.Linear(d, self.V * 3)  # vertice_map_r, zero-initialised
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("slopes", alibi_slopes(self.h), persistent=False)
        self.register_buffer("ppe", sinusoidal_pe(torch.arange(self.p), d), persistent=False)  # (p, d)

    # -- pieces -----------------------------------------------------------------------------------
    def style_vector(self, style: torch.Tensor) -> torch.Tensor:
        """style ids (B,) or one-hot (B,n) -> (B,d)."""
        if style.dtype in (torch.long, torch.int32, torch.int64):
            style = F.one_hot(style, self.n_styles).to(self.style.weight.dtype)
        return self.style(style)

    def features(self, audio, num_frames: int, audio_lengths=None, features=None, feature_lengths=None) -> torch.Tensor:
        """(B,T,d) from the waveform, or from cached Whisper `features` (model.audio_encoder.encode_audio)."""
        return encode_audio(self.audio_encoder, audio, num_frames, audio_lengths, features, feature_lengths)

    def _heads(self, x):
        return x.view(x.shape[0], x.shape[1], self.h, self.dh).transpose(1, 2)

    def _post(self, h, attn, cross):
        x = self.norm1(h + self.drop(self.out_proj(attn)))
        x = self.norm2(x + self.drop(cross))
        return self.norm3(x + self.drop(self.ff2(self.drop(F.relu(self.ff1(x))))))

    def _embed(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        return self.pe_drop(tokens + self.ppe[positions % self.p].to(tokens.dtype))

    # -- cached incremental step (training and fast inference) ------------------------------------
    def step(self, token: torch.Tensor, cross_t: torch.Tensor, t: int, k_cache, v_cache):
        """token (B,d) = x_t; cross_t (B,d) = cross(a_t); k/v_cache (B,H,t,dh).
        Returns displacement y_t (B,V*3), k_cache, v_cache (B,H,t+1,dh)."""
        B = token.shape[0]
        h = self._embed(token, torch.tensor(t))
        hq = h.unsqueeze(1)
        q = self._heads(self.q_proj(hq))
        k_cache = torch.cat([k_cache, self._heads(self.k_proj(hq))], 2)
        v_cache = torch.cat([v_cache, self._heads(self.v_proj(hq))], 2)
        s = torch.matmul(q, k_cache.transpose(-1, -2)) / math.sqrt(self.dh)  # (B,H,1,t+1)
        s = s + periodic_bias(torch.tensor([t]), torch.arange(t + 1), self.slopes, self.p).unsqueeze(0)
        a = torch.matmul(self.attn_drop(torch.softmax(s, -1)), v_cache).transpose(1, 2).reshape(B, self.d)
        return self.out(self._post(h, a, cross_t)), k_cache, v_cache

    def generate(self, feats: torch.Tensor, style_vec: torch.Tensor) -> torch.Tensor:
        """Autoregressive decoding with the KV cache (differentiable: the training path).
        feats (B,T,d), style_vec (B,d) -> displacements (B,T,V,3)."""
        B, T, _ = feats.shape
        cross = self.cross_out(self.cross_v(feats))
        k = v = torch.zeros(B, self.h, 0, self.dh, dtype=feats.dtype)
        token, outs = style_vec, []
        for t in range(T):
            y, k, v = self.step(token, cross[:, t], t, k, v)
            outs.append(y)
            token = self.motion_map(y) + style_vec
        return torch.stack(outs, 1).view(B, T, self.V, 3)

    # -- published-style inference: recompute the whole prefix every frame ------------------------
    def decode_full(self, tokens: torch.Tensor, cross: torch.Tensor) -> torch.Tensor:
        """All positions at once given the tokens (B,L,d) and cross (B,L,d): -> displacements (B,L,V*3)."""
        B, L, _ = tokens.shape
        pos = torch.arange(L)
        h = self._embed(tokens, pos)
        q, k, v = self._heads(self.q_proj(h)), self._heads(self.k_proj(h)), self._heads(self.v_proj(h))
        s = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.dh) + periodic_bias(pos, pos, self.slopes, self.p)
        a = torch.matmul(self.attn_drop(torch.softmax(s, -1)), v).transpose(1, 2).reshape(B, L, self.d)
        return self.out(self._post(h, a, cross))

    def generate_naive(self, feats: torch.Tensor, style_vec: torch.Tensor) -> torch.Tensor:
        """FaceFormer's own inference loop: O(T^2), the prefix decoder re-run each frame."""
        B, T, _ = feats.shape
        cross = self.cross_out(self.cross_v(feats))
        tokens = style_vec.unsqueeze(1)
        outs = []
        for t in range(T):
            y = self.decode_full(tokens, cross[:, : t + 1])[:, -1]
            outs.append(y)
            tokens = torch.cat([tokens, (self.motion_map(y) + style_vec).unsqueeze(1)], 1)
        return torch.stack(outs, 1).view(B, T, self.V, 3)

    # -- full model -------------------------------------------------------------------------------
    def decode(self, feats, style_onehot, template, frame_mask=None) -> torch.Tensor:
        """feats (B,T,d), style one-hot (B,n) or ids (B,), template (B,V,3) -> vertices (B,T,V,3).
        frame_mask is unused: decoding is causal, so trailing padding cannot reach valid frames."""
        return template.unsqueeze(1) + self.generate(feats, self.style_vector(style_onehot))

    def forward(
        self, audio, num_frames: int, style, template, audio_lengths=None, features=None, feature_lengths=None
    ) -> dict:
        feats = self.features(audio, num_frames, audio_lengths, features, feature_lengths)
        return {
            "vertices": self.decode(feats, style, template.unsqueeze(0) if template.dim() == 2 else template),
            "phone_logits": getattr(self.audio_encoder, "last_phone_logits", None),
        }

    def num_parameters(self) -> dict:
        enc = sum(p.numel() for p in self.audio_encoder.parameters())
        tot = sum(p.numel() for p in self.parameters())
        return {"audio_encoder": enc, "decoder": tot - enc, "total": tot}
