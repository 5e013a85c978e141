"""The total LaPose objective (lapose.losses.total)."""
import torch

from lapose.geometry import rot_x, rot_y, rot_z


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
