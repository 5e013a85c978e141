"""Rotation conventions: rot6d, allocentric ↔ egocentric, axis rotations, angles.

Pure numpy, no scipy (the Blender add-on imports this module inside Blender's own
Python), batched over leading dimensions.  The model's torch versions in
``lapose.model.decoding`` mirror these and are tested against them.
"""
from __future__ import annotations

import numpy as np


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis × angle in radians) → (..., 3, 3), Rodrigues' formula."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    safe = np.where(angle > 1e-12, angle, 1.0)
    k = rotvec / safe[..., 0]
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    cross = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1),
                      np.stack([-ky, kx, zero], -1)], -2)
    eye = np.broadcast_to(np.eye(3), cross.shape)
    return eye + np.sin(angle) * cross + (1.0 - np.cos(angle)) * (cross @ cross)


def _axis_rotation(axis: int, deg) -> np.ndarray:
    rotvec = np.zeros(np.shape(deg) + (3,))
    rotvec[..., axis] = np.radians(deg)
    return axis_angle_to_matrix(rotvec)


def rot_x(deg) -> np.ndarray:
    """Rotation(s) about x by ``deg`` degrees: scalar → 3×3, (N,) → (N, 3, 3)."""
    return _axis_rotation(0, deg)


def rot_y(deg) -> np.ndarray:
    """Rotation(s) about y by ``deg`` degrees (the NOCS symmetry axis)."""
    return _axis_rotation(1, deg)


def rot_z(deg) -> np.ndarray:
    """Rotation(s) about z by ``deg`` degrees."""
    return _axis_rotation(2, deg)


def rot6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) → (..., 3, 3), x-first Gram–Schmidt (Zhou et al.), as the LaPose code.

    The 6 numbers are two 3-vectors (a, b): x = a/|a|, z = x×b/|x×b|, y = z×x;
    the matrix columns are (x, y, z).
    """
    rot6d = np.asarray(rot6d, dtype=np.float64)
    a, b = rot6d[..., :3], rot6d[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    z = np.cross(x, b)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (..., 6): the first two columns (x then y), inverse of :func:`rot6d_to_matrix`."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def _ray_rotation(t: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """(..., 3, 3) rotation taking the optical axis ẑ onto the ray towards t."""
    t = np.asarray(t, dtype=np.float64)
    ray = t / np.linalg.norm(t, axis=-1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(np.broadcast_to(z, ray.shape), ray)
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    cos = np.clip(ray[..., 2:3], -1.0, 1.0)
    angle = np.arctan2(sin, cos)
    unit_axis = np.where(sin > eps, axis / np.maximum(sin, eps), np.array([1.0, 0.0, 0.0]))
    return axis_angle_to_matrix(unit_axis * angle)


def allocentric_to_egocentric(R_allo: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Egocentric rotation from an allocentric one and the object's translation.

    ``R_ego = Rot(ẑ → t/|t|) · R_allo``: the allocentric rotation is what the object's
    orientation would be if it sat on the optical axis.  Only the direction of ``t``
    matters, so a scale-normalised t works too.  (..., 3, 3), (..., 3) → (..., 3, 3).
    """
    return _ray_rotation(t) @ np.asarray(R_allo, dtype=np.float64)


def egocentric_to_allocentric(R_ego: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inverse of :func:`allocentric_to_egocentric`."""
    return np.swapaxes(_ray_rotation(t), -1, -2) @ np.asarray(R_ego, dtype=np.float64)


def geodesic_angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``R1 R2ᵀ`` (arccos argument clipped to [-1, 1])."""
    R = np.asarray(R1, dtype=np.float64) @ np.swapaxes(np.asarray(R2, dtype=np.float64), -1, -2)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def y_axis_angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle in degrees between the rotated y axes (the error for y-symmetric objects)."""
    y1 = np.asarray(R1, dtype=np.float64)[..., :, 1]
    y2 = np.asarray(R2, dtype=np.float64)[..., :, 1]
    cos = np.sum(y1 * y2, axis=-1) / (np.linalg.norm(y1, axis=-1) * np.linalg.norm(y2, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def closest_y_symmetric_rotation(R_gt: np.ndarray, R_pred: np.ndarray, steps: int = 360) -> np.ndarray:
    """Among ``R_gt · R_y(360°·k/steps)``, the rotation closest to ``R_pred`` (3×3 each)."""
    candidates = np.asarray(R_gt, dtype=np.float64) @ rot_y(np.arange(steps) * 360.0 / steps)
    return candidates[int(np.argmin(geodesic_angle_deg(candidates, R_pred)))]


def align_about_y(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """The rotation ``R·R_y(θ)`` closest (geodesic) to ``R_ref``, in closed form (3×3 each).

    With A = R_refᵀR, tr(A·R_y(θ)) = (A00 + A22)cos θ + (A20 − A02)sin θ + A11 is maximal at
    θ = atan2(A20 − A02, A00 + A22).
    """
    A = np.asarray(R_ref, dtype=np.float64).T @ np.asarray(R, dtype=np.float64)
    theta = np.arctan2(A[2, 0] - A[0, 2], A[0, 0] + A[2, 2])
    return np.asarray(R, dtype=np.float64) @ rot_y(np.degrees(theta))


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to a 3×3 matrix, det +1."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
