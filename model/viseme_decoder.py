"""The autoregressive viseme decoder: one post-norm transformer decoder layer (d 64, 4 heads,
ff 128, dropout 0.1), as in the paper and its reference implementation, written out by hand.

Input sequence: h_0 = start token (zeros) + PE(0), h_i = v_{i-1} + PE(i); output at position i
is the viseme feature v_i of motion frame i. Self-attention is causal. Cross-attention uses the
paper's diagonal alignment bias: frame i attends only audio frame i, so its softmax is over a
single key and equals 1; cross-attention is exactly out_proj(v_proj(a_i)) and is computed for
all frames at once (q/k projections of the cross-attention would have no effect and are omitted).

PE is the sinusoidal encoding of Vaswani et al., indexed by the time position (the reference
code's `pe[:x.size(0)]` on a batch-first tensor, which gives every frame position 0, is the
known defect avoided here). It is computed on the fly, so there is no sequence-length cap.

No style enters this module. Three equivalent ways to run it (equal in eval mode):
  * `step(prev, audio_t, t, k_cache, v_cache)`: one incremental step with a key/value cache,
    a pure function of tensors (ready for ONNX export with explicit cache inputs/outputs);
  * `generate(audio)`: the autoregressive loop over `step` (used for training too);
  * `forward(inputs, audio)`: teacher-forced full-sequence pass given the fed-back inputs.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from imitator.model.config import ModelConfig


def sinusoidal_pe(positions: torch.Tensor, d: int) -> torch.Tensor:
    """positions (...,) -> (..., d): [sin(p w_0), cos(p w_0), sin(p w_1), ...], w_k = 10000^(-2k/d)."""
    k = torch.arange(0, d, 2, device=positions.device, dtype=torch.float32)
    freq = torch.exp(k * (-math.log(10000.0) / d))
    ang = positions.to(torch.float32).unsqueeze(-1) * freq
    return torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)


class VisemeDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, self.h = cfg.d_model, cfg.heads
        assert d % self.h == 0
        self.d, self.dh = d, d // self.h
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.cross_v = nn.Linear(d, d)
        self.cross_out = nn.Linear(d, d)
        self.ff1, self.ff2 = nn.Linear(d, cfg.ff), nn.Linear(cfg.ff, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)
        self.attn_drop = nn.Dropout(cfg.dropout)

    # -- pieces shared by all paths ------------------------------------------------------------
    def cross(self, audio: torch.Tensor) -> torch.Tensor:
        """Diagonal cross-attention for any number of frames: (...,d) -> (...,d)."""
        return self.cross_out(self.cross_v(audio))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B,L,d) -> (B,H,L,dh)
        return x.view(x.shape[0], x.shape[1], self.h, self.dh).transpose(1, 2)

    def _post(self, h: torch.Tensor, attn: torch.Tensor, cross: torch.Tensor) -> torch.Tensor:
        x = self.norm1(h + self.drop(self.out_proj(attn)))
        x = self.norm2(x + self.drop(cross))
        return self.norm3(x + self.drop(self.ff2(self.drop(F.relu(self.ff1(x))))))

    # -- incremental step ------------------------------------------------------------------------
    def step(
        self,
        prev: torch.Tensor,
        audio_t: torch.Tensor,
        t: torch.Tensor | int,
        k_cache: torch.Tensor,
        v_cache: torch.Tensor,
    ):
        """prev (B,d): previous output (zeros at t=0); audio_t (B,d); t: position;
        k_cache, v_cache (B,H,t,dh). Returns out (B,d), k_cache (B,H,t+1,dh), v_cache."""
        if not torch.is_tensor(t):
            t = torch.tensor(float(t))
        h = prev + sinusoidal_pe(t, self.d).to(prev.dtype)  # (B,d)
        hq = h.unsqueeze(1)
        q = self._heads(self.q_proj(hq))  # (B,H,1,dh)
        k_cache = torch.cat([k_cache, self._heads(self.k_proj(hq))], dim=2)
        v_cache = torch.cat([v_cache, self._heads(self.v_proj(hq))], dim=2)
        w = torch.softmax(torch.matmul(q, k_cache.transpose(-1, -2)) / math.sqrt(self.dh), dim=-1)
        a = torch.matmul(self.attn_drop(w), v_cache)  # (B,H,1,dh)
        a = a.transpose(1, 2).reshape(prev.shape[0], self.d)
        return self._post(h, a, self.cross(audio_t)), k_cache, v_cache

    def empty_cache(self, batch: int, device=None, dtype=torch.float32):
        z = torch.zeros(batch, self.h, 0, self.dh, device=device, dtype=dtype)
        return z, z.clone()

    def generate(self, audio: torch.Tensor) -> torch.Tensor:
        """Autoregressive decoding with the KV cache: audio (B,T,d) -> visemes (B,T,d).
        Differentiable, so it is also the training path (no teacher forcing)."""
        B, T, _ = audio.shape
        k, v = self.empty_cache(B, audio.device, audio.dtype)
        prev = torch.zeros(B, self.d, device=audio.device, dtype=audio.dtype)  # zero start token
        outs = []
        for t in range(T):
            prev, k, v = self.step(prev, audio[:, t], t, k, v)
            outs.append(prev)
        return torch.stack(outs, dim=1)

    # -- teacher-forced full sequence ----------------------------------------------------------
    def forward(self, inputs: torch.Tensor, audio: torch.Tensor) -> torch.Tensor:
        """inputs (B,L,d): fed-back features [start(=0), v_0, ..., v_{L-2}]; audio (B,L,d).
        Returns (B,L,d) outputs with a causal mask."""
        B, L, _ = inputs.shape
        h = inputs + sinusoidal_pe(torch.arange(L, device=inputs.device), self.d).to(inputs.dtype)
        q, k, v = self._heads(self.q_proj(h)), self._heads(self.k_proj(h)), self._heads(self.v_proj(h))
        s = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.dh)
        causal = torch.ones(L, L, dtype=torch.bool, device=inputs.device).triu(1)
        w = torch.softmax(s.masked_fill(causal, float("-inf")), dim=-1)
        a = torch.matmul(self.attn_drop(w), v).transpose(1, 2).reshape(B, L, self.d)
        return self._post(h, a, self.cross(audio))
