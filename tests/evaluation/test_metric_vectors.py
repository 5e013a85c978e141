"""The test vectors of metrics_spec.md §9 (T1-T11, L1-L4, R1-R10, N1-N3, A1-A6)."""
import math

import numpy as np
import pytest
from metrics_testkit import RT

from lapose.categories import is_symmetric
from lapose.evaluation import (greedy_iou_match, hull_iou_3d, legacy_axis0_iou_3d, normalise_rt, pose_iou_3d,
                               rotation_error_deg, translation_error, voc_ap)
from lapose.geometry.rotation import rot_x, rot_y, rot_z

UNIT = np.ones(3)
Z1 = (0.0, 0.0, 1.0)
CAN_SHAPE = np.array([0.5, 1.0, 0.5])
MUG_SHAPE = np.array([1.0, 0.5, 0.6])
L_SHAPE = np.array([0.48, 0.6, 0.64])  # unit norm
G0 = RT(t=(0.1, 0.05, 0.8), s=0.2)


def iou(pred, gt, sp, sg, category, handle_visible=True, method="hull"):
    return pose_iou_3d(pred, gt, sp, sg, is_symmetric(category, handle_visible), method=method)


def rot_err(pred, gt, category, handle_visible=True):
    return rotation_error_deg(pred, gt, is_symmetric(category, handle_visible))


@pytest.mark.parametrize("name, pred, gt, sp, sg, category, hv, expected", [
    ("T1", RT(t=Z1), RT(t=Z1), UNIT, UNIT, "camera", 1, 1.0),
    ("T2", RT(t=(0.5, 0, 1)), RT(t=Z1), UNIT, UNIT, "camera", 1, 1 / 3),
    ("T3", RT(t=(1.0, 0, 1)), RT(t=Z1), UNIT, UNIT, "camera", 1, 0.0),
    ("T4", RT(t=(1, 1, 1)), RT(t=(1, 1, 1)), UNIT, 0.5 * UNIT, "laptop", 1, 0.125),
    ("T5", RT(t=Z1, s=2), RT(t=Z1), UNIT, UNIT, "camera", 1, 1 / 8),
    ("T6", RT(rot_z(45), Z1), RT(t=Z1), UNIT, UNIT, "camera", 1, 0.5),
    ("T7a", RT(rot_y(36), Z1), RT(t=Z1), CAN_SHAPE, CAN_SHAPE, "can", 1, 1.0),
    ("T7b", RT(rot_y(45), Z1), RT(t=Z1), CAN_SHAPE, CAN_SHAPE, "can", 1, 1 / (1 + math.sin(math.radians(18)))),
    ("T8", RT(rot_y(45), Z1), RT(t=Z1), CAN_SHAPE, CAN_SHAPE, "camera", 1, 0.5),
    ("T9", RT(rot_y(90), Z1), RT(t=Z1), MUG_SHAPE, MUG_SHAPE, "mug", 0, 1.0),
    ("T10", RT(rot_y(90), Z1), RT(t=Z1), MUG_SHAPE, MUG_SHAPE, "mug", 1, 3 / 7),
    ("T11", RT(t=Z1), RT(t=Z1), np.array([2.0, 1, 1]), UNIT, "camera", 1, 0.5),
])
def test_iou_vectors(name, pred, gt, sp, sg, category, hv, expected):
    assert iou(pred, gt, sp, sg, category, hv) == pytest.approx(expected, abs=1e-9), name


def test_t7b_value_and_t1_legacy_nan():
    assert 1 / (1 + math.sin(math.radians(18))) == pytest.approx(0.7639320, abs=1e-7)
    # The legacy axis-0 IoU of T1 is 0/0: the corner (−½, −½, ½)+(0,0,1)... has x = y = z.
    assert math.isnan(legacy_axis0_iou_3d(RT(t=Z1), RT(t=Z1), UNIT, UNIT))
    assert hull_iou_3d(RT(t=Z1), RT(t=Z1), UNIT, UNIT) == 1.0


def test_iou_at_36_and_90_degrees_is_one_on_the_grid():
    for deg in (36, 90, 180, 342):
        assert iou(RT(rot_y(deg), Z1), RT(t=Z1), CAN_SHAPE, CAN_SHAPE, "can") == pytest.approx(1.0, abs=1e-12)


L2_COS, L2_SIN = math.cos(math.radians(10)), math.sin(math.radians(10))


@pytest.mark.parametrize("name, pred, expected, legacy", [
    ("L1", RT(t=(0.12, 0.05, 0.8), s=0.2), 19 / 29, 0.9468499),
    ("L2", RT(rot_x(10), (0.1, 0.05, 0.8), s=0.2),
     0.12 * 0.128 / ((0.12 * L2_COS + 0.128 * L2_SIN) * (0.12 * L2_SIN + 0.128 * L2_COS)), 0.8269017),
    ("L3", RT(t=(0.1, 0.05, 0.8), s=0.22), 1 / 1.1 ** 3, 0.8829716),
    ("L4", RT(rot_y(90), (0.1, 0.05, 0.8), s=0.2), 0.6, 0.4750715),
])
def test_l_vectors_and_their_legacy_values(name, pred, expected, legacy):
    assert iou(pred, G0, L_SHAPE, L_SHAPE, "camera") == pytest.approx(expected, abs=1e-9), name
    assert iou(pred, G0, L_SHAPE, L_SHAPE, "camera", method="legacy_axis0") == pytest.approx(legacy, abs=1e-7), name


def test_l_vector_reference_values():
    assert 19 / 29 == pytest.approx(0.6551724, abs=1e-7)
    assert 0.12 * 0.128 / ((0.12 * L2_COS + 0.128 * L2_SIN) * (0.12 * L2_SIN + 0.128 * L2_COS)) == pytest.approx(
        0.7447499, abs=1e-7)
    assert 1 / 1.1 ** 3 == pytest.approx(0.7513148, abs=1e-7)


@pytest.mark.parametrize("name, pred, gt, category, hv, theta, delta", [
    ("R1", RT(rot_x(20) @ rot_y(30), (0.1, 0.2, 1.0), 0.3), RT(rot_x(20) @ rot_y(30), (0.1, 0.2, 1.0), 0.3),
     "camera", 1, 0.0, 0.0),
    ("R2", RT(rot_x(15), Z1), RT(t=Z1), "camera", 1, 15.0, 0.0),
    ("R3", RT(rot_y(90), Z1), RT(t=Z1), "can", 1, 0.0, 0.0),
    ("R4", RT(rot_x(15), Z1), RT(t=Z1), "can", 1, 15.0, 0.0),
    ("R5", RT(rot_y(90), Z1), RT(t=Z1), "laptop", 1, 90.0, 0.0),
    ("R6", RT(rot_y(90), Z1), RT(t=Z1), "mug", 0, 0.0, 0.0),
    ("R7", RT(rot_y(90), Z1), RT(t=Z1), "mug", 1, 90.0, 0.0),
    ("R8", RT(t=(0.03, 0.04, 1), s=0.2), RT(t=Z1, s=0.3), "camera", 1, 0.0, 5.0),
    ("R9", RT(rot_y(180), Z1), RT(t=Z1), "camera", 1, 180.0, 0.0),
    ("R10", RT(rot_x(180), Z1), RT(t=Z1), "bowl", 1, 180.0, 0.0),
])
def test_rotation_and_translation_vectors(name, pred, gt, category, hv, theta, delta):
    assert rot_err(pred, gt, category, hv) == pytest.approx(theta, abs=1e-5), name
    assert translation_error(pred, gt) == pytest.approx(delta, abs=1e-9), name


def test_unclipped_rotation_error_gives_nan_past_minus_one():
    # A rounding error past −1 in the arccos: NOCS/LaPose give NaN, clipping gives 180°.
    R = rot_x(180.0)
    R[1, 1], R[2, 2] = -1.0 - 1e-12, -1.0 - 1e-12
    pred = RT(t=Z1)
    pred[:3, :3] = R
    assert math.isnan(rotation_error_deg(pred, RT(t=Z1), False, clip=False))
    assert rotation_error_deg(pred, RT(t=Z1), False, clip=True) == pytest.approx(180.0)


def normalised_pair(pred):
    return normalise_rt(pred), normalise_rt(G0)


def test_n1_scale_and_translation_scaled_together():
    pred = RT(t=(0.13, 0.065, 1.04), s=0.26)
    npred, ngt = normalised_pair(pred)
    assert pose_iou_3d(npred, ngt, L_SHAPE, L_SHAPE) == pytest.approx(1.0, abs=1e-12)
    assert translation_error(npred, ngt) == pytest.approx(0.0, abs=1e-9)
    assert pose_iou_3d(pred, G0, L_SHAPE, L_SHAPE) == 0.0
    assert translation_error(pred, G0) == pytest.approx(24.233, abs=1e-3)


def test_n2_correct_metric_t_with_wrong_scale():
    pred = RT(t=(0.1, 0.05, 0.8), s=0.25)
    npred, ngt = normalised_pair(pred)
    assert pose_iou_3d(npred, ngt, L_SHAPE, L_SHAPE) == 0.0
    assert translation_error(npred, ngt) == pytest.approx(80.777, abs=1e-3)
    assert pose_iou_3d(pred, G0, L_SHAPE, L_SHAPE) == pytest.approx(0.512, abs=1e-9)


def test_n3_normalised_shift_of_0_3_d():
    pred = RT(t=(0.16, 0.05, 0.8), s=0.2)
    npred, ngt = normalised_pair(pred)
    e_t = translation_error(npred, ngt)
    assert e_t == pytest.approx(30.0, abs=1e-9)
    assert e_t > 20 and e_t <= 50  # fails 0.2d, passes 0.5d
    assert pose_iou_3d(npred, ngt, L_SHAPE, L_SHAPE) == pytest.approx(0.18 / 0.78, abs=1e-9)


@pytest.mark.parametrize("name, tp, scores, n_gt, expected", [
    ("A1", [True, True, True], [0.9, 0.8, 0.7], 3, 1.0),
    ("A2", [True, False, True], [0.9, 0.8, 0.7], 2, 0.5 + 0.5 * 2 / 3),
    ("A3", [False, True], [0.9, 0.8], 1, 0.5),
    ("A4", [True], [0.9], 4, 0.25),
    ("A5", [], [], 2, 0.0),
    ("A6", [True, False], [0.1, 0.9], 1, 0.5),
])
def test_ap_vectors(name, tp, scores, n_gt, expected):
    assert voc_ap(np.array(tp, dtype=bool), np.array(scores), n_gt) == pytest.approx(expected, abs=1e-12), name


def test_a1_through_the_matcher():
    # "matches [0, 1, 2]": each prediction takes its own GT.
    iou_matrix = np.array([[[0.9, 0.2, 0.0], [0.3, 0.8, 0.1], [0.0, 0.2, 0.7]]])
    pred_match, gt_match = greedy_iou_match(iou_matrix, [0.5])
    assert pred_match[0, 0].tolist() == [0, 1, 2]
    assert gt_match[0, 0].tolist() == [0, 1, 2]
    assert voc_ap(pred_match[0, 0], np.array([0.9, 0.8, 0.7]), 3) == 1.0


def test_ap_edge_cases():
    assert math.isnan(voc_ap(np.zeros(0, bool), np.zeros(0), 0))
    assert math.isnan(voc_ap(np.array([False]), np.array([0.5]), 0))
    # AP never exceeds the recall; NOCS-style −1/index match arrays are accepted.
    assert voc_ap(np.array([0, -1, 1]), np.array([0.9, 0.8, 0.7]), 5) <= 2 / 5
    batched = voc_ap(np.array([[True, False], [False, True]]), np.array([0.9, 0.1]), 1)
    assert batched.tolist() == [1.0, 0.5]
