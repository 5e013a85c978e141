"""The LaPose network: two streams → Laplacian mixture of NOCS maps → conv-PnP + size head."""
from __future__ import annotations

import logging
import math
import os

import torch
from torch import nn

from lapose.categories import NUM_CATEGORIES, mean_size_table

from .config import ModelConfig, preset
from .heads import ConvPnP, GeometrySizeHead, NocsHead, SizeHead, VarianceHead
from .streams import ConvStream, DinoStream

logger = logging.getLogger("lapose.model")

#: δz·r for a typical object (f ≈ 600 px, crop = 1.5 × the object's image size): δz ≈ 1.2·f/r.
#: Only the initial bias of the depth output; training moves it freely.
TYPICAL_DELTA_Z_PX = 700.0


class LaPoseNet(nn.Module):
    """Category-level scale-agnostic 9DoF pose network (LaPose, ECCV 2024).

    Inputs of :meth:`forward` (B objects; sides from the config, e.g. paper: 256, 448, 64):

    * ``rgb_conv`` B×3×Sc×Sc and ``rgb_dino`` B×3×Sd×Sd — ImageNet-normalised crops
      (either may be None when its stream is switched off);
    * ``coord2d`` B×2×r×r — full-image-normalised pixel coordinates (x, y) in [−1, 1];
    * ``mask`` B×1×r×r — the instance mask in the crop (0/1), multiplies the log-variances;
    * ``cat_index`` B — 0-based category index (``lapose.categories``).

    Output dict: ``mu_conv``/``mu_dino`` B×3×r×r, ``log_var_conv``/``log_var_dino`` B×1×r×r
    (s = log σ², present when the variance model is on), ``rot6d`` B×6 (allocentric),
    ``delta_t`` B×3 (δx, δy, δz), ``delta_size`` B×3 and ``size`` B×3 (= Δ + category prior:
    unit-diagonal in SAP mode, metres otherwise).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        h, r = config.heads, config.out_res
        self.backbone = ConvStream(config.conv) if config.uses_conv else None
        self.extractor = DinoStream(config.dino) if config.uses_dino else None
        if self.backbone is not None:
            self.xyz_head = NocsHead(self.backbone.out_channels, h.conv_xyz_width, config.conv_grid, r,
                                     h.conv_xyz_convs, h.xyz_groups)
        if self.extractor is not None:
            self.dino_xyz_head = NocsHead(self.extractor.out_channels, h.dino_xyz_width, config.dino.grid, r,
                                          h.dino_xyz_convs, h.xyz_groups)
        if config.has_variance:
            # Context features: ConvNeXt as in the official code; DINO when there is no conv stream.
            ctx_ch, ctx_grid = ((self.backbone.out_channels, config.conv_grid) if self.backbone is not None
                                else (self.extractor.out_channels, config.dino.grid))
            self.variance_head = VarianceHead(ctx_ch, ctx_grid, r, h.var_width, h.var_groups, h.log_var_min,
                                              h.log_var_max)
        self.pnp_net = ConvPnP(config.pnp_in_channels, r, h.pnp_channels, h.pnp_groups, tuple(h.pnp_fc),
                               delta_z_init=TYPICAL_DELTA_Z_PX / r)
        if config.size_head_features == "geometry":
            # Half the PnP trunk's width: the head reads the same maps for a box shape, not a pose.
            width = max(h.pnp_channels // 2, 1)
            self.size_head = GeometrySizeHead(config.pnp_in_channels, r, width, math.gcd(h.pnp_groups, width),
                                              h.size_hidden, config.num_categories)
        else:
            size_in = 0
            if self.backbone is not None:
                size_in += self.backbone.out_channels
            if self.extractor is not None and (config.size_head_features == "both" or self.backbone is None):
                size_in += self.extractor.out_channels
            self.size_head = SizeHead(size_in, h.size_hidden)
        table = torch.as_tensor(mean_size_table(normalised=False), dtype=torch.float32)
        if table.shape[0] != config.num_categories:
            raise ValueError(f"config.num_categories={config.num_categories} but the category table has "
                             f"{table.shape[0]} rows")
        #: Category mean extents in metres (6, 3), saved with the model.
        self.register_buffer("mean_sizes", table)
        #: Depth calibration applied at inference (:mod:`lapose.model.calibration`): factors on t/d per
        #: category and confidence bin (C, B), and the bins' inner confidence edges (C, B − 1).  One bin of
        #: factor 1 unless a calibrated checkpoint is loaded; not in the state dict (the checkpoint stores
        #: the calibration beside it, and training never uses it).
        self.register_buffer("depth_scale", torch.ones(config.num_categories, 1), persistent=False)
        self.register_buffer("depth_edges", torch.zeros(config.num_categories, 0), persistent=False)

    # -- weights --------------------------------------------------------------------------
    def load_backbone_weights(self, dino: str | os.PathLike | None = None,
                              conv: str | os.PathLike | None = None, announce: bool = True) -> None:
        """Load local pretrained stream weights; DINOv2 is frozen when given.

        With ``announce`` a single log line says which stream is trained from scratch.
        """
        if dino is not None:
            if self.extractor is None:
                raise ValueError("DINOv2 weights given but the model has no DINO stream (streams='conv')")
            self.extractor.load_weights(dino, freeze=True)
        if conv is not None:
            if self.backbone is None:
                raise ValueError("ConvNeXt weights given but the model has no conv stream (streams='dino')")
            self.backbone.load_weights(conv)
        if announce:
            scratch = []
            if self.extractor is not None and dino is None:
                scratch.append("the DINOv2 stream has no pretrained weights and is trained from scratch "
                               "(the paper freezes pretrained DINOv2)")
            if self.backbone is not None and conv is None:
                scratch.append("the ConvNeXt stream starts from random weights")
            if scratch:
                logger.warning("LaPose model (preset %s): %s.", self.config.preset, "; ".join(scratch))

    @property
    def frozen_streams(self) -> list[str]:
        return ["dino"] if self.extractor is not None and self.extractor.frozen else []

    # -- input checking ----------------------------------------------------------------------
    def example_inputs(self, batch: int = 1, device: str | torch.device = "cpu") -> dict[str, torch.Tensor | None]:
        """Random inputs of the right shapes (for benchmarks, FLOP counting and tests)."""
        c, r = self.config, self.config.out_res
        gen = torch.Generator().manual_seed(0)
        out: dict[str, torch.Tensor | None] = {
            "rgb_conv": torch.randn(batch, 3, c.conv.img_size, c.conv.img_size, generator=gen) if c.uses_conv else None,
            "rgb_dino": torch.randn(batch, 3, c.dino.img_size, c.dino.img_size, generator=gen) if c.uses_dino else None,
            "coord2d": torch.rand(batch, 2, r, r, generator=gen) * 2 - 1,
            "mask": (torch.rand(batch, 1, r, r, generator=gen) > 0.3).float(),
            "cat_index": torch.arange(batch) % NUM_CATEGORIES,
        }
        return {k: (v.to(device) if v is not None else None) for k, v in out.items()}

    def _check(self, name: str, x: torch.Tensor | None, channels: int, side: int, batch: int | None) -> int:
        preset = self.config.preset
        if x is None:
            raise ValueError(f"{name}: expected a (B, {channels}, {side}, {side}) tensor for preset {preset!r}, "
                             "got None")
        if not torch.is_tensor(x) or not x.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point tensor, got {getattr(x, 'dtype', type(x))}")
        if x.ndim != 4 or x.shape[1] != channels or x.shape[2] != side or x.shape[3] != side:
            raise ValueError(f"{name}: expected shape (B, {channels}, {side}, {side}) for preset {preset!r}, "
                             f"got {tuple(x.shape)}")
        if batch is not None and x.shape[0] != batch:
            raise ValueError(f"{name}: batch size {x.shape[0]} differs from the other inputs ({batch})")
        return int(x.shape[0])

    # -- forward --------------------------------------------------------------------------
    def forward(self, rgb_conv: torch.Tensor | None, rgb_dino: torch.Tensor | None, coord2d: torch.Tensor,
                mask: torch.Tensor, cat_index: torch.Tensor) -> dict[str, torch.Tensor]:
        c, r = self.config, self.config.out_res
        batch = self._check("coord2d", coord2d, 2, r, None)
        self._check("mask", mask, 1, r, batch)
        if c.uses_conv:
            self._check("rgb_conv", rgb_conv, 3, c.conv.img_size, batch)
        if c.uses_dino:
            self._check("rgb_dino", rgb_dino, 3, c.dino.img_size, batch)
        if not torch.is_tensor(cat_index) or cat_index.dtype not in (torch.int64, torch.int32) \
                or cat_index.shape != (batch,):
            raise ValueError(f"cat_index: expected an integer tensor of shape ({batch},) with 0-based category "
                             f"indices, got {getattr(cat_index, 'dtype', type(cat_index))} "
                             f"{tuple(getattr(cat_index, 'shape', ()))}")
        if batch and (int(cat_index.min()) < 0 or int(cat_index.max()) >= c.num_categories):
            raise ValueError(f"cat_index: expected 0-based category indices in 0..{c.num_categories - 1}, got "
                             f"{sorted(set(cat_index.tolist()))}")

        out: dict[str, torch.Tensor] = {}
        feats: dict[str, torch.Tensor] = {}
        if self.backbone is not None:
            feats["conv"] = self.backbone(rgb_conv)
            out["mu_conv"] = self.xyz_head(feats["conv"])
        if self.extractor is not None:
            feats["dino"] = self.extractor(rgb_dino)
            out["mu_dino"] = self.dino_xyz_head(feats["dino"])
        streams = [s for s in ("conv", "dino") if f"mu_{s}" in out]

        if c.has_variance:
            log_vars = self.variance_head([out[f"mu_{s}"] for s in streams], coord2d,
                                          feats["conv"] if "conv" in feats else feats["dino"])
            for s, log_var in zip(streams, log_vars):
                out[f"log_var_{s}"] = log_var

        mean = self.mean_sizes[cat_index]
        prior = mean / mean.norm(dim=1, keepdim=True) if c.scale_agnostic else mean
        if c.size_head_features != "geometry":
            size_feats = [feats["conv"]] if c.size_head_features == "conv" and "conv" in feats else \
                [feats[s] for s in streams]
            out["delta_size"] = self.size_head(size_feats)
            out["size"] = out["delta_size"] + prior

        mus = [out[f"mu_{s}"] for s in streams]
        if not c.scale_agnostic:
            # Ablation B: metric NOCS (scaled by the predicted metric diagonal) into the PnP.
            scale = out["size"].norm(dim=1).reshape(-1, 1, 1, 1)
            mus = [m * scale for m in mus]
        pnp_in = mus + [coord2d]
        if c.variance_to_pnp:
            pnp_in += [out[f"log_var_{s}"] * mask for s in streams]
        pnp_in = torch.cat(pnp_in, dim=1)
        if c.size_head_features == "geometry":
            out["delta_size"] = self.size_head(pnp_in, cat_index)
            out["size"] = out["delta_size"] + prior
        out["rot6d"], out["delta_t"] = self.pnp_net(pnp_in)
        return out


def build_model(config: ModelConfig | str, dino_weights: str | os.PathLike | None = None,
                conv_weights: str | os.PathLike | None = None, announce: bool = True) -> LaPoseNet:
    """Build the network of ``config`` (a :class:`ModelConfig` or a preset name), optionally with
    local pretrained stream weights (DINOv2 is then frozen).  Never downloads anything."""
    cfg = preset(config) if isinstance(config, str) else config
    model = LaPoseNet(cfg)
    model.load_backbone_weights(dino=dino_weights, conv=conv_weights, announce=announce)
    return model
