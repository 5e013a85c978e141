"""Typed configuration of the LaPose network and its presets.

Three presets share one structure and differ only in widths and resolutions:

* ``paper`` — the published model: ConvNeXt-B at 256², DINOv2 ViT-S/14 at 448² (32² patches),
  NOCS maps / PnP input at 64².
* ``small`` — trainable on 2 CPU cores: timm ``convnext_atto`` at 128², a DINOv2-architecture
  ViT/14 (dim 192, depth 4) at 224² (16² patches), maps at 32²; checkpoint < 30 MB.
* ``tiny`` — for tests: a batch of 4 runs forward in well under a second on a CPU.

Ablation switches (paper Table "ablation", rows A–G) are fields of :class:`ModelConfig`;
:func:`ablation_config` returns the configuration of one row.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

Streams = Literal["both", "conv", "dino"]
VarianceModel = Literal["laplace", "gaussian", "none"]
SizeHeadFeatures = Literal["both", "conv", "geometry"]
#: The values of :attr:`ModelConfig.size_head_features` (one list for the config, trainer and CLI).
SIZE_HEAD_FEATURES: tuple[str, ...] = ("both", "conv", "geometry")


@dataclass(frozen=True)
class ConvStreamConfig:
    """Specialised stream: a timm ConvNeXt, stage-4 features (stride 32)."""

    arch: str = "convnext_base"
    img_size: int = 256
    #: Override timm's widths/depths (None keeps the named architecture's own).
    dims: tuple[int, ...] | None = None
    depths: tuple[int, ...] | None = None


@dataclass(frozen=True)
class DinoStreamConfig:
    """Generalised stream: DINOv2-architecture ViT (timm), last-block pre-norm patch tokens."""

    img_size: int = 448
    patch_size: int = 14
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    #: LayerScale init (DINOv2 hub models use 1.0; a loaded file overrides the values anyway).
    init_values: float = 1.0

    @property
    def grid(self) -> int:
        """Side of the patch grid (448/14 = 32)."""
        return self.img_size // self.patch_size


@dataclass(frozen=True)
class HeadConfig:
    """Widths of the decoders, the variance head, the PnP and the size head."""

    #: Conv-stream NOCS decoder: channel width, GroupNorm groups, convs per upsampling block.
    conv_xyz_width: int = 256
    conv_xyz_convs: int = 2
    #: DINO-stream NOCS decoder (one deconv, then this many convs).
    dino_xyz_width: int = 256
    dino_xyz_convs: int = 6
    xyz_groups: int = 32
    #: Variance (log σ²) head width and GroupNorm groups.
    var_width: int = 128
    var_groups: int = 32
    #: Conv-PnP: trunk channels, GroupNorm groups, MLP widths (fc1, fc2) of both branches.
    pnp_channels: int = 128
    pnp_groups: int = 32
    pnp_fc: tuple[int, int] = (1024, 256)
    #: Size head hidden width.
    size_hidden: int = 128
    #: Bounds of the predicted log-variance s = log σ² (code: min −10; the upper bound is ours).
    log_var_min: float = -10.0
    log_var_max: float = 10.0


@dataclass(frozen=True)
class ScaleNetConfig:
    """Scale net: two MobileNetV3-small encoders (crop, full image) + one-hot + box w,h → d."""

    arch: str = "mobilenetv3_small_100"
    img_size: int = 256
    feat_dim: int = 24
    hidden: int = 128
    dropout: float = 0.2
    #: Box width/height (pixels) are divided by this before entering the MLP (code: 100).
    box_wh_divisor: float = 100.0


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines the architecture; saved inside every checkpoint."""

    preset: str = "paper"
    conv: ConvStreamConfig = field(default_factory=ConvStreamConfig)
    dino: DinoStreamConfig = field(default_factory=DinoStreamConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    scale_net: ScaleNetConfig = field(default_factory=ScaleNetConfig)
    #: NOCS maps, 2D-coordinate map, masks and PnP input resolution.
    out_res: int = 64
    #: Which streams predict NOCS maps (rows A/B/E/F: conv, C: dino, D/G: both).
    streams: Streams = "both"
    #: Distribution of the NOCS coordinates: Laplacian (rows E, G), Gaussian (F) or none (A–D).
    variance: VarianceModel = "laplace"
    #: Feed the (masked) log-variances to the PnP (the paper's σ² column; needs variance ≠ none).
    variance_to_pnp: bool = True
    #: Scale-agnostic pose representation (SAP): t/d and size/d; False is row B (metric).
    scale_agnostic: bool = True
    #: Size head input: "both" = concatenated global features of the streams present (paper),
    #: "conv" = ConvNeXt features only (official code), "geometry" = a small conv net on the
    #: PnP input maps (μ, C2D, log σ²; ours, :class:`~lapose.model.heads.GeometrySizeHead`).
    size_head_features: SizeHeadFeatures = "both"
    num_categories: int = 6

    def __post_init__(self) -> None:
        self.validate()

    # -- derived sizes -------------------------------------------------------------------
    @property
    def uses_conv(self) -> bool:
        return self.streams in ("both", "conv")

    @property
    def uses_dino(self) -> bool:
        return self.streams in ("both", "dino")

    @property
    def has_variance(self) -> bool:
        return self.variance != "none"

    @property
    def conv_grid(self) -> int:
        """Side of the ConvNeXt stage-4 feature map (stride 32)."""
        return self.conv.img_size // 32

    @property
    def pnp_in_channels(self) -> int:
        """[μ_conv(3), μ_dino(3), C2D(2), s_conv·m(1), s_dino·m(1)] for the streams present."""
        n_streams = int(self.uses_conv) + int(self.uses_dino)
        return 3 * n_streams + 2 + (n_streams if self.variance_to_pnp else 0)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        if self.streams not in ("both", "conv", "dino"):
            raise ValueError(f"streams must be 'both', 'conv' or 'dino', got {self.streams!r}")
        if self.variance not in ("laplace", "gaussian", "none"):
            raise ValueError(f"variance must be 'laplace', 'gaussian' or 'none', got {self.variance!r}")
        if self.variance_to_pnp and not self.has_variance:
            raise ValueError("variance_to_pnp=True needs a variance model ('laplace' or 'gaussian'), got 'none'")
        if self.size_head_features not in SIZE_HEAD_FEATURES:
            raise ValueError(f"size_head_features must be one of {', '.join(SIZE_HEAD_FEATURES)}, got "
                             f"{self.size_head_features!r}")
        if self.size_head_features == "geometry" and not self.scale_agnostic:
            raise ValueError("size_head_features='geometry' needs scale_agnostic=True (the metric PnP input is "
                             "scaled by the predicted size)")
        if self.size_head_features == "conv" and not self.uses_conv:
            raise ValueError("size_head_features='conv' needs the conv stream (streams='both' or 'conv')")
        if self.out_res % 8 or self.out_res < 8:
            raise ValueError(f"out_res must be a multiple of 8 (three stride-2 PnP convs), got {self.out_res}")
        if self.uses_conv:
            # The NOCS decoder (and the variance head's context) upsample stage-4 features by 2^k.
            ratio = self.out_res / max(self.conv.img_size // 32, 1)
            if self.conv.img_size % 32 or not _is_pow2_ratio(ratio) or ratio < 2:
                raise ValueError(
                    f"out_res must be conv.img_size/32 times a power of two >= 2: img_size={self.conv.img_size},"
                    f" out_res={self.out_res}")
        if self.uses_dino:
            if self.dino.img_size % self.dino.patch_size:
                raise ValueError(f"dino.img_size ({self.dino.img_size}) must be a multiple of the patch size "
                                 f"({self.dino.patch_size})")
            ratio = self.out_res / self.dino.grid
            if not _is_pow2_ratio(ratio) or ratio < 1:
                raise ValueError(f"out_res ({self.out_res}) must be the DINO grid ({self.dino.grid}) times a power "
                                 "of two")
            if self.dino.embed_dim % self.dino.num_heads:
                raise ValueError(f"dino.embed_dim ({self.dino.embed_dim}) must be divisible by num_heads "
                                 f"({self.dino.num_heads})")

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown fields raise ``ValueError`` naming them."""
        data = dict(data)
        subs = {"conv": ConvStreamConfig, "dino": DinoStreamConfig, "heads": HeadConfig,
                "scale_net": ScaleNetConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig fields {unknown}; expected a subset of {sorted(known)}")
        for key, sub in subs.items():
            if key in data and isinstance(data[key], dict):
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = sorted(set(data[key]) - sub_known)
                if bad:
                    raise ValueError(f"unknown {key} config fields {bad}; expected a subset of {sorted(sub_known)}")
                values = {k: tuple(v) if isinstance(v, list) else v for k, v in data[key].items()}
                data[key] = sub(**values)
        return cls(**data)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


def _is_pow2_ratio(ratio: float) -> bool:
    return ratio > 0 and float(ratio).is_integer() and math.log2(ratio).is_integer()


PAPER = ModelConfig(preset="paper")

SMALL = ModelConfig(
    preset="small",
    conv=ConvStreamConfig(arch="convnext_atto", img_size=128),
    dino=DinoStreamConfig(img_size=224, embed_dim=192, depth=4, num_heads=3),
    heads=HeadConfig(conv_xyz_width=64, conv_xyz_convs=1, dino_xyz_width=64, dino_xyz_convs=2, xyz_groups=16,
                     var_width=32, var_groups=8, pnp_channels=64, pnp_groups=16, pnp_fc=(256, 64), size_hidden=32),
    scale_net=ScaleNetConfig(img_size=128),
    out_res=32,
)

TINY = ModelConfig(
    preset="tiny",
    conv=ConvStreamConfig(arch="convnext_atto", img_size=64, dims=(16, 32, 64, 128), depths=(1, 1, 1, 1)),
    dino=DinoStreamConfig(img_size=112, embed_dim=64, depth=2, num_heads=2),
    heads=HeadConfig(conv_xyz_width=16, conv_xyz_convs=1, dino_xyz_width=16, dino_xyz_convs=1, xyz_groups=4,
                     var_width=16, var_groups=4, pnp_channels=16, pnp_groups=4, pnp_fc=(64, 32), size_hidden=16),
    scale_net=ScaleNetConfig(img_size=64, feat_dim=8, hidden=32),
    out_res=16,
)

#: Named presets; ``lapose info`` lists the keys.
PRESETS: dict[str, ModelConfig] = {"paper": PAPER, "small": SMALL, "tiny": TINY}

#: Paper ablation rows (Table "ablation") as overrides of a preset.
ABLATION_ROWS: dict[str, dict] = {
    "A": dict(streams="conv", variance="none", variance_to_pnp=False, scale_agnostic=True),
    "B": dict(streams="conv", variance="none", variance_to_pnp=False, scale_agnostic=False),
    "C": dict(streams="dino", variance="none", variance_to_pnp=False, scale_agnostic=True),
    "D": dict(streams="both", variance="none", variance_to_pnp=False, scale_agnostic=True),
    "E": dict(streams="conv", variance="laplace", variance_to_pnp=True, scale_agnostic=True),
    "F": dict(streams="conv", variance="gaussian", variance_to_pnp=True, scale_agnostic=True),
    "G": dict(streams="both", variance="laplace", variance_to_pnp=True, scale_agnostic=True),
}


def preset(name: str) -> ModelConfig:
    """The named preset; ``ValueError`` naming the choices otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}: expected one of {', '.join(PRESETS)}")
    return PRESETS[name]


def ablation_config(row: str, base: str | ModelConfig = "paper") -> ModelConfig:
    """Configuration of paper ablation row ``row`` (A–G) on top of preset/config ``base``.

    Rows with only the DINO stream use DINO features in the size head (no conv stream exists).
    """
    key = row.upper()
    if key not in ABLATION_ROWS:
        raise ValueError(f"unknown ablation row {row!r}: expected one of {', '.join(ABLATION_ROWS)}")
    cfg = preset(base) if isinstance(base, str) else base
    changes = dict(ABLATION_ROWS[key])
    if changes["streams"] == "dino":
        changes["size_head_features"] = "both"
    return cfg.replace(**changes)
