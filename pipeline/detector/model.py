"""The detector network: Mask R-CNN on a MobileNetV3 FPN, sized for CPUs and small checkpoints.

torchvision's ready-made Mask R-CNN is ResNet-50 only and its MobileNet FPN helper fixes 256
channels; here the FPN width, box-head width and mask-head width are configurable, so the
whole model stays a few million parameters (a checkpoint of a few MB in float16).
Weights are initialised randomly: nothing is downloaded.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from lapose.categories import NUM_CATEGORIES

#: Bounds of a detector input size (short side, pixels).
MIN_INPUT_SIZE, MAX_INPUT_SIZE = 32, 2048
#: Upper bound of ``DetectorConfig.test_proposals`` (the RPN keeps at most this many before its NMS).
MAX_TEST_PROPOSALS = 500


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture and input size of the detector.

    ``backbone``: 'mobilenet_v3_large' or 'mobilenet_v3_small'; ``fpn_channels``: FPN width;
    ``returned_stages``: how many of the last backbone stages feed the FPN (3 → strides 8, 16, 32);
    ``min_size``/``max_size``: images are resized so the short side is ``min_size`` pixels (long side
    at most ``max_size``) — the training size; ``inference_size``: the short side at inference
    (None: ``min_size``), chosen by measurement with ``lapose tune-detector`` (the long-side cap
    scales with it); ``box_head``: width of the two-layer box head; ``mask_layers``: widths of
    the mask head's conv layers; ``anchor_sizes``: anchor sizes in pixels per FPN level (after resizing);
    ``test_proposals``: region proposals kept after the RPN's NMS at inference, per image (the box and
    mask heads run on each; scenes here hold < 10 objects, docs/benchmarks.md "Detector speed").
    """

    backbone: str = "mobilenet_v3_large"
    fpn_channels: int = 64
    returned_stages: int = 3
    min_size: int = 256
    max_size: int = 640
    box_head: int = 256
    mask_layers: tuple[int, ...] = (64, 64)
    anchor_sizes: tuple[tuple[int, ...], ...] = ((16, 24), (32, 48), (64, 96), (128, 192))
    num_classes: int = NUM_CATEGORIES + 1  # background + six categories
    box_detections_per_img: int = 40
    #: RoIs sampled per training image for the box/mask heads (torchvision's 512 makes the mask head
    #: dominate the cost on a CPU; scenes here hold < 10 objects).
    box_batch_size_per_image: int = 128
    inference_size: int | None = None
    test_proposals: int = 300

    def __post_init__(self) -> None:
        if not (isinstance(self.test_proposals, int) and 1 <= self.test_proposals <= MAX_TEST_PROPOSALS):
            raise ValueError(f"detector test_proposals must be an integer in [1, {MAX_TEST_PROPOSALS}], "
                             f"got {self.test_proposals!r}")
        if self.inference_size is not None and not (isinstance(self.inference_size, int)
                                                    and MIN_INPUT_SIZE <= self.inference_size <= MAX_INPUT_SIZE):
            raise ValueError(f"detector inference_size must be an integer in [{MIN_INPUT_SIZE}, {MAX_INPUT_SIZE}] "
                             f"pixels or null, got {self.inference_size!r}")

    def inference_sizes(self) -> tuple[int, int]:
        """(short side, long-side cap) in pixels that frames are resized to at inference."""
        if self.inference_size is None:
            return self.min_size, self.max_size
        return self.inference_size, round(self.max_size * self.inference_size / self.min_size)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DetectorConfig":
        data = dict(data)
        for key in ("mask_layers",):
            if key in data:
                data[key] = tuple(data[key])
        if "anchor_sizes" in data:
            data["anchor_sizes"] = tuple(tuple(a) for a in data["anchor_sizes"])
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown detector config field(s) {sorted(unknown)}")
        return cls(**data)


def _backbone(cfg: DetectorConfig):
    """MobileNetV3 features → FPN over the last ``returned_stages`` stride stages (+ max-pool level)."""
    from torchvision.models import mobilenet_v3_large, mobilenet_v3_small
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    builders = {"mobilenet_v3_large": mobilenet_v3_large, "mobilenet_v3_small": mobilenet_v3_small}
    if cfg.backbone not in builders:
        raise ValueError(f"unknown detector backbone {cfg.backbone!r}; expected one of {sorted(builders)}")
    features = builders[cfg.backbone](weights=None).features
    # Blocks that start a new stride (torchvision marks them with _is_cn), plus the last block.
    stages = [0] + [i for i, b in enumerate(features) if getattr(b, "_is_cn", False)] + [len(features) - 1]
    chosen = list(range(len(stages) - cfg.returned_stages, len(stages)))
    return_layers = {str(stages[k]): str(v) for v, k in enumerate(chosen)}
    in_channels = [features[stages[k]].out_channels for k in chosen]
    return BackboneWithFPN(features, return_layers, in_channels, cfg.fpn_channels, extra_blocks=LastLevelMaxPool())


def build_maskrcnn(cfg: DetectorConfig | None = None):
    """A randomly initialised torchvision ``MaskRCNN`` for ``cfg``."""
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops import MultiScaleRoIAlign

    cfg = cfg or DetectorConfig()
    backbone = _backbone(cfg)
    levels = cfg.returned_stages + 1
    if len(cfg.anchor_sizes) != levels:
        raise ValueError(f"anchor_sizes needs {levels} levels (returned_stages + 1), got {len(cfg.anchor_sizes)}")
    anchors = AnchorGenerator(cfg.anchor_sizes, ((0.5, 1.0, 2.0),) * levels)
    names = [str(i) for i in range(cfg.returned_stages)]
    box_pool = MultiScaleRoIAlign(names, output_size=7, sampling_ratio=2)
    mask_pool = MultiScaleRoIAlign(names, output_size=14, sampling_ratio=2)
    box_head = TwoMLPHead(cfg.fpn_channels * 7 * 7, cfg.box_head)
    mask_head = MaskRCNNHeads(cfg.fpn_channels, list(cfg.mask_layers), 1)
    short, long = cfg.inference_sizes()  # training sets its own sizes on the transform
    return MaskRCNN(
        backbone, num_classes=None, min_size=short, max_size=long,
        rpn_anchor_generator=anchors, box_roi_pool=box_pool, mask_roi_pool=mask_pool,
        box_head=box_head, box_predictor=FastRCNNPredictor(cfg.box_head, cfg.num_classes),
        mask_head=mask_head, mask_predictor=MaskRCNNPredictor(cfg.mask_layers[-1], cfg.mask_layers[-1],
                                                              cfg.num_classes),
        box_detections_per_img=cfg.box_detections_per_img, box_batch_size_per_image=cfg.box_batch_size_per_image,
        rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=500,
        rpn_pre_nms_top_n_test=MAX_TEST_PROPOSALS, rpn_post_nms_top_n_test=cfg.test_proposals)
