"""How well the predicted NOCS maps μ match the ground truth, per instance and channel.

The learned PnP can get a pose from the mask and variance channels alone, so the pose metrics
do not say whether the NOCS head learned object coordinates.  This measures it directly, with
two references for each crop:

- ``zero``: the error of predicting the cube's centre (μ = 0) everywhere — a head that learned
  nothing scores about this;
- ``truth_at_predicted_rotation``: the true NOCS map turned by the network's own rotation error
  (R_pred⁻¹·R_true·x), i.e. the map that would agree with the pose the PnP decoded.  A μ error
  well above it means the pose does not come from μ.

Errors are the mean |μ − x| per channel (NOCS units: the cube spans [−½, ½]) over the instance's
visible mask, with the symmetric classes' ground truth turned to the predicted rotation about
their axis first, as the training loss does (:mod:`lapose.losses.symmetry`).
"""
from __future__ import annotations

import torch

from lapose.losses.symmetry import closest_symmetric_rotation, rotate_nocs
from lapose.model.decoding import decode_pose


def masked_channel_error(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, 3) mean |prediction − target| per channel over ``mask`` (B, 1, r, r); 0 for an empty mask."""
    area = mask.sum(dim=(2, 3)).clamp(min=1.0)
    return ((prediction - target).abs() * mask).sum(dim=(2, 3)) / area


@torch.no_grad()
def nocs_map_errors(outputs: dict[str, torch.Tensor], batch: dict, out_res: int,
                    symmetry_steps: int = 360) -> dict[str, torch.Tensor]:
    """Per-instance (B, 3) μ errors of every stream present (``"mu_conv"``, ``"mu_dino"``) and of the
    two references ``"zero"`` and ``"truth_at_predicted_rotation"`` (see the module docstring).

    ``outputs`` are the network's (``rot6d``, ``delta_t``, ``mu_*``); ``batch`` a collated batch
    (:func:`lapose.data.dataset.collate`) with ``nocs``, ``mask_gt``, ``R``, ``symmetric`` and the crop
    geometry.
    """
    R_pred, _ = decode_pose(outputs["rot6d"].float(), outputs["delta_t"].float(), batch["crop_center"],
                            batch["crop_size"], batch["box_wh"], batch["K"], out_res)
    R_true, R_k = closest_symmetric_rotation(batch["R"], R_pred, batch["symmetric"], symmetry_steps)
    truth = rotate_nocs(batch["nocs"], R_k)
    mask = batch["mask_gt"]
    errors = {key: masked_channel_error(outputs[key].float(), truth, mask)
              for key in ("mu_conv", "mu_dino") if outputs.get(key) is not None}
    errors["zero"] = masked_channel_error(torch.zeros_like(truth), truth, mask)
    turn = R_pred.transpose(1, 2) @ R_true      # object frame of the truth -> the one R_pred implies
    errors["truth_at_predicted_rotation"] = masked_channel_error(torch.einsum("bij,bjhw->bihw", turn, truth), truth,
                                                                 mask)
    return errors
