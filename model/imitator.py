"""The full Imitator model: audio encoder -> autoregressive viseme decoder -> motion decoder.

audio (B,S) 16 kHz --encoder--> a (B,T,64) --viseme decoder (style-free, KV cache)--> v (B,T,64)
[v ; style] --motion decoder--> coefficients (B,T,64) --basis--> template + displacement (B,T,V,3)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from imitator.constants import num_frames_for
from imitator.model.audio_encoder import build_audio_encoder, encode_audio
from imitator.model.config import ModelConfig
from imitator.model.motion_decoder import MotionDecoder
from imitator.model.viseme_decoder import VisemeDecoder


class Imitator(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.audio_encoder = build_audio_encoder(cfg)
        self.viseme_decoder = VisemeDecoder(cfg)
        self.motion_decoder = MotionDecoder(cfg)

    def style_vector(self, style: torch.Tensor) -> torch.Tensor:
        return self.motion_decoder.style_vector(style)

    def encode(
        self,
        audio: torch.Tensor | None,
        num_frames: int,
        audio_lengths: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        feature_lengths: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Audio features (B,T,64): from the waveform, or (Whisper encoder) from its cached frozen features."""
        return encode_audio(self.audio_encoder, audio, num_frames, audio_lengths, features, feature_lengths)

    def visemes(
        self,
        audio: torch.Tensor | None,
        num_frames: int,
        audio_lengths: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        feature_lengths: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Style-agnostic viseme features (B,T,64), cached incremental decoding."""
        return self.viseme_decoder.generate(self.encode(audio, num_frames, audio_lengths, features, feature_lengths))

    def forward_autoregressive(
        self,
        audio: torch.Tensor | None,
        num_frames: int,
        style: torch.Tensor | None,
        template: torch.Tensor,
        audio_lengths: torch.Tensor | None = None,
        style_vec: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        feature_lengths: torch.Tensor | None = None,
    ) -> dict:
        """audio (B,S) (or cached Whisper `features`); style: one-hot (B,n_styles) or ids (B,), or pass
        style_vec (B,64)/(64,) instead; template (B,V,3) or (V,3). No teacher forcing. Returns vertices,
        visemes, coefficients, phone_logits."""
        vis = self.visemes(audio, num_frames, audio_lengths, features, feature_lengths)
        if style_vec is None:
            style_vec = self.style_vector(style)
        coef = self.motion_decoder.coefficients(vis, style_vec)
        disp = self.motion_decoder.displacement(coef)
        if template.dim() == 2:
            template = template.unsqueeze(0)
        return {
            "vertices": template.unsqueeze(1) + disp,
            "visemes": vis,
            "coefficients": coef,
            "phone_logits": getattr(self.audio_encoder, "last_phone_logits", None),
        }

    @torch.no_grad()
    def generate(self, audio, template, style=None, style_vec=None, num_frames: int | None = None) -> np.ndarray:
        """Inference on one clip: audio (S,) float32 16 kHz (numpy or tensor), template (V,3).
        style: a training-style index (int) or one-hot; or style_vec (64,). Returns vertices (T,V,3)."""
        was = self.training
        self.eval()
        a = torch.as_tensor(np.asarray(audio, np.float32)).reshape(1, -1)
        tpl = torch.as_tensor(np.asarray(template, np.float32))
        T = num_frames or num_frames_for(a.shape[1], self.cfg.sample_rate, self.cfg.fps)
        if style_vec is not None:
            sv = torch.as_tensor(np.asarray(style_vec, np.float32)).reshape(1, -1)
            out = self.forward_autoregressive(a, T, None, tpl, style_vec=sv)
        else:
            style = 0 if style is None else style
            if isinstance(style, (int, np.integer)):
                s = torch.tensor([int(style)])
            else:
                s = torch.as_tensor(np.asarray(style, np.float32)).reshape(1, -1)
            out = self.forward_autoregressive(a, T, s, tpl)
        self.train(was)
        return out["vertices"][0].numpy()

    def num_parameters(self) -> dict:
        def count(m):
            return sum(p.numel() for p in m.parameters())

        return {
            "audio_encoder": count(self.audio_encoder),
            "viseme_decoder": count(self.viseme_decoder),
            "motion_decoder": count(self.motion_decoder),
            "total": count(self),
        }


def load_run(run_dir: Path, which: str = "best", map_location="cpu") -> tuple[Imitator, dict]:
    """Rebuild a trained model from a run directory (config.json + best.pt/last.pt).
    Returns (model in eval mode, config.json dict)."""
    run_dir = Path(run_dir)
    meta = json.loads((run_dir / "config.json").read_text())
    cfg = ModelConfig.from_dict(meta["model"])
    model = Imitator(cfg)
    ckpt = torch.load(run_dir / f"{which}.pt", map_location=map_location, weights_only=False)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, meta
