"""NOCS uncertainty losses (lapose.losses.nocs): values by hand, optima, mask normalisation."""
import math

import pytest
import torch

from lapose.losses import gaussian_nocs_loss, laplace_nocs_loss, plain_nocs_loss


def _maps(seed=0, b=2, r=8):
    g = torch.Generator().manual_seed(seed)
    mu, target = torch.rand(b, 3, r, r, generator=g) - 0.5, torch.rand(b, 3, r, r, generator=g) - 0.5
    mask = (torch.rand(b, 1, r, r, generator=g) > 0.4).float()
    return mu, target, mask


def test_laplace_loss_value_by_hand():
    mu = torch.zeros(1, 3, 1, 2)
    target = torch.tensor([0.1, -0.2, 0.3]).reshape(1, 3, 1, 1).expand(1, 3, 1, 2).clone()
    s = torch.tensor([[[[0.0, 2.0]]]])
    mask = torch.tensor([[[[1.0, 0.0]]]])  # second pixel masked out
    expected = 15 * math.exp(0.0) * 0.6 + 0.0
    assert float(laplace_nocs_loss(mu, s, target, mask)) == pytest.approx(expected / (1 + 1e-5), rel=1e-6)
    mask = torch.ones(1, 1, 1, 2)
    expected = (15 * 0.6 + 0.0 + 15 * math.exp(-1.0) * 0.6 + 1.0) / 2
    assert float(laplace_nocs_loss(mu, s, target, mask)) == pytest.approx(expected, rel=1e-5)


def test_laplace_optimum_is_two_log_lambda_error():
    """∂ℓ/∂s = 0 at s = 2·log(λ‖Δ‖₁): large errors ⇒ large variance."""
    mu, target, mask = _maps()
    err = (mu - target).abs().sum(1, keepdim=True)
    s = (2 * torch.log(15 * err)).requires_grad_(True)
    laplace_nocs_loss(mu, s, target, mask).backward()
    assert s.grad.abs().max() < 1e-6
    s2 = (2 * torch.log(15 * err) + 0.5).requires_grad_(True)
    laplace_nocs_loss(mu, s2, target, mask).backward()
    assert (s2.grad[mask.bool()] > 0).all()


def test_gaussian_optimum_is_mean_squared_error():
    mu, target, mask = _maps(1)
    s = torch.log(((mu - target) ** 2).mean(1, keepdim=True)).requires_grad_(True)
    gaussian_nocs_loss(mu, s, target, mask).backward()
    assert s.grad.abs().max() < 1e-5


def test_losses_are_normalised_per_sample_mask():
    mu, target, mask = _maps(2, b=1)
    s = torch.zeros(1, 1, 8, 8)
    # Tiling the same object twice (4× the pixels) leaves every loss unchanged.
    tile = lambda x: x.repeat(1, 1, 2, 2)
    for fn in (lambda m, t, k: laplace_nocs_loss(m, s if m.shape[-1] == 8 else tile(s), t, k),
               lambda m, t, k: gaussian_nocs_loss(m, s if m.shape[-1] == 8 else tile(s), t, k), plain_nocs_loss):
        assert float(fn(mu, target, mask)) == pytest.approx(float(fn(tile(mu), tile(target), tile(mask))), rel=1e-4)
    # Pixels outside the mask do not matter.
    mu2 = torch.where(mask.bool(), mu, torch.full_like(mu, 9.0))
    assert float(plain_nocs_loss(mu2, target, mask)) == pytest.approx(float(plain_nocs_loss(mu, target, mask)))


def test_plain_loss_is_huber_like():
    mu = torch.zeros(1, 3, 1, 1)
    t = torch.tensor([0.01, 0.1, 0.0]).reshape(1, 3, 1, 1)
    expected = 0.01 ** 2 / 0.06 + (0.1 - 0.015)
    assert float(plain_nocs_loss(mu, t, torch.ones(1, 1, 1, 1))) == pytest.approx(expected / (1 + 1e-5), rel=1e-5)
