"""The scale net: the only path from the scale-agnostic pose to metric scale.

Two MobileNetV3-small encoders (timm, random init or a local file) see the object crop and
the whole frame resized to a square; with the category one-hot and the tight box (w, h)
they regress a residual on the category mean diagonal ‖m̄‖: d̂ = ‖m̄‖ + residual (metres).
"""
from __future__ import annotations

import torch
from torch import nn

from lapose.categories import NUM_CATEGORIES, mean_size_table

from .config import ScaleNetConfig

#: Lower bound (metres) applied to a predicted box diagonal before it scales t/d and size/d:
#: an untrained or confused scale net can output d <= 0, which would flip or collapse the pose.
MIN_DIAGONAL_M = 0.01


class ScaleNet(nn.Module):
    """Inputs: ``crop`` B×3×S×S, ``full`` B×3×S×S (ImageNet-normalised), ``cat_index`` B
    (0-based), ``box_wh`` B×2 pixels.  Output: diagonal d B in metres."""

    def __init__(self, cfg: ScaleNetConfig, num_categories: int = NUM_CATEGORIES) -> None:
        super().__init__()
        import timm

        self.cfg = cfg
        self.num_categories = num_categories
        self.feat_encoder_bbox = timm.create_model(cfg.arch, pretrained=False, num_classes=0)
        self.feat_encoder_full = timm.create_model(cfg.arch, pretrained=False, num_classes=0)
        # The conv_head/classifier part of timm's MobileNetV3 is not used (features → avg pool).
        for enc in (self.feat_encoder_bbox, self.feat_encoder_full):
            enc.conv_head = nn.Identity()
            enc.norm_head = nn.Identity()
        feat = int(self.feat_encoder_bbox.num_features)
        self.drop = nn.Dropout(cfg.dropout)
        self.line1 = nn.Linear(2 * feat, cfg.hidden)
        self.line2 = nn.Linear(cfg.hidden + num_categories, cfg.feat_dim)
        self.line3 = nn.Linear(cfg.feat_dim + num_categories + 2, 1)
        table = torch.as_tensor(mean_size_table(normalised=False), dtype=torch.float32)
        self.register_buffer("mean_diagonals", table.norm(dim=1))

    def _encode(self, enc: nn.Module, x: torch.Tensor) -> torch.Tensor:
        return enc.forward_features(x).mean(dim=(2, 3))

    def forward(self, crop: torch.Tensor, full: torch.Tensor, cat_index: torch.Tensor,
                box_wh: torch.Tensor) -> torch.Tensor:
        s = self.cfg.img_size
        for name, x in (("crop", crop), ("full", full)):
            if x.ndim != 4 or tuple(x.shape[1:]) != (3, s, s):
                raise ValueError(f"scale net {name}: expected shape (B, 3, {s}, {s}), got {tuple(x.shape)}")
        if box_wh.ndim != 2 or box_wh.shape[1] != 2:
            raise ValueError(f"scale net box_wh: expected shape (B, 2) pixels, got {tuple(box_wh.shape)}")
        if int(cat_index.min()) < 0 or int(cat_index.max()) >= self.num_categories:
            raise ValueError(f"scale net cat_index: expected 0..{self.num_categories - 1}, got "
                             f"{sorted(set(cat_index.tolist()))}")
        onehot = nn.functional.one_hot(cat_index.long(), self.num_categories).to(crop.dtype)
        f = torch.cat([self.drop(self._encode(self.feat_encoder_bbox, crop)),
                       self.drop(self._encode(self.feat_encoder_full, full))], dim=1)
        h = torch.relu(self.line1(f))
        h = torch.relu(self.line2(torch.cat([h, onehot], dim=1)))
        residual = self.line3(torch.cat([h, onehot, box_wh / self.cfg.box_wh_divisor], dim=1))[:, 0]
        return residual + self.mean_diagonals[cat_index]
