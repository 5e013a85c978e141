"""NOCS normalisation and the ``_coord.png`` encoding.

An object's NOCS frame is its category-canonical frame (y up, see docs/conventions.md),
centred on its tight axis-aligned box and scaled so the box diagonal is 1.  A camera
point X of an object with pose (R, t) and diagonal d (metres) has NOCS coordinate
``x = Rᵀ(X − t)/d`` in [-0.5, 0.5]³.

``_coord.png`` stores ``x + 0.5`` in RGB with z flipped (blue = 0.5 − z), 8 bit, exactly
as the NOCS loaders read it (cv2 BGR load → RGB, /255, z ← 1 − z, −0.5).
"""
from __future__ import annotations

import numpy as np


def tight_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre, extents) of the axis-aligned tight box of (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def normalise_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre (N, 3) points on their tight box and scale to unit box diagonal.

    Returns ``(normalised, centre, diagonal)`` with ``points = normalised·diagonal + centre``.
    """
    centre, extents = tight_box(points)
    diagonal = float(np.linalg.norm(extents))
    if diagonal <= 0:
        raise ValueError("cannot normalise a degenerate point set (zero-size box)")
    return (np.asarray(points, dtype=np.float64) - centre) / diagonal, centre, diagonal


def camera_to_nocs(points_cam: np.ndarray, R: np.ndarray, t: np.ndarray, scale: float) -> np.ndarray:
    """NOCS coordinates ``Rᵀ(X − t)/d`` of (..., 3) OpenCV camera points (metres)."""
    R = np.asarray(R, dtype=np.float64)
    return (np.asarray(points_cam, dtype=np.float64) - np.asarray(t, dtype=np.float64)) @ R / scale


def nocs_to_camera(nocs: np.ndarray, R: np.ndarray, t: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of :func:`camera_to_nocs`: ``d·R·x + t``."""
    return scale * np.asarray(nocs, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t)


def encode_coord_png(nocs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) NOCS in [-0.5, 0.5] → (H, W, 3) uint8 **RGB** as stored in ``_coord.png``.

    Pixels outside ``mask`` are 0.  Write with ``cv2.imwrite(path, rgb[..., ::-1])``.
    """
    value = np.asarray(nocs, dtype=np.float64) + 0.5
    value[..., 2] = 1.0 - value[..., 2]
    out = np.clip(np.rint(value * 255.0), 0, 255).astype(np.uint8)
    if mask is not None:
        out[~np.asarray(mask, dtype=bool)] = 0
    return out


def decode_coord_png(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 **RGB** of a ``_coord.png`` → float NOCS in [-0.5, 0.5] (NOCS loader rule)."""
    value = np.asarray(rgb, dtype=np.float64) / 255.0
    value[..., 2] = 1.0 - value[..., 2]
    return value - 0.5
