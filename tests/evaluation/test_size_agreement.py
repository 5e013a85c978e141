"""size_agreement: a collapsed size head shows as no spread and no correlation."""
import numpy as np
import pytest

from lapose.evaluation.size_agreement import size_agreement


def _record(gt_scales, pred_scales, class_id=6):
    n = len(gt_scales)
    return {"gt_class_ids": np.full(n, class_id), "pred_class_ids": np.full(n, class_id),
            "gt_scales": np.asarray(gt_scales, float), "pred_scales": np.asarray(pred_scales, float)}


def test_a_following_head_correlates_and_a_collapsed_one_does_not():
    rng = np.random.default_rng(0)
    true = np.abs(rng.normal([0.1, 0.12, 0.1], 0.02, size=(40, 3)))
    follow = size_agreement([_record(true, true * 3.0)])["mug"]      # same shape, other scale: size/d equal
    assert follow["n"] == 40 and np.allclose(follow["corr"], 1.0) and np.allclose(follow["mean_abs_error"], 0)
    mean = np.repeat(true.mean(0, keepdims=True), 40, axis=0) + rng.normal(0, 1e-5, size=(40, 3))
    collapsed = size_agreement([_record(true, mean)])["mug"]
    assert max(collapsed["pred_std"]) < 0.01 * min(collapsed["true_std"]) + 1e-4
    assert max(abs(c) for c in collapsed["corr"]) < 0.5


def test_detection_results_are_refused():
    rec = _record([[1, 1, 1]], [[1, 1, 1]])
    rec["pred_class_ids"] = np.array([2])
    with pytest.raises(ValueError, match="do not pair"):
        size_agreement([rec])
