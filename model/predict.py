"""Prediction on corpus sequences with a trained run, for any style and basis (torch).

The viseme decoder is style-free, so a sequence's viseme features depend only on its audio: they
are computed once per sequence and reused for every style, basis and template tried on it (the
quality benchmark scores dozens of profiles on the same sentences this way).

    p = Predictor(run_dir)
    verts = p.predict(seq, p.training_style(0))            # a training style, the trained basis
    verts = p.predict_profile(seq, Profile.load(prof_dir))  # an adapted profile
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from imitator.corpus.format import Sequence
from imitator.model.data import fit_audio
from imitator.model.imitator import load_run
from imitator.runtime.profile import Profile


class Predictor:
    def __init__(self, run: Path):
        self.model, self.meta = load_run(run)
        self.motion_decoder = self.model.motion_decoder
        self._visemes: dict[tuple[str, str], torch.Tensor] = {}

    @property
    def n_styles(self) -> int:
        return int(self.motion_decoder.n_styles)

    def training_style(self, k: int) -> torch.Tensor:
        return self.motion_decoder.style(torch.eye(self.n_styles)[k])

    def mean_style(self) -> torch.Tensor:
        return self.motion_decoder.style(torch.full((self.n_styles,), 1.0 / self.n_styles))

    @torch.no_grad()
    def visemes(self, seq: Sequence) -> torch.Tensor:
        """(1,T,64) for the sequence's T frames, cached by (speaker, name)."""
        key = (seq.speaker, seq.name)
        if key not in self._visemes:
            T = seq.num_frames
            cfg = self.model.cfg
            audio = torch.from_numpy(fit_audio(seq.audio, T, cfg.sample_rate, cfg.fps))[None]
            self._visemes[key] = self.model.visemes(audio, T)
        return self._visemes[key]

    @torch.no_grad()
    def predict(
        self, seq: Sequence, style_vec: torch.Tensor, weight=None, bias=None, template: np.ndarray | None = None
    ) -> np.ndarray:
        """Vertices (T,V,3) on `template` (default: the sequence's own). weight/bias: a refined basis
        (Profile.weight (V*3,64), Profile.bias), default the trained one."""
        md = self.motion_decoder
        coef = md.coefficients(self.visemes(seq), torch.as_tensor(style_vec))
        W = md.basis.weight if weight is None else torch.as_tensor(weight)
        b = md.basis.bias if bias is None else torch.as_tensor(bias).reshape(-1)
        disp = F.linear(coef, W, b).view(coef.shape[0], coef.shape[1], -1, 3)
        tpl = torch.as_tensor(seq.template if template is None else template)
        return (tpl[None, None] + disp)[0].numpy()

    def predict_profile(self, seq: Sequence, profile: Profile, template: np.ndarray | None = None) -> np.ndarray:
        return self.predict(seq, torch.from_numpy(profile.style), profile.weight, profile.bias, template)
