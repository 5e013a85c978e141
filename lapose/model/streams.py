"""The two feature streams: specialised (ConvNeXt) and generalised (DINOv2-architecture ViT).

Both are built with ``pretrained=False`` — weights only ever come from local files
(:meth:`ConvStream.load_weights`, :meth:`DinoStream.load_weights`).
"""
from __future__ import annotations

import os

import torch
from torch import nn

from .config import ConvStreamConfig, DinoStreamConfig
from .weights import convert_convnext_state, convert_dinov2_state, load_checked, read_state_dict


class ConvStream(nn.Module):
    """timm ConvNeXt, stage-4 output (stride 32): B×3×S×S → B×C×S/32×S/32."""

    def __init__(self, cfg: ConvStreamConfig) -> None:
        super().__init__()
        import timm

        kwargs = {}
        if cfg.dims is not None:
            kwargs["dims"] = tuple(cfg.dims)
        if cfg.depths is not None:
            kwargs["depths"] = tuple(cfg.depths)
        self.cfg = cfg
        self.body = timm.create_model(cfg.arch, pretrained=False, features_only=True, out_indices=(3,),
                                      in_chans=3, **kwargs)
        self.out_channels: int = int(self.body.feature_info.channels()[-1])

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.body(rgb)[-1]

    def load_weights(self, path: str | os.PathLike) -> None:
        """Load timm ConvNeXt weights (classifier or ``features_only`` names) from a local file."""
        state = convert_convnext_state(read_state_dict(path))
        load_checked(self.body, state, what=f"ConvNeXt ({self.cfg.arch})", path=os.fspath(path),
                     ignored=[r"head\..*", r"norm_pre\..*"],
                     hint=f"expected timm '{self.cfg.arch}' weights (dims={self.cfg.dims or 'timm default'})")


class DinoStream(nn.Module):
    """DINOv2-architecture ViT (timm): last block's patch tokens *before* the final norm.

    B×3×S×S → B×D×S/14×S/14.  When :attr:`frozen` (pretrained weights loaded) it always runs in
    eval mode under ``no_grad`` and its parameters do not require gradients, as in the paper.
    """

    def __init__(self, cfg: DinoStreamConfig) -> None:
        super().__init__()
        from timm.models.vision_transformer import VisionTransformer

        self.cfg = cfg
        # final_norm=False: LaPose reads the last block's tokens before DINOv2's final LayerNorm,
        # so that norm would be an unused parameter.
        self.vit = VisionTransformer(img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=cfg.embed_dim,
                                     depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
                                     init_values=cfg.init_values, num_classes=0, global_pool="",
                                     final_norm=False, class_token=True)
        self.out_channels: int = cfg.embed_dim
        self.frozen = False

    def freeze(self) -> None:
        self.frozen = True
        for p in self.vit.parameters():
            p.requires_grad_(False)
        self.vit.eval()

    def train(self, mode: bool = True) -> "DinoStream":
        super().train(mode)
        if self.frozen:
            self.vit.eval()
        return self

    def _tokens(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.vit.forward_intermediates(rgb, indices=1, norm=False, output_fmt="NCHW",
                                              intermediates_only=True)[0]

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        if self.frozen:
            with torch.no_grad():
                return self._tokens(rgb)
        return self._tokens(rgb)

    def load_weights(self, path: str | os.PathLike, freeze: bool = True) -> None:
        """Load DINOv2 weights (official release or timm format) from a local file; freeze by default."""
        state = convert_dinov2_state(read_state_dict(path), self.cfg.grid)
        c = self.cfg
        load_checked(self.vit, state, what="DINOv2", path=os.fspath(path),
                     ignored=[r"norm\.(weight|bias)", r"head\..*", r"fc_norm\..*"],
                     hint=(f"expected a ViT/{c.patch_size} with embed_dim={c.embed_dim}, depth={c.depth} "
                           "in DINOv2 release or timm format (no register tokens)"))
        if freeze:
            self.freeze()
