"""The LaPose training objective: pose losses + weighted NOCS uncertainty losses per stream."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from lapose.model.config import ModelConfig
from lapose.model.decoding import decode_pose

from .nocs import gaussian_nocs_loss, laplace_nocs_loss, plain_nocs_loss
from .pose import box_points, point_matching_loss, rotation_loss, size_loss, translation_loss
from .symmetry import closest_symmetric_rotation, rotate_nocs


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms (paper: λ_pose = 1 on every pose term, λ_3D = 0.1, λ1 = λ2 = 15)."""

    rotation: float = 1.0
    translation: float = 1.0
    size: float = 1.0
    point_matching: float = 1.0
    coord: float = 0.1
    balance: float = 15.0
    symmetry_steps: int = 360


@dataclass
class PoseTargets:
    """Ground truth of a batch of B crops (all tensors on the model's device).

    ``nocs`` (B, 3, r, r) NOCS in [−½, ½] (0 outside the object); ``mask`` (B, 1, r, r) the clean
    visible mask M_vis; ``R`` (B, 3, 3) egocentric rotation; ``t`` (B, 3) = t/d in SAP mode
    (metres in metric mode); ``size`` (B, 3) = size/d (metres in metric mode); ``symmetric`` (B,)
    bool (bottle/bowl/can, mug without visible handle); crop geometry ``crop_center`` (B, 2) px,
    ``crop_size`` (B,) px, ``box_wh`` (B, 2) px, ``K`` (B, 3, 3); ``points`` (B, N, 3) model points
    in the NOCS frame (the 8 GT box corners when None).
    """

    nocs: torch.Tensor
    mask: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    size: torch.Tensor
    symmetric: torch.Tensor
    crop_center: torch.Tensor
    crop_size: torch.Tensor
    box_wh: torch.Tensor
    K: torch.Tensor
    points: torch.Tensor | None = None


def lapose_loss(outputs: dict[str, torch.Tensor], targets: PoseTargets, config: ModelConfig,
                weights: LossWeights = LossWeights()) -> dict[str, torch.Tensor]:
    """All loss terms and their weighted sum ``"total"`` for the network outputs of a batch.

    Also returns the decoded ``R`` and ``t`` (detached) for logging.
    """
    R_pred, t_pred = decode_pose(outputs["rot6d"], outputs["delta_t"], targets.crop_center, targets.crop_size,
                                 targets.box_wh, targets.K, config.out_res)
    R_target, R_k = closest_symmetric_rotation(targets.R, R_pred, targets.symmetric, weights.symmetry_steps)
    nocs_target = rotate_nocs(targets.nocs, R_k) * targets.mask
    points = targets.points if targets.points is not None else box_points(targets.size / targets.size.norm(
        dim=1, keepdim=True))
    terms: dict[str, torch.Tensor] = {
        "rotation": rotation_loss(R_pred, R_target),
        "translation": translation_loss(t_pred, targets.t),
        "size": size_loss(outputs["size"], targets.size),
        "point_matching": point_matching_loss(R_pred, R_target, points),
    }
    total = (weights.rotation * terms["rotation"] + weights.translation * terms["translation"]
             + weights.size * terms["size"] + weights.point_matching * terms["point_matching"])
    for stream in ("conv", "dino"):
        mu = outputs.get(f"mu_{stream}")
        if mu is None:
            continue
        mu = mu * targets.mask
        log_var = outputs.get(f"log_var_{stream}")
        if config.variance == "laplace":
            term = laplace_nocs_loss(mu, log_var, nocs_target, targets.mask, weights.balance)
        elif config.variance == "gaussian":
            term = gaussian_nocs_loss(mu, log_var, nocs_target, targets.mask)
        else:
            term = plain_nocs_loss(mu, nocs_target, targets.mask)
        terms[f"coord_{stream}"] = term
        total = total + weights.coord * term
    terms["total"] = total
    terms["R"] = R_pred.detach()
    terms["t"] = t_pred.detach()
    return terms
