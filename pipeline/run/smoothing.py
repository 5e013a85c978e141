"""Temporal smoothing of a track's rotation and translation that respects symmetry.

For bottle, bowl and can the rotation about the object's own y axis is arbitrary: two
frames can carry poses that differ by a large y spin yet describe the same box.
Averaging such rotations directly would tilt the y axis.  So, for those categories,
each frame's rotation is first re-expressed as its symmetric equivalent ``R·R_y(θ)``
closest to the previous frame's, then averaged.  Rotations are averaged with Gaussian
weights over frame distance (chordal L2 mean: weighted sum projected onto SO(3) by SVD);
the scale-free translation t_norm is a Gaussian-weighted mean.
"""
from __future__ import annotations

import numpy as np

from lapose.geometry import align_about_y, project_to_rotation


def make_symmetric_consistent(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of a y-symmetric object, each turned about y to follow the previous one."""
    out = np.array(R, dtype=np.float64, copy=True)
    for i in range(1, len(out)):
        out[i] = align_about_y(out[i], out[i - 1])
    return out


def smooth_track(frames: np.ndarray, R: np.ndarray, t_norm: np.ndarray, sigma: float,
                 symmetric: bool) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed (R (N, 3, 3), t_norm (N, 3)) of one track.

    ``frames`` (N,) are the frame indices (increasing; gaps allowed), ``sigma`` the Gaussian
    width in frames (≤ 0: unchanged).  Only frames within 3σ contribute.
    """
    frames = np.asarray(frames, dtype=np.float64).reshape(-1)
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t_norm = np.asarray(t_norm, dtype=np.float64).reshape(-1, 3)
    if sigma <= 0 or len(frames) < 2:
        return R.copy(), t_norm.copy()
    if symmetric:
        R = make_symmetric_consistent(R)
    dist = frames[:, None] - frames[None, :]
    weights = np.exp(-0.5 * (dist / sigma) ** 2) * (np.abs(dist) <= 3 * sigma)
    weights /= weights.sum(axis=1, keepdims=True)
    t_out = weights @ t_norm
    R_out = np.stack([project_to_rotation(np.tensordot(w, R, axes=1)) for w in weights])
    if symmetric:
        # Keep each frame's own spin about y: only the y axis is observable for these objects.
        R_out = np.stack([align_about_y(r_s, r) for r_s, r in zip(R_out, R)])
    return R_out, t_out
