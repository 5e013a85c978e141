"""Pose representation round trips and agreement with the numpy conventions (lapose.geometry)."""
import numpy as np
import pytest
import torch

from lapose.data.crop import inference_crop
from lapose.geometry import project, rotation as nprot
from lapose.model import decoding as dec

N = 200


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _random_scene(seed, n=N):
    """Random poses in front of random cameras, with the test crop of each projected object."""
    rng = np.random.default_rng(seed)
    R = _random_rotations(rng, n)
    width, height = 640, 480
    fx = rng.uniform(400, 900, n)
    fy = fx * rng.uniform(0.95, 1.05, n)
    cx, cy = rng.uniform(280, 360, n), rng.uniform(200, 280, n)
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1
    d = rng.uniform(0.08, 0.6, n)
    z = rng.uniform(0.4, 3.0, n)
    u, v = rng.uniform(60, 580, n), rng.uniform(60, 420, n)
    t = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    centers, sizes, whs = [], [], []
    for i in range(n):
        half = 0.4 * fx[i] * d[i] / z[i] * rng.uniform(0.6, 1.4, 2)
        box = [v[i] - half[1], u[i] - half[0], v[i] + half[1] + 1, u[i] + half[0] + 1]
        crop = inference_crop(np.round(box), width, height)
        centers.append(crop.center), sizes.append(crop.size), whs.append(crop.box_wh)
    f64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)
    return dict(R=f64(R), t=f64(t), d=f64(d), K=f64(K), crop_center=f64(centers), crop_size=f64(sizes),
                box_wh=f64(whs))


@pytest.mark.parametrize("out_res", [64, 32, 16])
def test_pose_to_targets_to_pose_round_trip(out_res):
    s = _random_scene(0)
    t_norm = s["t"] / s["d"][:, None]
    geo = (s["crop_center"], s["crop_size"], s["box_wh"], s["K"])
    rot6d, delta = dec.encode_pose(s["R"], t_norm, *geo, out_res)
    R_back, t_back = dec.decode_pose(rot6d, delta, *geo, out_res)
    np.testing.assert_allclose(R_back.numpy(), s["R"].numpy(), atol=1e-5)
    np.testing.assert_allclose(t_back.numpy(), t_norm.numpy(), atol=1e-5)
    # and metric: t = d·t_norm
    t_m, _ = dec.to_metric(t_back, torch.ones_like(t_back) / 3 ** 0.5, s["d"])
    np.testing.assert_allclose(t_m.numpy(), s["t"].numpy(), atol=1e-5)


def test_targets_follow_the_reference_equations():
    """δx,δy place the projected centre relative to the crop centre in box units; δz = (t_z/d)·S/r."""
    s = _random_scene(1, 50)
    t_norm = s["t"] / s["d"][:, None]
    delta = dec.encode_translation(t_norm, s["crop_center"], s["crop_size"], s["box_wh"], s["K"], 64).numpy()
    o = np.stack([project(s["t"][i].numpy(), s["K"][i].numpy()) for i in range(50)])
    np.testing.assert_allclose(delta[:, :2] * s["box_wh"].numpy() + s["crop_center"].numpy(), o, atol=1e-6)
    np.testing.assert_allclose(delta[:, 2], t_norm[:, 2].numpy() * s["crop_size"].numpy() / 64, rtol=1e-9)


def test_rot6d_matches_numpy_and_round_trips():
    rng = np.random.default_rng(2)
    six = rng.normal(size=(N, 6))
    R_t = dec.rot6d_to_matrix(torch.as_tensor(six)).numpy()
    np.testing.assert_allclose(R_t, nprot.rot6d_to_matrix(six), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R_t), 1.0, atol=1e-10)
    R = _random_rotations(rng, N)
    back = dec.rot6d_to_matrix(dec.matrix_to_rot6d(torch.as_tensor(R))).numpy()
    np.testing.assert_allclose(back, R, atol=1e-10)
    np.testing.assert_allclose(dec.matrix_to_rot6d(torch.as_tensor(R)).numpy(), nprot.matrix_to_rot6d(R))


def test_allo_ego_torch_matches_numpy_and_inverts():
    rng = np.random.default_rng(3)
    R = _random_rotations(rng, N)
    t = np.concatenate([rng.normal(size=(N - 2, 2)), rng.uniform(0.2, 3, (N - 2, 1))], 1)
    t = np.concatenate([t, [[0.0, 0.0, 1.5], [1e-9, 0.0, 2.0]]])  # on and next to the optical axis
    ego_t = dec.allocentric_to_egocentric(torch.as_tensor(R), torch.as_tensor(t)).numpy()
    np.testing.assert_allclose(ego_t, nprot.allocentric_to_egocentric(R, t), atol=1e-8)
    allo_t = dec.egocentric_to_allocentric(torch.as_tensor(R), torch.as_tensor(t)).numpy()
    np.testing.assert_allclose(allo_t, nprot.egocentric_to_allocentric(R, t), atol=1e-8)
    np.testing.assert_allclose(dec.allocentric_to_egocentric(torch.as_tensor(allo_t), torch.as_tensor(t)).numpy(),
                               R, atol=1e-10)
    # the allocentric rotation of an object on the optical axis equals its egocentric one
    np.testing.assert_allclose(allo_t[-2], R[-2], atol=1e-12)


def test_decoding_is_differentiable_and_float32_safe():
    s = _random_scene(4, 8)
    geo = [x.float() for x in (s["crop_center"], s["crop_size"], s["box_wh"], s["K"])]
    rot6d = torch.randn(8, 6, requires_grad=True)
    delta = torch.tensor([[0.1, -0.2, 12.0]] * 8, requires_grad=True)
    R, t = dec.decode_pose(rot6d, delta, *geo, 64)
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(rot6d.grad).all() and torch.isfinite(delta.grad).all()
    assert rot6d.grad.abs().sum() > 0 and delta.grad.abs().sum() > 0


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"K: expected shape \(B, 3, 3\)"):
        dec.decode_translation(torch.zeros(2, 3), torch.zeros(2, 2), torch.ones(2), torch.ones(2, 2),
                               torch.zeros(2, 4), 64)
    with pytest.raises(ValueError, match="batch size"):
        dec.decode_translation(torch.zeros(2, 3), torch.zeros(3, 2), torch.ones(2), torch.ones(2, 2),
                               torch.eye(3).expand(2, 3, 3), 64)
