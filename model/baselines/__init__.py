"""Baselines the paper compares against, rebuilt on the project's audio encoder type:
FaceFormer-style (`faceformer.py`, autoregressive transformer over motion) and VOCA-style
(`voca.py`, windowed conv encoder, not autoregressive). Trained by `train.py`
(`imitator train-baseline faceformer|voca CORPUS --out RUN`), loaded by `load_baseline(RUN)`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from imitator.model.baselines.config import KINDS, BaselineConfig
from imitator.model.config import ModelConfig


def build_baseline(cfg: ModelConfig, bcfg: BaselineConfig) -> torch.nn.Module:
    if bcfg.kind == "faceformer":
        from imitator.model.baselines.faceformer import FaceFormer

        return FaceFormer(cfg, bcfg)
    if bcfg.kind == "voca":
        from imitator.model.baselines.voca import VOCA

        return VOCA(cfg, bcfg)
    raise ValueError(f"unknown baseline kind {bcfg.kind!r} (expected one of {KINDS})")


@torch.no_grad()
def decode_styles(
    model, feats: torch.Tensor, template: torch.Tensor, styles, frame_mask=None, max_batch: int = 64
) -> torch.Tensor:
    """Every requested training style for a batch of encoded sequences at once (the encoder runs once).
    feats (B,T,d), template (B,V,3), styles: list of style indices -> (K,B,T,V,3)."""
    B = feats.shape[0]
    styles = list(styles)
    per = max(1, max_batch // B)
    outs = []
    for s in range(0, len(styles), per):
        ks = torch.tensor(styles[s : s + per])
        K = len(ks)
        fm = None if frame_mask is None else frame_mask.repeat(K, 1)
        y = model.decode(feats.repeat(K, 1, 1), ks.repeat_interleave(B), template.repeat(K, 1, 1), fm)
        outs.append(y.view(K, B, *y.shape[1:]))
    return torch.cat(outs, 0)


class Baseline:
    """A trained baseline: `predict(audio (S,), template (V,3), style_index) -> (T,V,3)` numpy."""

    def __init__(self, model: torch.nn.Module, meta: dict):
        self.model, self.meta = model.eval(), meta
        self.kind = meta["kind"]
        self.styles = meta.get("styles", [])
        self.n_styles = model.n_styles
        self.sample_rate, self.fps = model.cfg.sample_rate, model.cfg.fps

    def _inputs(self, audio, template, num_frames):
        from imitator.constants import num_frames_for

        a = torch.as_tensor(np.asarray(audio, np.float32)).reshape(1, -1)
        T = num_frames or num_frames_for(a.shape[1], self.sample_rate, self.fps)
        from imitator.model.data import fit_audio

        a = torch.from_numpy(fit_audio(a[0].numpy(), T, self.sample_rate, self.fps))[None]
        return a, torch.as_tensor(np.asarray(template, np.float32))[None], T

    @torch.no_grad()
    def predict(self, audio, template, style_index: int = 0, num_frames: int | None = None) -> np.ndarray:
        return self.predict_styles(audio, template, [int(style_index)], num_frames)[0]

    @torch.no_grad()
    def predict_styles(self, audio, template, styles=None, num_frames: int | None = None) -> np.ndarray:
        """(K,T,V,3) for the given training-style indices (default: all), encoding the audio once."""
        a, tpl, T = self._inputs(audio, template, num_frames)
        feats = self.model.features(a, T)
        styles = range(self.n_styles) if styles is None else styles
        return decode_styles(self.model, feats, tpl, styles)[:, 0].numpy()

    @torch.no_grad()
    def predict_naive(self, audio, template, style_index: int = 0, num_frames: int | None = None) -> np.ndarray:
        """FaceFormer only: the published O(T^2) inference (whole prefix recomputed every frame)."""
        if self.kind != "faceformer":
            return self.predict(audio, template, style_index, num_frames)
        a, tpl, T = self._inputs(audio, template, num_frames)
        feats = self.model.features(a, T)
        sv = self.model.style_vector(torch.tensor([int(style_index)]))
        return (tpl.unsqueeze(1) + self.model.generate_naive(feats, sv))[0].numpy()


def load_baseline(run_dir: Path, which: str = "best") -> Baseline:
    run_dir = Path(run_dir)
    meta = json.loads((run_dir / "config.json").read_text())
    model = build_baseline(ModelConfig.from_dict(meta["model"]), BaselineConfig.from_dict(meta["baseline"]))
    ckpt = torch.load(run_dir / f"{which}.pt", map_location="cpu", weights_only=False)
    model.load_state_dict(ckpt["model"])
    return Baseline(model, meta)
