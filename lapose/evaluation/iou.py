"""3D IoU of two 9DoF boxes in the NOCS convention, batched (numpy).

A box is given by ``RT`` (..., 4, 4) = [[s·R, t], [0, 0, 0, 1]] (OpenCV camera frame, metres)
and ``scales`` (..., 3), its extents in NOCS units; the metric box is RT · corners(scales).

* :func:`hull_iou_3d` is the corrected IoU LaPose uses (``real_iou=True``): the IoU of the
  **camera-axis-aligned hulls** of the two posed boxes (not an oriented-box IoU).
* :func:`legacy_axis0_iou_3d` reproduces the NOCS bug (corner array reduced over the wrong
  axis), only for comparison with older papers.
* :func:`pose_iou_3d` adds the symmetry search: for y-symmetric pairs the **prediction** is
  turned about its own y axis in ``steps`` equal steps (20 → 18°) and the best IoU is kept.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from lapose.geometry.boxes import box_corners
from lapose.geometry.rotation import rot_y

IouMethod = Literal["hull", "legacy_axis0"]

#: Number of prediction rotations about y tried for symmetric objects (NOCS/LaPose: 20, i.e. 18° steps).
SYMMETRY_STEPS = 20


def posed_corners(RT: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(..., 8, 3) camera-frame corners of the boxes ``RT · corners(scales)`` (scale folded in RT)."""
    RT = np.asarray(RT, dtype=np.float64)
    scales = np.asarray(scales, dtype=np.float64)
    signs = box_corners(np.ones(3)) * 2.0  # (8, 3) of ±1
    local = 0.5 * signs * scales[..., None, :]  # (..., 8, 3)
    return local @ np.swapaxes(RT[..., :3, :3], -1, -2) + RT[..., None, :3, 3]


def _interval_iou(lo1: np.ndarray, hi1: np.ndarray, lo2: np.ndarray, hi2: np.ndarray) -> np.ndarray:
    """IoU of axis-aligned boxes given per-axis bounds along the last axis."""
    overlap = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    intersection = np.where(np.min(overlap, axis=-1) < 0, 0.0, np.prod(overlap, axis=-1))
    union = np.prod(hi1 - lo1, axis=-1) + np.prod(hi2 - lo2, axis=-1) - intersection
    with np.errstate(invalid="ignore", divide="ignore"):
        return intersection / union


def hull_iou_3d(RT_pred: np.ndarray, RT_gt: np.ndarray, scales_pred: np.ndarray, scales_gt: np.ndarray) -> np.ndarray:
    """Corrected 3D IoU (LaPose, ``real_iou=True``) of the camera-axis-aligned hulls, batched.

    Per camera axis the hull spans [min, max] of the 8 posed corners; the result broadcasts
    over the leading dimensions of the four inputs.  Identical boxes give exactly 1.
    """
    c1 = posed_corners(RT_pred, scales_pred)
    c2 = posed_corners(RT_gt, scales_gt)
    return _interval_iou(c1.min(axis=-2), c1.max(axis=-2), c2.min(axis=-2), c2.max(axis=-2))


def legacy_axis0_iou_3d(RT_pred: np.ndarray, RT_gt: np.ndarray, scales_pred: np.ndarray,
                        scales_gt: np.ndarray) -> np.ndarray:
    """The original NOCS "3D IoU" with the axis-0 bug, batched — for comparison with older papers only.

    Each corner's min and max over its own (x, y, z) form an 8-dimensional interval box and
    the IoU of those is returned.  It is 1 for identical boxes unless a corner has x = y = z
    (then 0/0 = NaN) and otherwise has no geometric meaning.
    """
    c1 = posed_corners(RT_pred, scales_pred)
    c2 = posed_corners(RT_gt, scales_gt)
    return _interval_iou(c1.min(axis=-1), c1.max(axis=-1), c2.min(axis=-1), c2.max(axis=-1))


def _iou_fn(method: IouMethod):
    if method == "hull":
        return hull_iou_3d
    if method == "legacy_axis0":
        return legacy_axis0_iou_3d
    raise ValueError(f"unknown IoU method {method!r}: expected 'hull' or 'legacy_axis0'")


def symmetry_rotations(steps: int = SYMMETRY_STEPS) -> np.ndarray:
    """(steps, 4, 4) homogeneous rotations about y by 360°·i/steps, i = 0..steps-1 (i = 0 is exactly I)."""
    out = np.tile(np.eye(4), (steps, 1, 1))
    out[:, :3, :3] = rot_y(np.arange(steps) * 360.0 / steps)
    return out


def pose_iou_3d(RT_pred: np.ndarray, RT_gt: np.ndarray, scales_pred: np.ndarray, scales_gt: np.ndarray,
                symmetric: np.ndarray | bool = False, *, method: IouMethod = "hull",
                steps: int = SYMMETRY_STEPS) -> np.ndarray:
    """3D IoU with the NOCS symmetry search, batched over the broadcast leading dimensions.

    Where ``symmetric`` is true the prediction is right-multiplied by R_y(360°·i/steps) (its
    own y axis) and the maximum over i is returned; like the NOCS code the maximum starts at 0
    and ignores NaN.  Elsewhere the plain IoU is returned.  ``method`` selects
    :func:`hull_iou_3d` (default) or :func:`legacy_axis0_iou_3d`.
    """
    fn = _iou_fn(method)
    RT_pred = np.asarray(RT_pred, dtype=np.float64)
    plain = np.asarray(fn(RT_pred, RT_gt, scales_pred, scales_gt), dtype=np.float64)
    symmetric = np.broadcast_to(np.asarray(symmetric, dtype=bool), plain.shape)
    if not symmetric.any():
        return plain[()]
    # Only the symmetric entries pay for the search.
    shape = plain.shape
    idx = np.nonzero(symmetric.reshape(shape or (1,)))
    if not shape:
        shape, plain = (1,), plain.reshape(1)
    b = lambda x, tail: np.broadcast_to(np.asarray(x, dtype=np.float64), shape + tail)[idx]  # noqa: E731
    rp, rg = b(RT_pred, (4, 4)), b(RT_gt, (4, 4))
    sp, sg = b(scales_pred, (3,)), b(scales_gt, (3,))
    turned = rp[:, None] @ symmetry_rotations(steps)[None]  # (K, steps, 4, 4)
    ious = fn(turned, rg[:, None], sp[:, None], sg[:, None])  # (K, steps)
    best = np.fmax(np.fmax.reduce(ious, axis=1), 0.0)
    out = plain.copy()
    out[idx] = best
    return out.reshape(np.shape(symmetric))[()]
