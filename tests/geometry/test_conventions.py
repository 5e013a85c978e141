import numpy as np
import pytest

from lapose import categories as cats
from lapose import geometry as g


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return g.axis_angle_to_matrix(rng.normal(size=(n, 3)))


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


def test_boxes():
    corners = g.box_corners([1, 2, 3])
    assert corners.shape == (8, 3) and np.allclose(corners.max(0), [0.5, 1, 1.5])
    assert len(g.BOX_EDGES) == 12
    for i, j in g.BOX_EDGES:
        assert np.count_nonzero(corners[i] - corners[j]) == 1
    uv = g.project_box(np.eye(3), [0, 0, 2], [0.2, 0.2, 0.2], g.CAMERA25.K)
    assert np.allclose(uv.mean(0), [319.5, 239.5], atol=1e-6)
    mask = np.zeros((10, 10), bool); mask[2:5, 3:7] = True
    assert g.mask_to_bbox(mask).tolist() == [2, 3, 5, 7]
    assert g.mask_to_bbox(np.zeros((3, 3))) is None


def test_closest_symmetric_rotation_and_angles():
    R_gt = random_rotations(1, seed=7)[0]
    R_pred = R_gt @ g.rot_y(123.0)
    best = g.closest_y_symmetric_rotation(R_gt, R_pred)
    assert g.geodesic_angle_deg(best, R_pred) < 0.51
    assert abs(g.geodesic_angle_deg(g.rot_x(15), np.eye(3)) - 15) < 1e-9
    assert g.y_axis_angle_deg(g.rot_y(90), np.eye(3)) < 1e-6


def test_categories():
    assert cats.category(1).name == "bottle" and cats.category("mug").class_id == 6
    assert cats.category("MUG").index == 5
    with pytest.raises(ValueError, match="bottle, bowl"):
        cats.category("chair")
    with pytest.raises(ValueError):
        cats.category(0)
    assert cats.is_symmetric("can") and not cats.is_symmetric("camera")
    assert cats.is_symmetric("mug", handle_visible=False) and not cats.is_symmetric("mug")
    assert abs(cats.mean_diagonal("bottle") - 0.2528) < 1e-3
    assert np.allclose(np.linalg.norm(cats.mean_size_table(normalised=True), axis=1), 1)
