"""The style-adaptable motion decoder.

style embedding  S = Linear(n_styles -> 64, bias=False)(one-hot)   (or a raw 64-d vector, for adapted profiles)
coefficients     c = 4 x [Linear + LeakyReLU(0.01)]([v_t ; S])     (128 -> 64 -> 64 -> 64 -> 64)
displacement     d = basis(c), basis = Linear(64 -> V*3), weight and bias zero-initialised
vertices         y = template + d                                     (metres)

`coefficients` are what the export uses as glTF morph weights (basis columns = morph targets,
basis bias folded into the base mesh).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from imitator.model.config import ModelConfig


class MotionDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.n_styles, self.num_vertices = cfg.n_styles, cfg.num_vertices
        self.style = nn.Linear(cfg.n_styles, d, bias=False)
        layers, din = [], 2 * d
        for _ in range(cfg.n_motion_layers):
            layers += [nn.Linear(din, d), nn.LeakyReLU(cfg.leaky_slope)]
            din = d
        self.mlp = nn.Sequential(*layers)
        self.basis = nn.Linear(d, cfg.num_vertices * 3)
        nn.init.zeros_(self.basis.weight)
        nn.init.zeros_(self.basis.bias)

    def style_vector(self, style: torch.Tensor) -> torch.Tensor:
        """One-hot / soft weights (B,n_styles) or integer ids (B,) -> style embedding (B,64)."""
        if not torch.is_floating_point(style):
            style = torch.nn.functional.one_hot(style.long(), self.n_styles).to(self.style.weight.dtype)
        return self.style(style)

    def coefficients(self, visemes: torch.Tensor, style_vec: torch.Tensor) -> torch.Tensor:
        """visemes (B,T,64), style_vec (B,64) or (64,) -> basis coefficients (B,T,64)."""
        if style_vec.dim() == 1:
            style_vec = style_vec.expand(visemes.shape[0], -1)
        s = style_vec.unsqueeze(1).expand(-1, visemes.shape[1], -1)
        return self.mlp(torch.cat([visemes, s], dim=-1))

    def displacement(self, coefficients: torch.Tensor) -> torch.Tensor:
        B, T, _ = coefficients.shape
        return self.basis(coefficients).view(B, T, self.num_vertices, 3)

    def forward(self, visemes: torch.Tensor, style_vec: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
        """-> vertices (B,T,V,3) = template (B,V,3) or (V,3) + displacement."""
        disp = self.displacement(self.coefficients(visemes, style_vec))
        if template.dim() == 2:
            template = template.unsqueeze(0)
        return template.unsqueeze(1) + disp
