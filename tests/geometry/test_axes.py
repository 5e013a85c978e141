"""OpenCV/OpenGL/Blender axis conventions (lapose.geometry.axes)."""
import numpy as np
import pytest

from lapose import geometry as g

from .geometry_testkit import random_rotations


def test_cv_gl_axes_round_trip():
    pts = np.random.default_rng(3).normal(size=(10, 3))
    assert np.allclose(g.points_gl_to_cv(g.points_cv_to_gl(pts)), pts)
    T = g.make_transform(random_rotations(1)[0], [0.1, 0.2, 0.9])
    assert np.allclose(g.pose_gl_to_cv(g.pose_cv_to_gl(T)), T)
    # A point in front of an OpenCV camera has negative z in Blender's camera frame.
    assert g.points_cv_to_gl([0, 0, 2.0])[2] == -2.0


def test_look_at_and_blender_matrix_world():
    T = g.look_at_cv([0, -1, 0.5], [0, 0, 0])
    forward = T[:3, 2]
    assert np.allclose(forward, np.array([0, 1, -0.5]) / np.linalg.norm([0, 1, -0.5]))
    assert T[:3, 1] @ [0, 0, 1] < 0  # image down points away from world up
    M = g.blender_camera_matrix_world(T)
    assert np.allclose(M[:3, 2], -forward)  # Blender camera looks down its -z
    assert np.allclose(g.cv_camera_from_blender_matrix_world(M), T)
    assert np.allclose(g.invert_rigid(T) @ T, np.eye(4))
    with pytest.raises(ValueError):
        g.look_at_cv([0, 0, 1], [0, 0, 0])
