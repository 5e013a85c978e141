"""Pose losses on decoded poses (L1, means over entries as in the official code)."""
from __future__ import annotations

import torch


def rotation_loss(R_pred: torch.Tensor, R_target: torch.Tensor) -> torch.Tensor:
    """L1 over the 9 matrix entries, mean over the batch."""
    return (R_pred - R_target).abs().mean()


def translation_loss(t_pred: torch.Tensor, t_target: torch.Tensor) -> torch.Tensor:
    """L1 on the (normalised) translation t/d, mean of 3·B entries."""
    return (t_pred - t_target).abs().mean()


def size_loss(size_pred: torch.Tensor, size_target: torch.Tensor) -> torch.Tensor:
    """L1 on the (normalised) size, mean of 3·B entries."""
    return (size_pred - size_target).abs().mean()


def point_matching_loss(R_pred: torch.Tensor, R_target: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """L1 between R_pred·P and R_target·P over model points P (B, N, 3); no translation term."""
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != R_pred.shape[0]:
        raise ValueError(f"points must be (B, N, 3) with B={R_pred.shape[0]}, got {tuple(points.shape)}")
    return (points @ R_pred.transpose(1, 2) - points @ R_target.transpose(1, 2)).abs().mean()


def box_points(size: torch.Tensor) -> torch.Tensor:
    """(B, 8, 3) corners of boxes with extents ``size`` (B, 3) — model points when none are given."""
    signs = torch.tensor([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)],
                         dtype=size.dtype, device=size.device)
    return 0.5 * signs[None] * size[:, None, :]
