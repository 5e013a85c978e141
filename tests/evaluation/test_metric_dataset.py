"""Dataset-level checks of metrics_spec.md §9 through evaluate_results (the metrics.json layout)."""
import copy

import numpy as np
import pytest
from metrics_testkit import perfect_records

from lapose.categories import CATEGORIES
from lapose.evaluation import LEGACY_NOCS, METRIC_KEYS, MetricsConfig, evaluate_results, voc_ap
from lapose.evaluation.errors import normalise_rt
from lapose.evaluation.iou import pose_iou_3d
from lapose.geometry.rotation import rot_x, rot_y

DEGREE_KEYS = {"abs": ("5deg5cm", "10deg5cm", "10deg10cm", "10deg"),
               "norm": ("5deg0.2d", "10deg0.2d", "10deg0.5d", "10deg")}


@pytest.fixture(scope="module")
def perfect():
    return perfect_records(60, seed=11)


@pytest.fixture(scope="module")
def single():
    """One object per class and image: a perturbed prediction can only match its own object."""
    return perfect_records(80, seed=12, unique_classes=True)


def all_values(block):
    """Every AP of a pass block: the mean and each class."""
    yield from block["mAP"].items()
    for row in block["per_class"].values():
        yield from row.items()


def with_pred(records, fn):
    """Copies of the records with pred_RTs = fn(record) (pred_scales unchanged)."""
    out = copy.deepcopy(records)
    for r in out:
        r["pred_RTs"] = fn(r)
    return out


def test_layout_and_keys(perfect):
    metrics = evaluate_results(perfect)
    assert list(metrics) == ["abs", "norm", "legacy_nocs"]
    assert list(metrics["abs"]["mAP"]) == ["IoU25", "IoU50", "IoU75", "5deg5cm", "10deg5cm", "10deg10cm", "10deg",
                                           "10cm"]
    assert list(metrics["norm"]["mAP"]) == ["NIoU25", "NIoU50", "NIoU75", "5deg0.2d", "10deg0.2d", "10deg0.5d",
                                            "10deg", "0.2d", "0.5d"]
    for name in ("abs", "norm"):
        assert list(metrics[name]) == ["mAP", "per_class"]
        assert list(metrics[name]["per_class"]) == list(CATEGORIES)
        assert tuple(metrics["legacy_nocs"][name]["mAP"]) == METRIC_KEYS[name]
    assert list(evaluate_results(perfect, legacy=False)) == ["abs", "norm"]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_perfect_predictions_give_100_everywhere(perfect, dtype):
    records = copy.deepcopy(perfect)
    for r in records:
        for key in ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_scores"):
            r[key] = r[key].astype(dtype)
        r["pred_RTs"] = r["gt_RTs"].copy()
        r["pred_scales"] = r["gt_scales"].copy()
    metrics, curves = evaluate_results(records, return_curves=True)
    for block in (metrics["abs"], metrics["norm"], metrics["legacy_nocs"]["abs"], metrics["legacy_nocs"]["norm"]):
        for key, value in all_values(block):
            assert value == pytest.approx(100.0, abs=1e-9), key
    # Dense curves: 100 at every IoU threshold below 1 (IoU > 1 is impossible) and every pose threshold
    # (except rotation 0°, which rounding of the arccos argument below 1 makes unreachable).
    for pass_name in ("abs", "norm"):
        assert np.allclose(curves[pass_name]["iou"]["mean"][:-1], 100.0)
        assert curves[pass_name]["iou"]["mean"][-1] == 0.0
        assert np.allclose(curves[pass_name]["rotation"]["mean"][1:], 100.0)
        assert np.allclose(curves[pass_name]["translation"]["mean"], 100.0)


def test_rotation_of_15_degrees_about_x(single):
    turn = np.eye(4)
    turn[:3, :3] = rot_x(15.0)
    records = with_pred(single, lambda r: r["gt_RTs"] @ turn)
    metrics = evaluate_results(records, legacy=False)
    for pass_name, rotation_free in (("abs", ("10cm",)), ("norm", ("0.2d", "0.5d"))):
        for key, value in all_values(metrics[pass_name]):
            if key in DEGREE_KEYS[pass_name]:
                assert value == 0.0, (pass_name, key)
            if key in rotation_free:
                assert value == pytest.approx(100.0), (pass_name, key)


def test_rotation_of_90_degrees_about_y_per_class(single):
    turn = np.eye(4)
    turn[:3, :3] = rot_y(90.0)
    records = with_pred(single, lambda r: r["gt_RTs"] @ turn)
    metrics = evaluate_results(records, legacy=False)
    per_class = metrics["abs"]["per_class"]
    for name in ("bottle", "bowl", "can"):
        assert per_class[name]["10deg10cm"] == pytest.approx(100.0), name
        assert per_class[name]["IoU75"] == pytest.approx(100.0), name
        assert metrics["norm"]["per_class"][name]["10deg0.2d"] == pytest.approx(100.0), name
    for name in ("camera", "laptop"):
        assert per_class[name]["10deg10cm"] == 0.0, name
        assert metrics["norm"]["per_class"][name]["10deg0.2d"] == 0.0, name
    # Mugs: only the handle-invisible ones are right; AP = VOC AP of that ranked list.
    scores, hits, n_mugs = [], [], 0
    for r in single:
        mug = r["gt_class_ids"] == CATEGORIES.index("mug") + 1
        n_mugs += int(mug.sum())
        scores += r["pred_scores"][mug].tolist()
        hits += (r["gt_handle_visibility"][mug] == 0).tolist()
    expected = 100.0 * voc_ap(np.array(hits), np.array(scores), n_mugs)
    assert 0 < expected < 100
    assert per_class["mug"]["10deg10cm"] == pytest.approx(expected, abs=1e-9)


def test_shift_of_0_3_diagonals(single):
    def shifted(r):
        out = r["gt_RTs"].copy()
        d = np.cbrt(np.linalg.det(out[:, :3, :3]))
        axis = np.argmax(r["gt_scales"], axis=1)  # along the object's longest side keeps NIoU > 0.1
        direction = np.take_along_axis(out[:, :3, :3], axis[:, None, None], axis=2)[..., 0] / d[:, None]
        out[:, :3, 3] += 0.3 * d[:, None] * direction
        return out

    records = with_pred(single, shifted)
    for r in records:  # precondition: every prediction passes the NIoU > 0.1 gate
        niou = pose_iou_3d(normalise_rt(r["pred_RTs"]), normalise_rt(r["gt_RTs"]), r["pred_scales"], r["gt_scales"])
        assert (niou > 0.1).all()
    norm = evaluate_results(records, legacy=False)["norm"]
    for key, value in all_values(norm):
        if key in ("0.2d", "5deg0.2d", "10deg0.2d"):
            assert value == 0.0, key
        if key in ("0.5d", "10deg0.5d", "10deg"):
            assert value == pytest.approx(100.0), key


def test_scale_and_translation_times_1_3(single):
    def scaled(r):
        out = r["gt_RTs"].copy()
        out[:, :3, :] *= 1.3
        return out

    metrics = evaluate_results(with_pred(single, scaled), legacy=False)
    for key, value in all_values(metrics["norm"]):
        assert value == pytest.approx(100.0, abs=1e-9), key
    assert metrics["abs"]["mAP"]["10cm"] == 0.0
    assert metrics["abs"]["mAP"]["IoU50"] < 100.0


def test_undetected_objects_count_in_lapose_but_not_in_the_gt_filtered_variant(perfect):
    rng = np.random.default_rng(5)
    records = copy.deepcopy(perfect)
    recall = {c: [0, 0] for c in range(1, 7)}
    for r in records:
        keep = rng.random(len(r["pred_class_ids"])) >= 0.2
        for c, k in zip(r["gt_class_ids"], keep):
            recall[c][0] += int(k)
            recall[c][1] += 1
        for key in ("pred_class_ids", "pred_scores", "pred_RTs", "pred_scales"):
            r[key] = r[key][keep]
    mean_recall = 100.0 * np.mean([hit / total for hit, total in recall.values()])
    assert 70 < mean_recall < 90
    metrics = evaluate_results(records)
    filtered = evaluate_results(records, config=MetricsConfig(filter_gt_for_pose=True), legacy=False)
    for pass_name in ("abs", "norm"):
        for key, value in metrics[pass_name]["mAP"].items():
            assert value == pytest.approx(mean_recall, abs=1e-9), (pass_name, key)
        for key in METRIC_KEYS[pass_name][3:]:  # the pose metrics
            assert filtered[pass_name]["mAP"][key] == pytest.approx(100.0), key
            assert metrics["legacy_nocs"][pass_name]["mAP"][key] == pytest.approx(100.0), key


def test_class_without_ground_truth_gives_null_mean(perfect):
    records = copy.deepcopy(perfect)
    laptop = CATEGORIES.index("laptop") + 1
    for r in records:
        keep_gt = r["gt_class_ids"] != laptop
        keep_pred = r["pred_class_ids"] != laptop
        for key in ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility"):
            r[key] = r[key][keep_gt]
        for key in ("pred_class_ids", "pred_scores", "pred_RTs", "pred_scales"):
            r[key] = r[key][keep_pred]
    metrics = evaluate_results(records, legacy=False)
    assert metrics["abs"]["per_class"]["laptop"]["IoU25"] is None
    assert metrics["abs"]["mAP"]["IoU25"] is None
    assert metrics["abs"]["per_class"]["camera"]["IoU25"] == pytest.approx(100.0)


def test_legacy_config_is_the_original_protocol():
    assert LEGACY_NOCS.iou_method == "legacy_axis0" and LEGACY_NOCS.filter_gt_for_pose
    assert LEGACY_NOCS.shift_sentinel == 100.0
    with pytest.raises(ValueError, match="iou_method"):
        MetricsConfig(iou_method="oriented")
