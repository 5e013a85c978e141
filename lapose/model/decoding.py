"""Pose representation ↔ pose: pure, batched, differentiable torch functions.

Conventions (shared with :mod:`lapose.geometry`): OpenCV camera frame, pixel centres at
integers, rotation object → camera, rot6d x-first (columns x, y of the matrix).

Network targets of one instance with egocentric rotation R, translation t (metres), box
diagonal d, crop centre c (px), crop side S (px), tight box size (w, h) (px), intrinsics K and
output resolution r (the NOCS-map side):

* rotation: allocentric rot6d of ``R_allo = Rot(ẑ → t/|t|)ᵀ · R``;
* δx = (o_x − c_x)/w, δy = (o_y − c_y)/h with (o_x, o_y) the projection of t;
* δz = (t_z/d)·S/r  (``t_z/d`` is the scale-agnostic depth; metric mode drops the /d).

These follow the official code (S is the padded crop size, r = 64 in the paper preset); see
docs/method_decisions.md for the difference to the paper's equation.
"""
from __future__ import annotations

import torch

_EPS = 1e-8


def _normalize(v: torch.Tensor, eps: float = _EPS) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """(..., 6) → (..., 3, 3), x-first Gram–Schmidt; columns (x, y, z). Mirrors the numpy version."""
    a, b = rot6d[..., :3], rot6d[..., 3:6]
    x = _normalize(a)
    z = _normalize(torch.cross(x, b, dim=-1))
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 6): first two columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def ray_rotation(t: torch.Tensor) -> torch.Tensor:
    """(..., 3) → (..., 3, 3): the rotation about ẑ×r taking the optical axis ẑ onto r = t/|t|.

    Written as ``I + [v]× + [v]×²/(1 + c)`` with v = ẑ×r, c = r_z, which is smooth everywhere
    except for t pointing straight backwards (c = −1, not a visible object).
    """
    r = _normalize(t)
    zero = torch.zeros_like(r[..., 0])
    vx, vy = -r[..., 1], r[..., 0]  # ẑ × r = (−r_y, r_x, 0)
    cross = torch.stack([torch.stack([zero, zero, vy], -1),
                         torch.stack([zero, zero, -vx], -1),
                         torch.stack([-vy, vx, zero], -1)], -2)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(cross.shape)
    factor = 1.0 / (1.0 + r[..., 2]).clamp_min(1e-6)
    return eye + cross + (cross @ cross) * factor[..., None, None]


def allocentric_to_egocentric(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R_ego = Rot(ẑ → t/|t|)·R_allo``; only the direction of t matters (t_norm works)."""
    return ray_rotation(t) @ R_allo


def egocentric_to_allocentric(R_ego: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`allocentric_to_egocentric`."""
    return ray_rotation(t).transpose(-1, -2) @ R_ego


def _check_batch(**tensors: torch.Tensor) -> None:
    expected = {"crop_center": (2,), "crop_size": (), "box_wh": (2,), "K": (3, 3), "delta_t": (3,), "t": (3,),
                "rot6d": (6,), "R": (3, 3)}
    batch = None
    for name, value in tensors.items():
        tail = expected[name]
        if value.ndim != 1 + len(tail) or tuple(value.shape[1:]) != tail:
            raise ValueError(f"{name}: expected shape (B{''.join(', ' + str(s) for s in tail)}), "
                             f"got {tuple(value.shape)}")
        if batch is None:
            batch = value.shape[0]
        elif value.shape[0] != batch:
            raise ValueError(f"{name}: batch size {value.shape[0]} differs from {batch}")


def decode_translation(delta_t: torch.Tensor, crop_center: torch.Tensor, crop_size: torch.Tensor,
                       box_wh: torch.Tensor, K: torch.Tensor, out_res: int) -> torch.Tensor:
    """(δx, δy, δz) → t_norm = t/d (B, 3), OpenCV camera frame (metric t in metric mode).

    ``crop_center`` (B, 2) px, ``crop_size`` (B,) px, ``box_wh`` (B, 2) px, ``K`` (B, 3, 3).
    """
    _check_batch(delta_t=delta_t, crop_center=crop_center, crop_size=crop_size, box_wh=box_wh, K=K)
    o = delta_t[:, :2] * box_wh + crop_center
    z = delta_t[:, 2] * out_res / crop_size
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    return torch.stack([z * (o[:, 0] - cx) / fx, z * (o[:, 1] - cy) / fy, z], dim=-1)


def encode_translation(t: torch.Tensor, crop_center: torch.Tensor, crop_size: torch.Tensor,
                       box_wh: torch.Tensor, K: torch.Tensor, out_res: int) -> torch.Tensor:
    """Inverse of :func:`decode_translation`: t_norm (B, 3) → (δx, δy, δz) (B, 3)."""
    _check_batch(t=t, crop_center=crop_center, crop_size=crop_size, box_wh=box_wh, K=K)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    o = torch.stack([fx * t[:, 0] / t[:, 2] + cx, fy * t[:, 1] / t[:, 2] + cy], dim=-1)
    delta_xy = (o - crop_center) / box_wh
    delta_z = t[:, 2] * crop_size / out_res
    return torch.cat([delta_xy, delta_z[:, None]], dim=-1)


def decode_pose(rot6d: torch.Tensor, delta_t: torch.Tensor, crop_center: torch.Tensor, crop_size: torch.Tensor,
                box_wh: torch.Tensor, K: torch.Tensor, out_res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Network pose outputs → (R_ego (B, 3, 3), t_norm (B, 3)); differentiable."""
    _check_batch(rot6d=rot6d)
    t_norm = decode_translation(delta_t, crop_center, crop_size, box_wh, K, out_res)
    return allocentric_to_egocentric(rot6d_to_matrix(rot6d), t_norm), t_norm


def encode_pose(R: torch.Tensor, t: torch.Tensor, crop_center: torch.Tensor, crop_size: torch.Tensor,
                box_wh: torch.Tensor, K: torch.Tensor, out_res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(R_ego, t_norm) → network targets (allocentric rot6d (B, 6), (δx, δy, δz) (B, 3))."""
    _check_batch(R=R, t=t)
    delta_t = encode_translation(t, crop_center, crop_size, box_wh, K, out_res)
    return matrix_to_rot6d(egocentric_to_allocentric(R, t)), delta_t


def normalise_size(size: torch.Tensor) -> torch.Tensor:
    """Extents (B, 3) → unit-diagonal extents s_norm (the test-time rule of the official code)."""
    return _normalize(size)


def to_metric(t_norm: torch.Tensor, s_norm: torch.Tensor, diagonal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale-agnostic pose × diagonal d (B,) metres → (t metres (B, 3), size metres (B, 3))."""
    d = diagonal.reshape(-1, 1)
    return t_norm * d, s_norm * d
