"""Pose losses (lapose.losses.pose)."""
import numpy as np
import pytest
import torch

from lapose.geometry import rot_z
from lapose.losses import point_matching_loss


def test_point_matching_loss_zero_only_for_equal_rotations():
    pts = torch.rand(2, 50, 3) - 0.5
    R = torch.as_tensor(rot_z(np.array([10.0, 50.0])), dtype=torch.float32)
    assert float(point_matching_loss(R, R, pts)) == 0.0
    assert float(point_matching_loss(R, R.flip(0), pts)) > 0.01
    with pytest.raises(ValueError, match=r"points must be \(B, N, 3\)"):
        point_matching_loss(R, R, pts[0])
