"""Adam (Kingma & Ba 2015) for the adaptation's few tensors, without ``torch.optim``.

Why not torch.optim.Adam: its first step imports torch._dynamo, 0.9 s on a fast 2-core VM and ~3 s on a
slow one, which is more than the whole style stage takes with model/basis_loss.py and is paid by every
enrolment (each runs in a fresh worker process). The update is torch.optim.Adam's with its defaults
(betas 0.9 / 0.999, eps 1e-8, no weight decay, no amsgrad); tests/test_adapt.py checks they agree step
for step."""

from __future__ import annotations

import torch


class Adam:
    """Param groups as torch.optim: [{"params": [tensors], "lr": float}, ...]."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.groups = [{"params": list(g["params"]), "lr": float(g["lr"])} for g in groups]
        self.betas, self.eps, self.steps = betas, eps, 0
        self._m = {id(p): torch.zeros_like(p) for g in self.groups for p in g["params"]}
        self._v = {id(p): torch.zeros_like(p) for g in self.groups for p in g["params"]}

    def zero_grad(self) -> None:
        for g in self.groups:
            for p in g["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.steps += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.steps, 1 - b2**self.steps
        for g in self.groups:
            for p in g["params"]:
                if p.grad is None:
                    continue
                m, v = self._m[id(p)], self._v[id(p)]
                m.lerp_(p.grad, 1 - b1)
                v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                denom = (v.sqrt() / c2**0.5).add_(self.eps)
                p.addcdiv_(m, denom, value=-g["lr"] / c1)
