"""Camera intrinsics, projection and the Blender camera mapping (lapose.geometry.camera)."""
import numpy as np
import pytest

from lapose import geometry as g


@pytest.mark.parametrize("intr", [
    g.REAL275, g.CAMERA25,
    g.Intrinsics(600, 550, 300, 250, 640, 480),
    g.Intrinsics(550, 600, 170.3, 330.8, 360, 640),
    g.Intrinsics(400, 400, 127.5, 127.5, 256, 256),
])
def test_K_blender_round_trip(intr):
    params = g.blender_camera_from_K(intr)
    back = g.K_from_blender_camera(params)
    assert np.abs(back.K - intr.K).max() < 1e-9
    assert (back.width, back.height) == (intr.width, intr.height)


def test_blender_params_known_values():
    p = g.blender_camera_from_K(g.CAMERA25)
    assert p.sensor_fit == "HORIZONTAL" and abs(p.lens - 32.484375) < 1e-9
    assert abs(p.shift_x) < 1e-12 and abs(p.shift_y) < 1e-12
    p = g.blender_camera_from_K(g.Intrinsics(577.5, 577.5, 300, 250, 640, 480))
    assert abs(p.shift_x - 0.030469) < 1e-6 and abs(p.shift_y - 0.016406) < 1e-6


def test_intrinsics_io_and_errors():
    d = g.REAL275.to_dict()
    assert g.Intrinsics.from_dict(d) == g.REAL275
    with pytest.raises(ValueError, match="width"):
        g.Intrinsics.from_dict({"K": d["K"], "height": 480})
    with pytest.raises(ValueError, match="skew"):
        g.Intrinsics.from_K([[500, 1, 320], [0, 500, 240], [0, 0, 1]], 640, 480)
    with pytest.raises(ValueError):
        g.Intrinsics.from_fov(0, 640, 480)
    f = g.Intrinsics.from_fov(90, 640, 480)
    assert abs(f.fx - 320) < 1e-9


def test_project_backproject_round_trip():
    rng = np.random.default_rng(4)
    pts = rng.uniform([-1, -1, 0.5], [1, 1, 3], size=(100, 3))
    uv = g.project(pts, g.REAL275.K)
    assert np.allclose(g.backproject(uv, pts[:, 2], g.REAL275.K), pts)
    depth = np.full((4, 5), 2.0)
    cloud = g.depth_to_points(depth, g.REAL275.K)
    assert np.allclose(g.project(cloud.reshape(-1, 3), g.REAL275.K).reshape(4, 5, 2)[2, 3], [3, 2])
