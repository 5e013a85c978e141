"""Loss values, their optima, mask normalisation and symmetry handling."""
import math

import numpy as np
import pytest
import torch

from lapose.geometry import closest_y_symmetric_rotation, geodesic_angle_deg, rot_x, rot_y, rot_z
from lapose.losses import (closest_symmetric_rotation, gaussian_nocs_loss, laplace_nocs_loss, plain_nocs_loss,
                           point_matching_loss, rotate_nocs, symmetry_flags, y_rotations)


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


def test_y_rotations_match_geometry():
    np.testing.assert_allclose(y_rotations(360, torch.float64).numpy(), rot_y(np.arange(360.0)), atol=1e-12)


def test_closest_symmetric_rotation_and_rotated_nocs():
    rng = np.random.default_rng(0)
    R_gt = torch.as_tensor(rot_z(rng.uniform(-90, 90, 4)) @ rot_x(rng.uniform(-90, 90, 4)))
    R_pred = R_gt @ torch.as_tensor(rot_y(np.array([37.0, -120.0, 0.0, 200.0]))) @ torch.as_tensor(rot_x(
        np.array([3.0, 1.0, 0.0, 2.0])))
    sym = torch.tensor([True, True, False, False])
    R_t, R_k = closest_symmetric_rotation(R_gt, R_pred, sym)
    for i in range(2):  # agrees with the numpy convention
        np.testing.assert_allclose(R_t[i].numpy(), closest_y_symmetric_rotation(R_gt[i].numpy(), R_pred[i].numpy()),
                                   atol=1e-12)
    assert geodesic_angle_deg(R_t[0].numpy(), R_pred[0].numpy()) < 3.6
    np.testing.assert_allclose(R_k[0].numpy(), rot_y(37.0), atol=1e-12)
    np.testing.assert_allclose(R_t[2:].numpy(), R_gt[2:].numpy())  # asymmetric: unchanged
    # The rotated NOCS target describes the same camera points: R*·x' = R_gt·x.
    nocs = torch.rand(4, 3, 5, 5, dtype=torch.float64) - 0.5
    x_new = rotate_nocs(nocs, R_k)
    cam_old = torch.einsum("bij,bjhw->bihw", R_gt, nocs)
    cam_new = torch.einsum("bij,bjhw->bihw", R_t, x_new)
    np.testing.assert_allclose(cam_new.numpy(), cam_old.numpy(), atol=1e-12)


def test_symmetry_flags_follow_categories():
    cat = torch.tensor([0, 1, 2, 3, 4, 5, 5])  # bottle bowl camera can laptop mug mug
    handle = torch.tensor([True, True, True, True, True, True, False])
    assert symmetry_flags(cat, handle).tolist() == [True, True, False, True, False, False, True]
    assert symmetry_flags(cat).tolist()[-1] is False


def test_point_matching_loss_zero_only_for_equal_rotations():
    pts = torch.rand(2, 50, 3) - 0.5
    R = torch.as_tensor(rot_z(np.array([10.0, 50.0])), dtype=torch.float32)
    assert float(point_matching_loss(R, R, pts)) == 0.0
    assert float(point_matching_loss(R, R.flip(0), pts)) > 0.01
    with pytest.raises(ValueError, match=r"points must be \(B, N, 3\)"):
        point_matching_loss(R, R, pts[0])


def test_total_loss_uses_symmetry_for_rotation_and_nocs():
    """A y-rotated prediction of a symmetric object costs nothing; of an asymmetric one it does."""
    from lapose.losses import LossWeights, PoseTargets, lapose_loss
    from lapose.model.config import PRESETS
    from lapose.model.decoding import encode_pose

    cfg = PRESETS["tiny"]
    r = cfg.out_res
    R_gt = torch.as_tensor(rot_x(20.0) @ rot_z(-30.0)).expand(2, 3, 3).double()
    R_pred = R_gt @ torch.as_tensor(rot_y(50.0))
    t = torch.tensor([[0.3, -0.2, 4.0]] * 2, dtype=torch.float64)
    geo = dict(crop_center=torch.tensor([[330.0, 250.0]] * 2, dtype=torch.float64),
               crop_size=torch.full((2,), 180.0, dtype=torch.float64),
               box_wh=torch.tensor([[90.0, 110.0]] * 2, dtype=torch.float64),
               K=torch.tensor([[590.0, 0, 320], [0, 590, 240], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3))
    rot6d, delta = encode_pose(R_pred, t, *geo.values(), r)
    nocs = torch.rand(2, 3, r, r, dtype=torch.float64) - 0.5
    mu = torch.einsum("ji,bjhw->bihw", torch.as_tensor(rot_y(50.0)), nocs)  # NOCS seen in the rotated frame
    size = torch.tensor([[0.3, 0.9, 0.3]] * 2, dtype=torch.float64)
    size = size / size.norm(dim=1, keepdim=True)
    outputs = {"rot6d": rot6d, "delta_t": delta, "size": size, "mu_conv": mu, "mu_dino": mu,
               "log_var_conv": torch.zeros(2, 1, r, r, dtype=torch.float64),
               "log_var_dino": torch.zeros(2, 1, r, r, dtype=torch.float64)}
    targets = PoseTargets(nocs=nocs, mask=torch.ones(2, 1, r, r, dtype=torch.float64), R=R_gt, t=t, size=size,
                          symmetric=torch.tensor([True, False]), points=None, **geo)
    for sym, expect_zero in ((torch.tensor([True, True]), True), (torch.tensor([False, False]), False)):
        targets.symmetric = sym
        terms = lapose_loss(outputs, targets, cfg, LossWeights())
        assert (float(terms["rotation"]) < 1e-6) == expect_zero
        assert (float(terms["point_matching"]) < 1e-6) == expect_zero
        assert (float(terms["coord_conv"]) < 1e-5) == expect_zero
        assert float(terms["translation"]) < 1e-9
