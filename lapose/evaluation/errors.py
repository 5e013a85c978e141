"""Pose errors of NOCS-convention poses (``compute_RT_degree_cm_symmetry``), batched (numpy).

Poses are ``RT`` (..., 4, 4) = [[s·R, t], [0, 0, 0, 1]]; the scale is divided out of the
rotation block before the angle is taken, and is not part of the error.
"""
from __future__ import annotations

import numpy as np


def normalise_rt(RT: np.ndarray) -> np.ndarray:
    """Divide RT[:3, :] (rotation block **and** translation) by s = cbrt(det RT[:3, :3]), batched.

    For a NOCS-convention pose ``[[d·R, t]]`` this gives ``[[R, t/d]]``: the scale-agnostic
    pose of LaPose's normalised metrics (``metrics_spec.md`` §7).  Returns float64 copies.
    """
    RT = np.array(RT, dtype=np.float64)
    s = np.cbrt(np.linalg.det(RT[..., :3, :3]))
    RT[..., :3, :] /= s[..., None, None]
    return RT


def rotation_error_deg(RT_pred: np.ndarray, RT_gt: np.ndarray, symmetric: np.ndarray | bool = False,
                       *, clip: bool = True) -> np.ndarray:
    """Rotation error in degrees, batched over broadcast leading dimensions.

    Both rotation blocks are divided by cbrt(det).  Non-symmetric: arccos((tr(R̂_p R̂_gᵀ) − 1)/2).
    Where ``symmetric`` (bottle, bowl, can; mug with the GT handle invisible): the angle between
    the two y axes, so an upside-down object is 180° off.  ``clip=True`` clips the arccos
    argument to [−1, 1]; ``clip=False`` reproduces NOCS/LaPose, where rounding past ±1 gives
    NaN (and a NaN error passes every threshold in the matching).
    """
    A1 = np.asarray(RT_pred, dtype=np.float64)[..., :3, :3]
    A2 = np.asarray(RT_gt, dtype=np.float64)[..., :3, :3]
    R1 = A1 / np.cbrt(np.linalg.det(A1))[..., None, None]
    R2 = A2 / np.cbrt(np.linalg.det(A2))[..., None, None]
    # trace(R1 R2ᵀ) = Σ_ij R1_ij R2_ij
    cos_full = (np.sum(R1 * R2, axis=(-2, -1)) - 1.0) / 2.0
    y1, y2 = R1[..., :, 1], R2[..., :, 1]
    cos_y = np.sum(y1 * y2, axis=-1) / (np.linalg.norm(y1, axis=-1) * np.linalg.norm(y2, axis=-1))
    cos = np.where(np.asarray(symmetric, dtype=bool), cos_y, cos_full)
    if clip:
        cos = np.clip(cos, -1.0, 1.0)
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arccos(cos))


def translation_error(RT_pred: np.ndarray, RT_gt: np.ndarray) -> np.ndarray:
    """‖t_pred − t_gt‖ × 100, batched: cm for metric poses, hundredths of d after :func:`normalise_rt`."""
    t1 = np.asarray(RT_pred, dtype=np.float64)[..., :3, 3]
    t2 = np.asarray(RT_gt, dtype=np.float64)[..., :3, 3]
    return 100.0 * np.linalg.norm(t1 - t2, axis=-1)
