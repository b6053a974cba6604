"""The adaptation loss computed in coefficient space: the same number as ``imitator_loss`` on
``template + basis(coefficients)``, without ever building the (B, T, V, 3) prediction.

Why: adaptation trains only the style code (stage 1) and then the final basis Linear(64 -> 3V)
(stage 2). Everything between the coefficients and the loss is linear in the coefficients, so the
loss is a quadratic form in them. Per frame t with residual r_t = W c_t + b - (y_t - template):

    total = sum_t a_t ||r_t||^2 + sum_(t-1,t) beta_t ||r_t - r_(t-1)||^2

a_t folds MSE, the lip term and the mask (s^2 (w_mse + w_lip * lip_t) / (N * 3V)), beta_t the
velocity term (s^2 w_vel / (N_pairs * 3V)) -- exactly ``model/losses.py``'s means. Expanded,

    ||r_t||^2 = c_t' G c_t - 2 c_t . U_t + 2 c_t . W'b + ||b||^2 - 2 b . Y_t + ||Y_t||^2

with G = W'W (64 x 64) and U = Y W (T x 64). The frame sums of the terms that do not depend on the
coefficients or the basis are taken once. A step then costs O(T * 64^2) plus, when the basis is
trained, the one (T x 3V) @ (3V x 64) product for U; with a fixed basis U is computed once. Measured on a
20 s enrolment: 30 ms -> under 2 ms per style step, about 3x less per basis step (docs/results/enrolment-history.md).

Sums run in float64: the constant ||Y||^2 part is the same size as the loss, and float32 would lose
digits to the cancellation."""

from __future__ import annotations

import torch


class BasisLoss:
    """``imitator_loss(template + linear(coef, W, b), y, mask, lip_w, ...)['total']`` for a fixed batch of targets.

    y (B,T,V,3) and tpl (B,V,3) in metres, mask (B,T) bool, lip_w (B,T) or None (no lip term). ``__call__(coef, W, b)``
    takes coefficients (B,T,K), basis weight (3V,K) and bias (3V,), and is differentiable in all three."""

    def __init__(
        self,
        y: torch.Tensor,
        tpl: torch.Tensor,
        mask: torch.Tensor,
        lip_w: torch.Tensor | None,
        w_mse: float = 1.0,
        w_vel: float = 10.0,
        w_lip: float = 5.0,
        scale: float = 1.0,
    ):
        B, T = y.shape[:2]
        per = y[0, 0].numel()  # 3V entries per frame, as losses._masked_mean
        Y = (y - tpl.unsqueeze(1)).reshape(B, T, per).double()
        m = mask.double()
        a = m * (w_mse + (w_lip * lip_w.double() if lip_w is not None and w_lip > 0 else 0.0))
        self.a = a * scale**2 / (m.sum() * per).clamp(min=1.0)  # (B,T)
        if T >= 2:
            m2 = m[:, 1:] * m[:, :-1]
            self.beta = m2 * (w_vel * scale**2) / (m2.sum() * per).clamp(min=1.0)  # (B,T-1)
        else:
            self.beta = torch.zeros(B, 0, dtype=torch.float64)
        dY = Y[:, 1:] - Y[:, :-1]
        self.Y = Y
        self.a_sum = self.a.sum()
        self.aY = torch.einsum("bt,btd->d", self.a, Y)  # (3V,)
        self.const = (self.a * (Y * Y).sum(-1)).sum() + (self.beta * (dY * dY).sum(-1)).sum()
        self._fixed: tuple | None = None  # (W, U) for a basis held fixed

    def _projected_targets(self, W: torch.Tensor) -> torch.Tensor:
        """U = Y W (B,T,K): a (T x 3V) product, reused while the basis does not train (stage 1, held-out checks)."""
        if W.requires_grad:
            return self.Y @ W.double()
        if self._fixed is None or self._fixed[0] is not W:
            self._fixed = (W, self.Y @ W.double())
        return self._fixed[1]

    def __call__(self, coef: torch.Tensor, W: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        c, Wd, bd = coef.double(), W.double(), b.double()
        U = self._projected_targets(W)
        G = Wd.T @ Wd
        Wb = Wd.T @ bd  # (K,)
        dc, dU = c[:, 1:] - c[:, :-1], U[:, 1:] - U[:, :-1]
        frame = ((c @ G) * c).sum(-1) - 2 * (c * U).sum(-1) + 2 * (c @ Wb)  # (B,T)
        pair = ((dc @ G) * dc).sum(-1) - 2 * (dc * dU).sum(-1)  # (B,T-1)
        total = (self.a * frame).sum() + (self.beta * pair).sum()
        total = total + self.a_sum * (bd @ bd) - 2 * (bd @ self.aY) + self.const
        return total.to(coef.dtype)
