"""Sequence fusion (lapose.fusion) on synthetic views with known noise."""
import numpy as np
import pytest

from lapose.fusion import (FusionConfig, TrackViews, fuse_scene, fuse_track, robust_rotation_mean,
                           symmetric_rotation_mean, world_alignment)
from lapose.geometry import axis_angle_to_matrix, geodesic_angle_deg, invert_rigid, look_at_cv, rot_x, rot_y, rot_z
from lapose.geometry.rotation import y_axis_angle_deg

X_TRUE = np.array([0.1, 0.2, 0.05])
D_TRUE = 0.2
R_TRUE = rot_z(25) @ rot_x(90) @ rot_y(40)   # object y axis along world z: standing on a z-up table


def _cameras(n, radius=1.0, sweep_deg=80.0):
    out = []
    for a in np.radians(np.linspace(-sweep_deg / 2, sweep_deg / 2, n)):
        eye = X_TRUE + np.array([radius * np.cos(a), radius * np.sin(a), 0.5 * radius])
        out.append(look_at_cv(eye, X_TRUE, np.array([0.0, 0.0, 1.0])))
    return np.stack(out)


def _views(n=30, rot_noise_deg=8.0, depth_noise=0.1, lateral_noise=0.005, seed=0, category="mug",
           moving_step=0.0, outliers=0, spin=False):
    """Per-frame estimates of one object from n cameras, with known noise (t_norm units, degrees)."""
    rng = np.random.default_rng(seed)
    T_wc = _cameras(n)
    R, t_norm = [], []
    for k, T in enumerate(T_wc):
        T_cw = invert_rigid(T)
        X = X_TRUE + np.array([moving_step * k * D_TRUE, 0.0, 0.0])
        R_obj = R_TRUE @ rot_y(rng.uniform(0, 360)) if spin else R_TRUE
        R_cam = T_cw[:3, :3] @ R_obj @ axis_angle_to_matrix(rng.normal(0, np.radians(rot_noise_deg) / np.sqrt(3), 3))
        t = (T_cw[:3, :3] @ X + T_cw[:3, 3]) / D_TRUE
        t = t * (1 + rng.normal(0, depth_noise)) + rng.normal(0, lateral_noise, 3) * np.linalg.norm(t)
        if k < outliers:   # gross errors: upside-down box, depth off by half
            R_cam, t = R_cam @ rot_x(180), t * 1.5
        R.append(R_cam)
        t_norm.append(t)
    return TrackViews(1, category, np.arange(n), T_wc, np.stack(R), np.stack(t_norm),
                      np.tile([0.6, 0.5, 0.62], (n, 1)), np.full(n, D_TRUE), np.ones(n))


def _single_view_errors(v):
    R_world = v.T_world_cam[:, :3, :3] @ v.R
    centres = v.T_world_cam[:, :3, 3] + D_TRUE * np.einsum("nij,nj->ni", v.T_world_cam[:, :3, :3], v.t_norm)
    return geodesic_angle_deg(R_world, R_TRUE), np.linalg.norm(centres - X_TRUE, axis=1) / D_TRUE


def test_fusion_beats_every_single_view():
    v = _views()
    fused = fuse_track(v)
    rot_single, centre_single = _single_view_errors(v)
    assert fused.static, fused.reason
    rot_err = float(geodesic_angle_deg(fused.R_world, R_TRUE))
    centre_err = float(np.linalg.norm(fused.X - X_TRUE) / D_TRUE)   # the SfM unit is metres here
    assert rot_err < rot_single.min(), (rot_err, rot_single.min())
    assert centre_err < centre_single.min(), (centre_err, centre_single.min())
    assert abs(fused.D / D_TRUE - 1) < 0.05


def test_fusion_is_robust_to_gross_outliers():
    v = _views(outliers=6)   # 20 % of the views upside down with depth 1.5x
    fused = fuse_track(v)
    rot_single, centre_single = _single_view_errors(v)
    assert fused.static, fused.reason
    assert geodesic_angle_deg(fused.R_world, R_TRUE) < rot_single[6:].min()
    assert np.linalg.norm(fused.X - X_TRUE) / D_TRUE < 0.25 * np.median(centre_single)
    assert abs(fused.D / D_TRUE - 1) < 0.1


def test_sigma_weights_favour_the_confident_views():
    v = _views(n=20, rot_noise_deg=1.0, seed=3)
    rng = np.random.default_rng(4)
    noisy = np.arange(20) % 2 == 1   # every other view: 25° noise and a 25× larger predicted σ²
    v.R[noisy] = v.R[noisy] @ axis_angle_to_matrix(rng.normal(0, np.radians(25), (noisy.sum(), 3)))
    flat = fuse_track(v)
    v.sigma2 = np.where(noisy, 25.0, 1.0)
    weighted = fuse_track(v)
    assert geodesic_angle_deg(weighted.R_world, R_TRUE) < 0.7 * geodesic_angle_deg(flat.R_world, R_TRUE)


def test_symmetric_averaging_ignores_the_spin_about_y():
    v = _views(category="bottle", spin=True, rot_noise_deg=4.0, seed=1)
    fused = fuse_track(v)
    assert y_axis_angle_deg(fused.R_world, R_TRUE) < 1.5
    assert fused.static and np.median(fused.rotation_residual_deg) < 6.0   # residuals are y-axis angles
    # the spins of the views do not matter: re-spin every view, same axis
    v.R = v.R @ rot_y(np.random.default_rng(2).uniform(0, 360, len(v.R)))
    again = fuse_track(v)
    np.testing.assert_allclose(again.R_world[:, 1], fused.R_world[:, 1], atol=1e-9)
    # the full-rotation mean of the same views has no meaning (spins are random): it is far off
    plain, _ = robust_rotation_mean(v.T_world_cam[:, :3, :3] @ v.R)
    assert geodesic_angle_deg(plain, fused.R_world) > 10


def test_moving_object_is_left_per_frame():
    static = fuse_track(_views(seed=5))
    moving = fuse_track(_views(seed=5, moving_step=0.1))   # slides a tenth of its size per frame
    assert static.static
    assert not moving.static and moving.reason.startswith("moving")
    assert np.median(moving.centre_residual) > FusionConfig().moving_centre > np.median(static.centre_residual)


def test_too_few_views_stay_per_frame():
    fused = fuse_track(_views(n=2))
    assert not fused.static and "registered view" in fused.reason


def test_scene_is_metric_z_up_and_known_sizes_win():
    unit = 3.7   # the SfM's arbitrary unit: 1 unit = 1/3.7 m
    v = _views(seed=6)
    v.T_world_cam = v.T_world_cam.copy()
    v.T_world_cam[:, :3, 3] *= unit
    cameras = {int(f): T for f, T in zip(v.frames, v.T_world_cam)}
    scene = fuse_scene(cameras, [v], {1: (D_TRUE * 1.1, "scale_net")})
    assert scene.scale.source == "scale_net"
    assert scene.scale.metres_per_unit == pytest.approx(1.1 / unit, rel=0.05)
    obj = scene.objects[0]
    assert np.linalg.norm(obj.T_world_obj[:3, :3][:, 1] - [0, 0, 1]) < 0.05   # object up = world z
    assert obj.d == pytest.approx(D_TRUE * 1.1, rel=1e-9)
    # the bottom of the box lies on z = 0
    assert obj.T_world_obj[2, 3] - 0.5 * obj.size[1] == pytest.approx(0.0, abs=1e-9)
    known = fuse_scene(cameras, [v], {1: (0.5, "object_size")})
    assert known.scale.source == "object_size" and known.objects[0].d == pytest.approx(0.5)
    # camera distances scale with the metric size
    c0, c1 = known.cameras[0][:3, 3], known.cameras[29][:3, 3]
    c0s, c1s = scene.cameras[0][:3, 3], scene.cameras[29][:3, 3]
    assert np.linalg.norm(c0 - c1) / np.linalg.norm(c0s - c1s) == pytest.approx(0.5 / (D_TRUE * 1.1), rel=1e-6)


def test_without_a_metric_size_nothing_is_fused():
    v = _views(seed=7)
    scene = fuse_scene({int(f): T for f, T in zip(v.frames, v.T_world_cam)}, [v], {})
    assert scene.scale is None and scene.objects == [] and not scene.tracks[0].static
    assert "no metric scale" in scene.message


def test_world_alignment_without_objects_uses_the_cameras_up():
    T = _cameras(10)
    S = world_alignment(T, [], 1.0)
    # cameras are upright in the input: their up (−y) maps to +z, roughly
    up = (S[:3, :3] @ -T[:, :3, 1].T).T
    assert np.all(up[:, 2] > 0.8)


def _table_points(n=1500, seed=8, tilt_deg=0.0):
    """Points of a z = 0 table (tilted about x by ``tilt_deg``) plus 30 % clutter above it."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.normal(0, 0.0005, n)]
    clutter = np.c_[rng.uniform(-0.3, 0.3, n // 3), rng.uniform(-0.3, 0.3, n // 3), rng.uniform(0.01, 0.3, n // 3)]
    return np.r_[table, clutter] @ rot_x(tilt_deg).T


def test_support_plane_is_found_among_clutter():
    from lapose.fusion import support_plane

    plane = support_plane(_table_points(tilt_deg=12.0), np.array([0.0, 0.0, 1.0]))
    normal = rot_x(12.0) @ [0, 0, 1]
    assert np.degrees(np.arccos(plane.normal @ normal)) < 0.5 and abs(plane.offset) < 2e-3
    assert 0.7 < plane.share < 0.8
    # a plane far from the hint is not taken as the support
    assert support_plane(_table_points(tilt_deg=60.0), np.array([0.0, 0.0, 1.0])) is None


def test_objects_stand_on_the_table_and_take_their_size_from_it():
    v = _views(seed=9, rot_noise_deg=8.0, depth_noise=0.15)
    v.t_norm = v.t_norm * 1.15   # the model's depths biased by 15 %: the contact does not care
    cameras = {int(f): T for f, T in zip(v.frames, v.T_world_cam)}
    # the object (y up, half height 0.5·D·s_y) rests on a table through z = X_z − 0.5·D·s_y
    floor = X_TRUE[2] - 0.5 * D_TRUE * 0.5
    points = _table_points() + [0, 0, floor]
    plain = fuse_scene(cameras, [v], {1: (D_TRUE, "scale_net")}, FusionConfig(upright_deg=0, size_from_contact=False))
    scene = fuse_scene(cameras, [v], {1: (D_TRUE, "scale_net")}, FusionConfig(size_from_contact=True), points=points)
    track = scene.tracks[0]
    assert scene.plane is not None and track.upright
    assert abs(track.D / D_TRUE - 1) < 0.08 and abs(plain.tracks[0].D / D_TRUE - 1) > 0.1
    tilt = np.degrees(np.arccos(np.clip(track.R_world[:, 1] @ [0, 0, 1], -1, 1)))
    assert tilt < 0.5 < y_axis_angle_deg(plain.tracks[0].R_world, R_TRUE)
    assert scene.objects[0].T_world_obj[2, 3] - 0.5 * scene.objects[0].size[1] == pytest.approx(0.0, abs=1e-3)
