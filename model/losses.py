"""Training losses (paper eq. 1): L = w_mse * MSE + w_vel * velocity MSE + w_lip * lip term.

All terms are means (not sums) so their size does not depend on sequence length or V:
  MSE  = mean over valid frames, vertices and coordinates of (y - y_hat)^2
  vel  = mean over valid consecutive frame pairs of ((y_t - y_t-1) - (y_hat_t - y_hat_t-1))^2
  lip  = mean over valid frames, vertices and coordinates of w_t * (y - y_hat)^2
         (w_t: Gaussian lip-closure weights from `<seq>.labels.npz`, 0 elsewhere)
Errors are multiplied by `scale` first (1000: metres -> mm), a constant factor that keeps the
gradients far above Adam's epsilon.
"""

from __future__ import annotations

import torch


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (B,T,...) with mask (B,T) -> mean over masked entries."""
    m = mask.to(x.dtype).view(*mask.shape, *([1] * (x.dim() - 2)))
    per = x[0, 0].numel()
    return (x * m).sum() / (m.sum() * per).clamp(min=1.0)


def reconstruction_loss(pred, target, mask, scale: float = 1.0):
    return _masked_mean(((pred - target) * scale) ** 2, mask)


def velocity_loss(pred, target, mask, scale: float = 1.0):
    if pred.shape[1] < 2:
        return pred.sum() * 0.0
    dv = ((pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])) * scale
    return _masked_mean(dv**2, mask[:, 1:] & mask[:, :-1])


def lip_loss(pred, target, weights, mask, scale: float = 1.0):
    w = weights.view(*weights.shape, *([1] * (pred.dim() - 2)))
    return _masked_mean(w * ((pred - target) * scale) ** 2, mask)


def imitator_loss(
    pred, target, mask=None, lip_weights=None, w_mse=1.0, w_vel=10.0, w_lip=5.0, scale: float = 1.0
) -> dict:
    """pred/target (B,T,V,3); mask (B,T) bool (None = all valid); lip_weights (B,T) or None.
    Returns dict with 'total', 'mse', 'vel', 'lip' (unweighted terms)."""
    if mask is None:
        mask = torch.ones(pred.shape[:2], dtype=torch.bool, device=pred.device)
    mse = reconstruction_loss(pred, target, mask, scale)
    vel = velocity_loss(pred, target, mask, scale)
    total = w_mse * mse + w_vel * vel
    lip = pred.sum() * 0.0
    if lip_weights is not None and w_lip > 0:
        lip = lip_loss(pred, target, lip_weights, mask, scale)
        total = total + w_lip * lip
    return {"total": total, "mse": mse, "vel": vel, "lip": lip}
