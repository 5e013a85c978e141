"""Symmetry handling (lapose.losses.symmetry): y-rotations, closest symmetric rotation, flags."""
import numpy as np
import torch

from lapose.geometry import closest_y_symmetric_rotation, geodesic_angle_deg, rot_x, rot_y, rot_z
from lapose.losses import closest_symmetric_rotation, rotate_nocs, symmetry_flags, y_rotations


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
