"""The inference API the pipeline codes against: shapes, types, nesting, errors."""
import numpy as np
import pytest

from lapose.geometry import REAL275, Intrinsics
from lapose.model.inference import Detection, PoseEstimator, PoseResult, write_random_checkpoint


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", "tiny")


def _frame(h=480, w=640, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _det(class_id, y1, x1, y2, x2, h=480, w=640):
    mask = np.zeros((h, w), bool)
    mask[y1:y2, x1:x2] = True
    return Detection(class_id, np.array([y1, x1, y2, x2]), mask, 0.9)


def test_predict_nesting_types_and_metric_consistency(tiny_ckpt):
    est = PoseEstimator.from_checkpoint(tiny_ckpt, batch_size=2)
    assert len(est.model_id) == 12 and est.version
    frames = [(_frame(), REAL275, [_det(1, 100, 150, 200, 300), _det(6, 0, 0, 50, 60), _det(3, 300, 500, 480, 640)]),
              (_frame(seed=1), REAL275, []),
              (_frame(seed=2), REAL275, [_det(5, 10, 10, 400, 630)])]
    out = est.predict(frames)
    assert [len(o) for o in out] == [3, 0, 1]
    for res in out[0] + out[2]:
        assert isinstance(res, PoseResult)
        assert res.R.shape == (3, 3) and res.t.shape == (3,) and res.size.shape == (3,)
        np.testing.assert_allclose(res.R @ res.R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(res.R) > 0.999
        np.testing.assert_allclose(np.linalg.norm(res.s_norm), 1.0, atol=1e-5)
        np.testing.assert_allclose(res.t, res.t_norm * res.d, rtol=1e-6)
        np.testing.assert_allclose(res.size, res.s_norm * res.d, rtol=1e-6)
        assert res.d > 0 and set(res.uncertainty) == {"conv", "dino"}
        assert all(v > 0 for v in res.uncertainty.values())
    # Batching must not change results: one instance alone gives the same pose.
    alone = est.predict([frames[2]])[0][0]
    np.testing.assert_allclose(alone.R, out[2][0].R, atol=1e-5)
    np.testing.assert_allclose(alone.t, out[2][0].t, atol=1e-5)


def test_other_frame_size_and_missing_scale_net_warns(tmp_path):
    path = write_random_checkpoint(tmp_path / "noscale.pt", "tiny", with_scale_net=False)
    with pytest.warns(UserWarning, match="no scale net"):
        est = PoseEstimator.from_checkpoint(path)
    intr = Intrinsics.from_fov(60.0, 320, 240)
    res = est.predict([(_frame(240, 320), intr, [_det(2, 20, 30, 120, 200, 240, 320)])])[0][0]
    from lapose.categories import mean_diagonal
    assert res.d == pytest.approx(mean_diagonal("bowl"), rel=1e-6)


def test_bad_inputs_raise_value_error(tiny_ckpt):
    est = PoseEstimator.from_checkpoint(tiny_ckpt)
    with pytest.raises(ValueError, match="class id"):
        est.predict([(_frame(), REAL275, [_det(7, 10, 10, 50, 50)])])
    with pytest.raises(ValueError, match="uint8"):
        est.predict([(_frame().astype(np.float32), REAL275, [])])
    with pytest.raises(ValueError, match="intrinsics are for 640x480"):
        est.predict([(_frame(240, 320), REAL275, [])])
    with pytest.raises(ValueError, match="empty"):
        est.predict([(_frame(), REAL275, [Detection(1, np.array([10, 10, 10, 50]), np.zeros((480, 640), bool), 1.0)])])
    with pytest.raises(ValueError, match="mask must have"):
        est.predict([(_frame(), REAL275, [Detection(1, np.array([10, 10, 40, 50]), np.zeros((48, 64), bool), 1.0)])])


def test_cuda_device_without_gpu_is_a_clear_error(tiny_ckpt):
    import torch
    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    with pytest.raises(ValueError, match="no CUDA GPU"):
        PoseEstimator.from_checkpoint(tiny_ckpt, device="cuda")


def test_non_positive_scale_net_output_is_clamped(tiny_ckpt):
    import torch

    from lapose.model.scale_net import MIN_DIAGONAL_M

    est = PoseEstimator.from_checkpoint(tiny_ckpt)

    class NegativeScale(torch.nn.Module):  # stands in for a confused scale net
        cfg = est.scale_net.cfg

        def forward(self, crop, full, cat, wh):
            return -0.5 * torch.ones(crop.shape[0])

    est.scale_net = NegativeScale()
    res = est.predict([(_frame(), REAL275, [_det(1, 100, 150, 200, 300)])])[0][0]
    assert res.d == pytest.approx(MIN_DIAGONAL_M)
    np.testing.assert_allclose(res.t, res.t_norm * MIN_DIAGONAL_M, rtol=1e-6)
    assert res.t_norm[2] * res.t[2] > 0  # the object stays in front of the camera
