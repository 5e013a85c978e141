"""NOCS normalisation, pose round trip and coord-PNG encoding (lapose.geometry.nocs)."""
import numpy as np

from lapose import geometry as g

from .geometry_testkit import random_rotations


def test_nocs_normalisation_and_pose_round_trip():
    rng = np.random.default_rng(5)
    pts = rng.uniform([-0.03, 0, -0.05], [0.05, 0.2, 0.04], size=(500, 3))
    nocs, centre, diag = g.normalise_points(pts)
    c, ext = g.tight_box(nocs)
    assert np.allclose(c, 0) and abs(np.linalg.norm(ext) - 1) < 1e-12
    assert np.allclose(nocs * diag + centre, pts)
    R, t, d = random_rotations(1)[0], np.array([0.1, -0.05, 0.9]), 0.23
    cam = g.nocs_to_camera(nocs, R, t, d)
    assert np.allclose(g.camera_to_nocs(cam, R, t, d), nocs)


def test_coord_png_encoding_matches_nocs_loader_rule():
    nocs = np.random.default_rng(6).uniform(-0.5, 0.5, size=(8, 8, 3))
    rgb = g.encode_coord_png(nocs)
    assert rgb.dtype == np.uint8
    assert np.abs(g.decode_coord_png(rgb) - nocs).max() <= 0.5 / 255 + 1e-12
    # Blue channel stores the flipped z: z = +0.5 -> 0.
    assert g.encode_coord_png(np.array([[[0.0, 0.0, 0.5]]]))[0, 0, 2] == 0
    mask = np.zeros((8, 8), bool); mask[2:4, 2:4] = True
    assert (g.encode_coord_png(nocs, mask)[~mask] == 0).all()
