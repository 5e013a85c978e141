"""Depth calibration: the fit, its validation, the checkpoint round trip and where inference applies it."""
import numpy as np
import pytest
import torch

from lapose.geometry import REAL275
from lapose.model.calibration import DepthCalibration, depth_factors, fit_depth_calibration
from lapose.model.checkpoint import load_checkpoint, load_into, save_checkpoint
from lapose.model.inference import Detection, PoseEstimator
from lapose.model.network import build_model


def _pairs(factor_of, n_per_cat=90, seed=0):
    """Crops whose predicted depth is off by ``factor_of(category, confidence)``."""
    rng = np.random.default_rng(seed)
    cats, conf, pred, gt = [], [], [], []
    for k in range(6):
        c = rng.uniform(0.1, 0.9, n_per_cat)
        t_gt = np.column_stack([rng.uniform(-0.5, 0.5, n_per_cat), rng.uniform(-0.5, 0.5, n_per_cat),
                                rng.uniform(2.0, 6.0, n_per_cat)])
        f = np.array([factor_of(k, ci) for ci in c])
        cats += [k] * n_per_cat
        conf.append(c)
        gt.append(t_gt)
        pred.append(t_gt / f[:, None] * rng.normal(1.0, 0.01, n_per_cat)[:, None])
    return np.asarray(cats), np.concatenate(conf), np.concatenate(pred), np.concatenate(gt)


def test_fit_recovers_a_per_category_and_per_confidence_depth_bias():
    def truth(k, c):
        return (0.9 if c < 0.5 else 0.95) if k == 0 else 1.0 + 0.02 * k
    cats, conf, pred, gt = _pairs(truth)
    cal = fit_depth_calibration(cats, conf, pred, gt, source="synthetic", bins=2)
    assert cal.bins == 2 and cal.instances == (90,) * 6 and cal.source == "synthetic"
    assert cal.edges[0][0] == pytest.approx(0.5, abs=0.1)
    np.testing.assert_allclose(cal.factors[0], (0.9, 0.95), atol=0.01)
    for k in range(1, 6):
        np.testing.assert_allclose(cal.factors[k], (1.0 + 0.02 * k,) * 2, atol=0.01)
    # The same binning at inference: each crop gets its own bin's factor back.
    scale, edges = cal.tensors()
    got = depth_factors(scale, edges, torch.as_tensor(cats), torch.as_tensor(conf, dtype=torch.float32))
    want = np.array([truth(k, c) for k, c in zip(cats, conf)])
    assert np.mean(np.abs(got.numpy() - want) < 0.015) > 0.95


def test_fit_is_robust_to_gross_misses_and_skips_unusable_pairs():
    cats, conf, pred, gt = _pairs(lambda k, c: 0.9)
    pred[:5, 2] *= 10.0           # a few wild depths of the bottle
    pred[5:8, 2] = -1.0           # behind the camera: not usable
    cal = fit_depth_calibration(cats, conf, pred, gt, bins=1)
    assert cal.factors[0][0] == pytest.approx(0.9, abs=0.02)
    assert cal.instances[0] == 87


def test_a_category_with_too_few_crops_keeps_factor_one():
    cats, conf, pred, gt = _pairs(lambda k, c: 0.9, n_per_cat=20)
    cal = fit_depth_calibration(cats, conf, pred, gt, bins=3, min_instances=7)
    assert cal.factors == ((1.0,) * 3,) * 6 and cal.instances == (0,) * 6
    for kwargs, message in (({"min_instances": 0}, "min_instances"), ({"bins": 0}, "bins")):
        with pytest.raises(ValueError, match=message):
            fit_depth_calibration(cats, conf, pred, gt, **kwargs)
    with pytest.raises(ValueError, match="one of each per crop"):
        fit_depth_calibration(cats[:-1], conf, pred, gt)
    with pytest.raises(ValueError, match="category indices"):
        fit_depth_calibration(cats + 1, conf, pred, gt)


def test_calibration_values_are_validated():
    one = ((1.0,),) * 6
    none = ((),) * 6
    with pytest.raises(ValueError, match="for 6 categories"):
        DepthCalibration(one[:5], none[:5], (1,) * 5)
    with pytest.raises(ValueError, match="factors of mug are \\[nan\\]"):
        DepthCalibration(one[:5] + ((float("nan"),),), none, (1,) * 6)
    with pytest.raises(ValueError, match="factors of bottle are \\[0.0\\], expected positive"):
        DepthCalibration(((0.0,),) + one[1:], none, (1,) * 6)
    with pytest.raises(ValueError, match="same number B"):
        DepthCalibration(((1.0, 1.0),) + one[1:], none, (1,) * 6)
    with pytest.raises(ValueError, match="confidence edges of bottle"):
        DepthCalibration(((1.0,) * 3,) * 6, ((0.6, 0.2),) + ((0.2, 0.6),) * 5, (1,) * 6)
    with pytest.raises(ValueError, match="instance counts"):
        DepthCalibration(one, none, (-1,) + (1,) * 5)
    cal = DepthCalibration(((0.9, 0.95),) + ((1.0, 1.0),) * 5, ((0.4,),) * 6, (60,) + (0,) * 5, "x")
    assert DepthCalibration.from_dict(cal.to_dict()) == cal
    with pytest.raises(ValueError, match="expected {'factors'"):
        DepthCalibration.from_dict({"factor": [1.0] * 6})


def _det(class_id, y1, x1, y2, x2):
    mask = np.zeros((480, 640), bool)
    mask[y1:y2, x1:x2] = True
    return Detection(class_id, np.array([y1, x1, y2, x2]), mask, 0.9)


@pytest.mark.filterwarnings("ignore:no scale net")
def test_checkpoint_round_trip_and_inference_moves_objects_along_their_rays(tmp_path):
    model = build_model("tiny", announce=False)
    # Two bins split at confidence 0.5 with distinct factors, so the test also checks the binning.
    factors = ((0.8, 0.7),) + ((1.0, 1.0),) * 4 + ((1.25, 1.5),)
    cal = DepthCalibration(factors, ((0.5,),) * 6, (90, 0, 0, 0, 0, 90), "unit test")
    save_checkpoint(tmp_path / "plain.pt", model)
    save_checkpoint(tmp_path / "cal.pt", model, depth_calibration=cal)
    loaded = load_checkpoint(tmp_path / "cal.pt")
    assert loaded.depth_calibration == cal
    assert torch.allclose(loaded.model.depth_scale, torch.tensor(factors))
    assert load_checkpoint(tmp_path / "plain.pt").depth_calibration is None

    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    dets = [_det(1, 100, 150, 300, 260), _det(2, 50, 300, 200, 500), _det(6, 250, 400, 420, 600)]
    plain = PoseEstimator.from_checkpoint(tmp_path / "plain.pt").predict([(rgb, REAL275, dets)])[0]
    calibrated = PoseEstimator.from_checkpoint(tmp_path / "cal.pt").predict([(rgb, REAL275, dets)])[0]
    for det, a, b in zip(dets, plain, calibrated):
        factor = factors[det.class_id - 1][int(a.confidence >= 0.5)]
        np.testing.assert_allclose(b.t_norm, a.t_norm * factor, rtol=1e-5)
        np.testing.assert_allclose(b.R, a.R, atol=1e-6)        # the ray, hence the rotation, is unchanged
        np.testing.assert_allclose(b.s_norm, a.s_norm, atol=1e-6)
        assert b.confidence == pytest.approx(a.confidence)

    # Training from a calibrated checkpoint starts uncalibrated (the factors belong to those weights).
    fresh = build_model("tiny", announce=False)
    load_into(fresh, tmp_path / "cal.pt")
    assert torch.equal(fresh.depth_scale, torch.ones(6, 1)) and fresh.depth_edges.shape == (6, 0)
