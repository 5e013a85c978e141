"""PnP-RANSAC baseline: the pose from a predicted NOCS map by OpenCV, at the predicted size.

This is the DMSR / MSOS-style solver run on the *same* network outputs as LaPose's learned
conv-PnP, so the evaluation measures what the learned PnP adds: for each object the predicted
NOCS map μ (the conv stream's, or DINO's when there is no conv stream) at the pixels of the input
mask is scaled by the predicted diagonal d (object points X = d·μ, metres), paired with the
pixel each map cell was sampled from, and ``cv2.solvePnPRansac`` (EPnP hypotheses, inlier
refinement) gives R and t.  Size and d stay the network's, so only R and t differ.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PnPConfig:
    """RANSAC settings; ``reprojection_px`` is the inlier threshold in pixels of the full frame."""

    reprojection_px: float = 4.0
    iterations: int = 200
    confidence: float = 0.99
    min_points: int = 6
    seed: int = 0


def crop_pixel_coords(crop_center, crop_size: float, out_res: int) -> np.ndarray:
    """(r, r, 2) full-frame pixel (u, v) that each cell of an r×r crop map was sampled from.

    Inverse of :func:`lapose.data.crop.crop_affine`: u = c_x + (j − r/2)·S/r (likewise v).
    """
    step = float(crop_size) / out_res
    offsets = (np.arange(out_res, dtype=np.float64) - out_res / 2.0) * step
    u = crop_center[0] + offsets
    v = crop_center[1] + offsets
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def solve_pnp_ransac(nocs: np.ndarray, mask: np.ndarray, crop_center, crop_size: float, K: np.ndarray,
                     diagonal: float, config: PnPConfig = PnPConfig()) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Pose (R (3, 3), t (3,) metres, OpenCV camera frame, inlier count) from a NOCS map, or None.

    ``nocs`` (3, r, r) in [−½, ½]³ (the object's normalised frame), ``mask`` (r, r) or (1, r, r),
    ``crop_center`` (x, y) / ``crop_size`` the crop in pixels, ``diagonal`` d in metres.
    None when fewer than ``config.min_points`` mask pixels or RANSAC fails.
    """
    nocs = np.asarray(nocs, np.float64)
    r = nocs.shape[-1]
    m = np.asarray(mask).reshape(r, r) > 0.5
    if int(m.sum()) < config.min_points:
        return None
    obj = (nocs.transpose(1, 2, 0)[m] * float(diagonal)).astype(np.float64)
    img = crop_pixel_coords(crop_center, crop_size, r)[m].astype(np.float64)
    cv2.setRNGSeed(config.seed)
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, np.asarray(K, np.float64), None, iterationsCount=config.iterations,
            reprojectionError=config.reprojection_px, confidence=config.confidence, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < 4:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if t[2] <= 0:
        return None
    return R, t, int(len(inliers))
