"""Greedy matching semantics, and the vectorised evaluator against the plain NOCS loops."""
import math

import numpy as np
import pytest
from metrics_testkit import crowded_records, reference_aps

from lapose.evaluation import LEGACY_NOCS, MetricsConfig, greedy_iou_match, greedy_pose_match
from lapose.evaluation.metrics import FlatResults, compute_pass_aps


def test_iou_match_is_strict_and_greedy_in_score_order():
    iou = np.array([[[0.9, 0.8], [0.95, 0.1]]])  # predictions already in score order
    pred_match, gt_match = greedy_iou_match(iou, [0.5, 0.05])
    # τ = 0.5: the first prediction takes GT 0 (its best); the second is left with GT 1 (0.1 < τ).
    assert pred_match[0, 0].tolist() == [0, -1]
    assert gt_match[0, 0].tolist() == [0, -1]
    # τ = 0.05: the second prediction falls back to GT 1.
    assert pred_match[0, 1].tolist() == [0, 1]
    # IoU equal to τ never matches.
    assert greedy_iou_match(np.array([[[0.5]]]), [0.5])[0][0, 0, 0] == -1
    assert greedy_iou_match(np.array([[[0.5]]]), [0.4999])[0][0, 0, 0] == 0


def test_iou_match_skips_nan_and_respects_masks():
    iou = np.array([[[np.nan, 0.6]]])
    assert greedy_iou_match(iou, [0.5])[0][0, 0].tolist() == [1]
    assert greedy_iou_match(iou, [0.5], gt_valid=np.array([[True, False]]))[0][0, 0].tolist() == [-1]
    assert greedy_iou_match(iou, [0.5], pred_valid=np.array([[False]]))[0][0, 0].tolist() == [-1]
    empty_p, empty_g = greedy_iou_match(np.zeros((1, 2, 0)), [0.5])
    assert empty_p.shape == (1, 1, 2) and (empty_p == -1).all() and empty_g.shape == (1, 1, 0)


def test_pose_match_orders_by_degree_plus_cm_without_early_stop():
    # One prediction, two GTs: GT 0 (3°, 1 cm, sum 4), GT 1 (1°, 2 cm, sum 3).
    rot = np.array([[[3.0, 1.0]]])
    shift = np.array([[[1.0, 2.0]]])
    pairs = [(5, 5), (2, 5), (5, 1.5), (5, 1.0), (0.5, 0.5)]
    pred_match, _ = greedy_pose_match(rot, shift, pairs)
    assert pred_match[0, :, 0].tolist() == [1, 1, 0, 0, -1]  # thresholds are non-strict (Δ ≤ σ)


def test_pose_match_one_to_one_and_nan_passes():
    rot = np.array([[[1.0, 2.0], [1.5, 9.0]]])
    shift = np.array([[[1.0, 1.0], [1.0, 1.0]]])
    pred_match, gt_match = greedy_pose_match(rot, shift, [(5, 5)])
    assert pred_match[0, 0].tolist() == [0, -1]  # GT 0 is taken; GT 1 is 9° off
    assert gt_match[0, 0].tolist() == [0, -1]
    nan_rot = np.array([[[np.nan]]])
    assert greedy_pose_match(nan_rot, np.array([[[0.0]]]), [(5, 5)])[0][0, 0, 0] == 0


@pytest.fixture(scope="module")
def crowded():
    return crowded_records(25, seed=3)


IOUS = [0.05, 0.1, 0.25, 0.5, 0.75]
PAIRS = [(5, 5), (10, 5), (10, 10), (15, 2), (360, 10), (10, 100000), (360, 3)]


@pytest.mark.parametrize("normalise", [False, True])
@pytest.mark.parametrize("config", [MetricsConfig(), LEGACY_NOCS,
                                    MetricsConfig(filter_gt_for_pose=True, pose_iou_gate=0.25)],
                         ids=["lapose", "legacy_nocs", "gt_filtered_gate25"])
def test_vectorised_evaluator_equals_the_nocs_loops(crowded, normalise, config):
    flat = FlatResults.from_records(crowded)
    if normalise:
        flat = flat.normalised()
    aps = compute_pass_aps(flat, IOUS, PAIRS, config)
    ref_iou, ref_pose = reference_aps(crowded, IOUS, PAIRS, normalise=normalise, method=config.iou_method,
                                      filter_gt=config.filter_gt_for_pose, gate=config.pose_iou_gate,
                                      clip=config.clip_arccos)
    np.testing.assert_allclose(aps.iou, ref_iou, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(aps.pose, ref_pose, atol=1e-12, equal_nan=True)
    # The scenes are crowded enough for the check to mean something.
    assert np.nanmin(aps.iou[:, 0]) > 0 and np.nanmax(aps.iou[:, -1]) < np.nanmax(aps.iou[:, 0])
    assert len(np.unique(np.round(aps.pose[np.isfinite(aps.pose)], 6))) > 10


def test_mean_is_nan_when_a_class_has_no_ground_truth(crowded):
    flat = FlatResults.from_records(crowded)
    aps = compute_pass_aps(flat, [0.25], [(10, 10)])
    missing = aps.n_gt == 0
    if missing.any():
        assert np.isnan(aps.iou[missing]).all()
    assert (aps.n_gt > 0).sum() >= 1
    assert not math.isnan(float(aps.iou[~missing].mean()))


def test_unclipped_nan_errors_follow_the_nocs_loops():
    # float32 copies of the GT as predictions: some rotation errors round to NaN when unclipped.
    from metrics_testkit import perfect_records

    from lapose.evaluation.errors import rotation_error_deg

    records = perfect_records(40, seed=21)
    for r in records:
        r["gt_RTs"] = r["gt_RTs"].astype(np.float32).astype(np.float64)
        r["pred_RTs"] = (r["gt_RTs"] * np.float32(1.0000001)).astype(np.float32).astype(np.float64)
        r["pred_RTs"][:, 3, 3] = 1.0
    n_nan = sum(int(np.isnan(rotation_error_deg(r["pred_RTs"], r["gt_RTs"], False, clip=False)).sum())
                + int(np.isnan(rotation_error_deg(r["pred_RTs"], r["gt_RTs"], True, clip=False)).sum())
                for r in records)
    assert n_nan > 0
    config = MetricsConfig(clip_arccos=False)
    aps = compute_pass_aps(FlatResults.from_records(records), IOUS, PAIRS, config)
    ref_iou, ref_pose = reference_aps(records, IOUS, PAIRS, normalise=False, clip=False)
    np.testing.assert_allclose(aps.iou, ref_iou, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(aps.pose, ref_pose, atol=1e-12, equal_nan=True)


def test_tied_scores_are_ordered_as_the_public_code_orders_them(crowded):
    # lapose eval with ground-truth masks gives every prediction the score 1.0: the AP then
    # depends on the order of ties, which must be the public code's np.argsort(s)[::-1].
    tied = [{**rec, "pred_scores": np.ones(len(rec["pred_scores"]))} for rec in crowded]
    flat = FlatResults.from_records(tied)
    aps = compute_pass_aps(flat, IOUS, PAIRS)
    ref_iou, ref_pose = reference_aps(tied, IOUS, PAIRS, normalise=False)
    np.testing.assert_allclose(aps.iou, ref_iou, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(aps.pose, ref_pose, atol=1e-12, equal_nan=True)
    # A stable (input-order) ranking of the same ties gives other APs, so the order matters here.
    from lapose.evaluation.ap import voc_ap

    scores = np.ones(40)
    matched = np.zeros(40, bool)
    matched[:10] = True
    assert voc_ap(matched, scores, 10) != pytest.approx(1.0)          # the public order puts these last
    # Which tie comes first is numpy's business (its argsort uses a SIMD sort on AVX-512 CPUs, so the
    # order differs between machines); what must hold is that voc_ap ranks exactly as the public
    # np.argsort(scores)[::-1] does on this machine: the same ranking made explicit by distinct scores.
    order = np.argsort(scores)[::-1]
    assert voc_ap(matched, scores, 10) == pytest.approx(voc_ap(matched[order], np.linspace(1.0, 0.0, 40), 10))


def test_descending_score_order_is_numpys_argsort_reversed():
    from lapose.evaluation.ap import descending_score_order

    rng = np.random.default_rng(0)
    for n in (3, 17, 200):
        s = rng.integers(0, 4, n).astype(float)       # many ties, also above numpy's insertion-sort size
        assert np.array_equal(descending_score_order(s), np.argsort(s)[::-1])
        assert np.all(np.diff(s[descending_score_order(s)]) <= 0)
