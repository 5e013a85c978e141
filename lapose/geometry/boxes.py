"""3D boxes of 9DoF poses: corners, edges and projections.

A 9DoF pose is (R, t, size): R (3×3) and t (metres) map object (NOCS-frame, metric)
points to the OpenCV camera frame, size = (x, y, z) extents in metres.
"""
from __future__ import annotations

import numpy as np

from .camera import project

#: Corner signs, ordered so that the first four share x = +½ and bits go (x, y, z).
_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)

#: The 12 edges of a box as index pairs into :func:`box_corners`.
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(8) for j in range(i + 1, 8) if int(np.abs(_SIGNS[i] - _SIGNS[j]).sum()) == 2
)


def box_corners(size: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box of extents ``size`` centred at the origin."""
    return 0.5 * _SIGNS * np.asarray(size, dtype=np.float64).reshape(1, 3)


def posed_box_corners(R: np.ndarray, t: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(8, 3) corners in the camera frame (metres) of the box (R, t, size)."""
    return box_corners(size) @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(1, 3)


def project_box(R: np.ndarray, t: np.ndarray, size: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(8, 2) pixel coordinates of the projected box corners (OpenCV pixel convention)."""
    return project(posed_box_corners(R, t, size), K)


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two [y1, x1, y2, x2] boxes in pixels (exclusive ends); the same formula serves [x1, y1, x2, y2]."""
    y1, x1 = max(a[0], b[0]), max(a[1], b[1])
    y2, x2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, float(y2 - y1)) * max(0.0, float(x2 - x1))
    area = lambda r: max(0.0, float(r[2] - r[0])) * max(0.0, float(r[3] - r[1]))  # noqa: E731
    union = area(a) + area(b) - inter
    return inter / union if union > 0 else 0.0


def mask_to_bbox(mask: np.ndarray) -> np.ndarray | None:
    """Tight 2D box ``[y1, x1, y2, x2]`` (x2, y2 exclusive, NOCS label order) of a mask, or None if empty."""
    ys, xs = np.nonzero(np.asarray(mask, dtype=bool))
    if len(ys) == 0:
        return None
    return np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], dtype=np.int64)
