"""Shared helpers for the geometry tests."""
import numpy as np

from lapose import geometry as g


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return g.axis_angle_to_matrix(rng.normal(size=(n, 3)))
