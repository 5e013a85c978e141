"""Symmetric objects: closest y-rotated ground truth and the matching NOCS targets.

For a y-symmetric object (bottle, bowl, can; a mug whose handle is not visible) every
``R_gt·R_y(θ)`` is an equally valid ground truth.  As in the official code the target is the
one of 360 one-degree steps closest (geodesic angle) to the current prediction, chosen without
gradient, and the NOCS target is rotated consistently: x' = R_kᵀ x.
"""
from __future__ import annotations

import math

import torch

from lapose.categories import CATEGORIES, is_symmetric


def y_rotations(steps: int = 360, dtype: torch.dtype = torch.float32,
                device: torch.device | str = "cpu") -> torch.Tensor:
    """(steps, 3, 3) rotations about y by 360°·k/steps."""
    ang = torch.arange(steps, dtype=torch.float64) * (2 * math.pi / steps)
    c, s = torch.cos(ang), torch.sin(ang)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    R = torch.stack([torch.stack([c, zero, s], -1), torch.stack([zero, one, zero], -1),
                     torch.stack([-s, zero, c], -1)], -2)
    return R.to(dtype=dtype, device=device)


@torch.no_grad()
def closest_symmetric_rotation(R_gt: torch.Tensor, R_pred: torch.Tensor, symmetric: torch.Tensor,
                               steps: int = 360) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample, the target rotation and the y-rotation R_k used (identity when not symmetric).

    ``R_gt``, ``R_pred`` (B, 3, 3); ``symmetric`` (B,) bool.  Returns (R_target (B, 3, 3),
    R_k (B, 3, 3)) with ``R_target = R_gt·R_k``.
    """
    if R_gt.shape != R_pred.shape or R_gt.shape[1:] != (3, 3):
        raise ValueError(f"R_gt and R_pred must be (B, 3, 3), got {tuple(R_gt.shape)} and {tuple(R_pred.shape)}")
    ry = y_rotations(steps, R_gt.dtype, R_gt.device)                     # (K, 3, 3)
    cands = R_gt[:, None] @ ry[None]                                     # (B, K, 3, 3)
    # trace(Cᵀ P) is monotone in the geodesic angle between C and P.
    score = (cands * R_pred.detach()[:, None]).sum(dim=(-1, -2))          # (B, K)
    best = score.argmax(dim=1)
    R_k = ry[best]
    eye = torch.eye(3, dtype=R_gt.dtype, device=R_gt.device).expand_as(R_k)
    sym = symmetric.to(torch.bool).reshape(-1, 1, 1)
    R_k = torch.where(sym, R_k, eye)
    return R_gt @ R_k, R_k


def rotate_nocs(nocs: torch.Tensor, R_k: torch.Tensor) -> torch.Tensor:
    """NOCS map (B, 3, H, W) → R_kᵀ·x per pixel (the ground truth in the symmetry-chosen frame)."""
    return torch.einsum("bji,bjhw->bihw", R_k, nocs)


def symmetry_flags(cat_index: torch.Tensor, handle_visible: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) bool: which samples are y-symmetric (0-based ``cat_index``; mugs only without a visible handle).

    ``handle_visible`` (B,) bool defaults to all True (CAMERA mugs are always asymmetric).
    """
    visible = handle_visible.tolist() if handle_visible is not None else [True] * len(cat_index)
    flags = [is_symmetric(CATEGORIES[int(c)], bool(v)) for c, v in zip(cat_index.tolist(), visible)]
    return torch.tensor(flags, dtype=torch.bool, device=cat_index.device)
