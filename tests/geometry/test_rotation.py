"""Rotation conventions (lapose.geometry.rotation): 6D, axis rotations, allocentric/egocentric, symmetry."""
import numpy as np

from lapose import geometry as g

from .geometry_testkit import random_rotations


def test_rot6d_round_trip():
    R = random_rotations(50)
    assert np.abs(g.rot6d_to_matrix(g.matrix_to_rot6d(R)) - R).max() < 1e-12
    assert np.allclose(np.linalg.det(g.rot6d_to_matrix(np.random.default_rng(1).normal(size=(20, 6)))), 1.0)


def test_axis_rotations_match_right_hand_rule():
    assert np.allclose(g.rot_z(90) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(g.rot_x(90) @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(g.rot_y(90) @ [0, 0, 1], [1, 0, 0])


def test_allocentric_egocentric_round_trip_and_on_axis_identity():
    rng = np.random.default_rng(2)
    R = random_rotations(30)
    t = rng.uniform([-0.5, -0.5, 0.3], [0.5, 0.5, 2.0], size=(30, 3))
    ego = g.allocentric_to_egocentric(R, t)
    assert np.abs(g.egocentric_to_allocentric(ego, t) - R).max() < 1e-5
    # On the optical axis the two coincide; scaling t does not change the result.
    assert np.allclose(g.allocentric_to_egocentric(R[0], [0, 0, 1.0]), R[0])
    assert np.allclose(g.allocentric_to_egocentric(R, 3.0 * t), ego)
    # Moving an object sideways without rotating it changes its allocentric rotation.
    assert not np.allclose(g.egocentric_to_allocentric(np.eye(3), [0.5, 0, 1.0]), np.eye(3))


def test_closest_symmetric_rotation_and_angles():
    R_gt = random_rotations(1, seed=7)[0]
    R_pred = R_gt @ g.rot_y(123.0)
    best = g.closest_y_symmetric_rotation(R_gt, R_pred)
    assert g.geodesic_angle_deg(best, R_pred) < 0.51
    assert abs(g.geodesic_angle_deg(g.rot_x(15), np.eye(3)) - 15) < 1e-9
    assert g.y_axis_angle_deg(g.rot_y(90), np.eye(3)) < 1e-6
