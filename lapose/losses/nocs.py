"""NOCS coordinate losses with learned per-pixel uncertainty (aleatoric losses).

All losses take μ (B, 3, H, W), the log-variance s = log σ² (B, 1 or 3, H, W), the target
NOCS map (B, 3, H, W) and the visible mask M (B, 1, H, W); every sample is normalised over
its own mask pixels, then samples are averaged, so small and large objects weigh the same.
"""
from __future__ import annotations

import torch

_MASK_EPS = 1e-5


def _masked_mean(per_pixel: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    num = (per_pixel * mask).flatten(1).sum(dim=1)
    return (num / (mask.flatten(1).sum(dim=1) + _MASK_EPS)).mean()


def _check(mu: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, log_var: torch.Tensor | None) -> None:
    if mu.shape != target.shape or mu.ndim != 4 or mu.shape[1] != 3:
        raise ValueError(f"mu and target must both be (B, 3, H, W), got {tuple(mu.shape)} and {tuple(target.shape)}")
    if mask.shape != (mu.shape[0], 1, *mu.shape[2:]):
        raise ValueError(f"mask must be (B, 1, H, W) = {(mu.shape[0], 1, *mu.shape[2:])}, got {tuple(mask.shape)}")
    if log_var is not None and (log_var.ndim != 4 or log_var.shape[1] not in (1, 3)
                                or log_var.shape[2:] != mu.shape[2:] or log_var.shape[0] != mu.shape[0]):
        raise ValueError(f"log_var must be (B, 1 or 3, H, W), got {tuple(log_var.shape)}")


def laplace_nocs_loss(mu: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                      balance: float = 15.0) -> torch.Tensor:
    """Laplacian aleatoric loss: per pixel ``λ·e^{−s/2}·‖μ − x‖₁ + s/2`` (λ = ``balance``).

    This is the official code's form: with s = log σ², it is λ‖Δ‖₁/σ + log σ (MonoPair's
    Laplace NLL with √2 replaced by λ = 15); the paper writes λ/σ² and log σ².
    """
    _check(mu, target, mask, log_var)
    err = (mu - target).abs()
    if log_var.shape[1] == 1:
        per_pixel = balance * torch.exp(-0.5 * log_var) * err.sum(dim=1, keepdim=True) + 0.5 * log_var
    else:
        per_pixel = (balance * torch.exp(-0.5 * log_var) * err + 0.5 * log_var).sum(dim=1, keepdim=True)
    return _masked_mean(per_pixel, mask)


def gaussian_nocs_loss(mu: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor,
                       mask: torch.Tensor) -> torch.Tensor:
    """Gaussian aleatoric loss (ablation F): ``Σ_c ½·e^{−s}·Δ_c² + ½·s`` (Kendall & Gal).

    As in the official code the log term is counted once per channel and there is no λ.
    """
    _check(mu, target, mask, log_var)
    sq = (mu - target) ** 2
    # A 1-channel s broadcasts over x, y, z, so its log term is counted three times.
    per_pixel = 0.5 * torch.exp(-log_var) * sq + 0.5 * log_var
    return _masked_mean(per_pixel.sum(dim=1, keepdim=True), mask)


def plain_nocs_loss(mu: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, tau: float = 0.03) -> torch.Tensor:
    """No-uncertainty coordinate loss (ablation rows A–D): Huber-like, Δ²/(2τ) below τ, |Δ| − τ/2 above."""
    _check(mu, target, mask, None)
    err = (mu - target).abs()
    per_pixel = torch.where(err <= tau, err ** 2 / (2 * tau), err - tau / 2).sum(dim=1, keepdim=True)
    return _masked_mean(per_pixel, mask)
