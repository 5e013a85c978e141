"""The support plane (table) of a tabletop scene from the reconstruction's 3D points.

Everyday objects filmed for AR or annotation stand on something.  Its plane gives the scene's
true up direction far more precisely than any object's predicted y axis, and the height of
an object's centre above it gives the object's size (a box resting on the plane has its
centre half its height up).  RANSAC over point triples, restricted to planes whose normal is
within ``max_tilt_deg`` of a hint (the objects' mean y axis), then a least-squares refit on
the inliers.  Pure numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plane:
    """``normal · X = offset`` (unit normal, pointing up), and its support: inlier count and share."""

    normal: np.ndarray
    offset: float
    inliers: int
    share: float

    def height(self, X: np.ndarray) -> np.ndarray:
        """Signed distance of point(s) X above the plane (same unit as the points)."""
        return np.asarray(X, dtype=np.float64) @ self.normal - self.offset


def support_plane(points: np.ndarray, up_hint: np.ndarray, max_tilt_deg: float = 30.0, min_share: float = 0.2,
                  iterations: int = 400, seed: int = 0) -> Plane | None:
    """The dominant plane of ``points`` (N, 3) whose normal is within ``max_tilt_deg`` of ``up_hint``.

    Inlier distance: 1 % of the points' median distance from their median (scale-free).
    Returns None with fewer than 50 points or when no such plane holds ``min_share`` of them.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) < 50:
        return None
    up = np.asarray(up_hint, dtype=np.float64)
    up = up / np.linalg.norm(up)
    centre = np.median(P, axis=0)
    threshold = 0.01 * float(np.median(np.linalg.norm(P - centre, axis=1)))
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    rng = np.random.default_rng(seed)
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        count = int(np.sum(np.abs((P - a) @ n) < threshold))
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None or best_count < min_share * len(P):
        return None
    n, offset = best
    inliers = P[np.abs(P @ n - offset) < threshold]
    mean = inliers.mean(axis=0)
    n = np.linalg.svd(inliers - mean)[2][2]   # least-squares normal of the inliers
    if n @ up < 0:
        n = -n
    return Plane(n, float(n @ mean), len(inliers), len(inliers) / len(P))
