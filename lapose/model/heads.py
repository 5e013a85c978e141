"""NOCS decoders, the log-variance head, the conv-PnP and the size heads (GDR-Net / CDPN style)."""
from __future__ import annotations

import math

import torch
from torch import nn


def _conv_gn_act(cin: int, cout: int, groups: int, act: type[nn.Module] = nn.GELU) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.GroupNorm(groups, cout), act())


def stride2_trunk(cin: int, channels: int, groups: int) -> nn.Sequential:
    """Three (3×3 stride-2 conv, GroupNorm, ReLU): R×R maps → channels×R/8×R/8 (the conv-PnP's trunk)."""
    layers: list[nn.Module] = []
    for i in range(3):
        layers += [nn.Conv2d(cin if i == 0 else channels, channels, 3, stride=2, padding=1, bias=False),
                   nn.GroupNorm(groups, channels), nn.ReLU()]
    return nn.Sequential(*layers)


class UpsampleDecoder(nn.Module):
    """grid → out_res: (deconv ×2, convs) then (bilinear ×2, convs) per further doubling.

    With no doubling needed, a 3×3 conv adapts the channels instead of the deconv.
    """

    def __init__(self, cin: int, width: int, grid: int, out_res: int, convs_per_block: int, groups: int) -> None:
        super().__init__()
        n_up = int(round(math.log2(out_res / grid)))
        layers: list[nn.Module] = []
        if n_up == 0:
            layers += list(_conv_gn_act(cin, width, groups))
        for i in range(n_up):
            if i == 0:
                layers += [nn.ConvTranspose2d(cin, width, 3, stride=2, padding=1, output_padding=1, bias=False),
                           nn.GroupNorm(groups, width), nn.GELU()]
            else:
                layers.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True))
            for _ in range(convs_per_block):
                layers += list(_conv_gn_act(width, width, groups))
        self.features = nn.Sequential(*layers)
        self.out_channels = width
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.normal_(m.weight, std=0.001)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class NocsHead(nn.Module):
    """Feature map → μ, the NOCS coordinate map B×3×out×out (no activation; target in [-½, ½]).

    The official head also emits a mask logit that is never supervised or used; it is dropped.
    """

    def __init__(self, cin: int, width: int, grid: int, out_res: int, convs_per_block: int, groups: int) -> None:
        super().__init__()
        self.decoder = UpsampleDecoder(cin, width, grid, out_res, convs_per_block, groups)
        self.out_layer = nn.Conv2d(width, 3, 1)
        nn.init.normal_(self.out_layer.weight, std=0.01)
        nn.init.zeros_(self.out_layer.bias)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.out_layer(self.decoder(feat))


class VarianceHead(nn.Module):
    """Log-variance s = log σ² per pixel from [μ, C2D] and an upsampled backbone feature map.

    As in the official code one instance serves both streams (called once per stream) and the
    context features come from ConvNeXt.  The output is clamped to [log_var_min, log_var_max].
    """

    def __init__(self, feat_in: int, grid: int, out_res: int, width: int, groups: int,
                 log_var_min: float, log_var_max: float) -> None:
        super().__init__()
        self.upsample_head = UpsampleDecoder(feat_in, width, grid, out_res, 1, groups)
        self.conv1 = nn.Conv2d(5, width, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, width)
        self.conv2 = nn.Conv2d(2 * width, width, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, width)
        self.conv3 = nn.Conv2d(width, width, 3, padding=1, bias=False)
        self.norm3 = nn.GroupNorm(groups, width)
        self.conv4 = nn.Conv2d(width, 1, 3, padding=1, bias=False)
        self.log_var_min = float(log_var_min)
        self.log_var_max = float(log_var_max)

    def forward(self, mus: list[torch.Tensor], coord2d: torch.Tensor, feat: torch.Tensor) -> list[torch.Tensor]:
        """One log-variance map B×1×r×r per μ in ``mus``; the upsampled context is shared."""
        context = self.upsample_head(feat)
        out = []
        for mu in mus:
            x = torch.relu(self.norm1(self.conv1(torch.cat([mu, coord2d], dim=1))))
            x = torch.cat([x, context], dim=1)
            x = torch.relu(self.norm2(self.conv2(x)))
            x = torch.relu(self.norm3(self.conv3(x)))
            out.append(self.conv4(x).clamp(self.log_var_min, self.log_var_max))
        return out


class ConvPnP(nn.Module):
    """GDR-Net-style learned PnP Φ with LaPose's separate depth branch.

    Input B×C×R×R (channel order: μ_conv, μ_dino, C2D x, C2D y, s_conv·m, s_dino·m for the
    streams present); output allocentric rot6d B×6 and (δx, δy, δz) B×3.
    """

    def __init__(self, cin: int, out_res: int, channels: int, groups: int, fc: tuple[int, int],
                 delta_z_init: float = 0.0) -> None:
        super().__init__()
        self.features = stride2_trunk(cin, channels, groups)
        flat = channels * (out_res // 8) ** 2
        self.fc1, self.fc2 = nn.Linear(flat, fc[0]), nn.Linear(fc[0], fc[1])
        self.fc_r, self.fc_t = nn.Linear(fc[1], 6), nn.Linear(fc[1], 2)
        self.fc1_z, self.fc2_z = nn.Linear(flat, fc[0]), nn.Linear(fc[0], fc[1])
        self.fc_z = nn.Linear(fc[1], 1)
        self.act = nn.LeakyReLU(0.1)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.normal_(m.weight, std=0.001)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in (self.fc_r, self.fc_t):
            nn.init.normal_(m.weight, std=0.01)
        # Start δz at a typical value instead of 0: an untrained net then places objects in front
        # of the camera, and the ray rotation never sees t = 0 (see docs/method_decisions.md).
        nn.init.constant_(self.fc_z.bias, float(delta_z_init))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = self.features(x).flatten(1)
        h = self.act(self.fc2(self.act(self.fc1(flat))))
        hz = self.act(self.fc2_z(self.act(self.fc1_z(flat))))
        return self.fc_r(h), torch.cat([self.fc_t(h), self.fc_z(hz)], dim=1)


class SizeHead(nn.Module):
    """Global max-pooled stream features → Δsize (3,), added to the category mean by the network."""

    def __init__(self, cin: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cin, hidden)
        self.bn1 = nn.BatchNorm1d(hidden)
        self.drop = nn.Dropout(0.2)
        self.fc2 = nn.Linear(hidden, 3)
        for m in (self.fc1, self.fc2):
            nn.init.normal_(m.weight, std=0.001)
            nn.init.zeros_(m.bias)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        pooled = torch.cat([f.amax(dim=(2, 3)) for f in feats], dim=1)
        return self.fc2(self.drop(torch.relu(self.bn1(self.fc1(pooled)))))


class GeometrySizeHead(nn.Module):
    """PnP input maps B×C×R×R (μ, C2D, masked log σ²) → Δsize (3,), added to the category mean.

    Our variant for CPU-trained models (``size_head_features="geometry"``): a from-scratch
    backbone's globally max-pooled features carry little shape information (the official size
    head collapsed to the class mean, per-class correlation with the true size/d −0.15..0.16),
    while the NOCS maps span the object's extents in units of its diagonal, i.e. size/d itself.
    Three stride-2 convs keep where on the object each coordinate lies.  Δ is predicted per
    category (one 3-vector per class, the one of ``cat_index`` is used): the pooled head's single
    Δ for every class could not even learn the per-class offset of our shapes from the prior
    (mug z: prior 0.56, our mugs 0.41).
    """

    def __init__(self, cin: int, out_res: int, channels: int, groups: int, hidden: int,
                 num_categories: int) -> None:
        super().__init__()
        self.features = stride2_trunk(cin, channels, groups)
        self.fc1 = nn.Linear(channels * (out_res // 8) ** 2, hidden)
        self.num_categories = int(num_categories)
        self.fc2 = nn.Linear(hidden, 3 * self.num_categories)
        # Start at the category prior (Δ = 0) so a fine-tuned model's first poses are unchanged.
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, pnp_in: torch.Tensor, cat_index: torch.Tensor) -> torch.Tensor:
        """Δsize B×3 of each crop's own category (``cat_index`` B, 0-based)."""
        per_class = self.fc2(torch.relu(self.fc1(self.features(pnp_in).flatten(1))))
        per_class = per_class.view(-1, self.num_categories, 3)
        return per_class[torch.arange(per_class.shape[0], device=per_class.device), cat_index]
