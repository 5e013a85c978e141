"""Detector checkpoints and inference: frames → per-frame instance detections."""
from __future__ import annotations

import io
import os
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from lapose import __version__
from lapose.device import DEFAULT_DEVICE, resolve_device
from lapose.formats.atomic import atomic_write_bytes
from lapose.formats.detections import InstanceDetection
from lapose.geometry import mask_to_bbox

from .model import DetectorConfig, build_maskrcnn

CHECKPOINT_FORMAT = "lapose-detector"
CHECKPOINT_VERSION = 1


def save_detector_checkpoint(path: str | os.PathLike, model, config: DetectorConfig, metrics: dict | None = None,
                             extra: dict | None = None, half: bool = True) -> None:
    """Save weights (float16 by default, halving the file) + config atomically."""
    import torch


    state = {k: (v.half() if half and v.is_floating_point() else v).cpu() for k, v in model.state_dict().items()}
    obj = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "lapose_version": __version__,
           "config": config.to_dict(), "state_dict": state, "metrics": metrics or {}, "extra": extra or {}}
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_detector_checkpoint(path: str | os.PathLike, device: str = DEFAULT_DEVICE):
    """(model in eval mode, config, checkpoint dict); ``ValueError`` for a file that is not a detector checkpoint."""
    import torch

    try:
        obj = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors on foreign files
        raise ValueError(f"{path} is not a lapose detector checkpoint ({type(exc).__name__}: {str(exc)[:120]})") from exc
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        fmt = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"{path} is not a lapose detector checkpoint (format {fmt!r}, expected {CHECKPOINT_FORMAT!r})")
    config = DetectorConfig.from_dict(obj["config"])
    model = build_maskrcnn(config)
    state = {k: v.float() if v.is_floating_point() else v for k, v in obj["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not match the detector config ({str(exc)[:200]})") from exc
    return model.to(resolve_device(device)).eval(), config, obj


def fold_batchnorm(module) -> int:
    """Fold every eval-mode ``BatchNorm2d`` that follows a ``Conv2d`` in a ``Sequential`` into that conv.

    For inference only (the folded module cannot train its norms any more): the outputs are the
    same up to float rounding, and MobileNetV3's ~46 norm layers stop costing a pass each
    (docs/benchmarks.md, "Detector speed").  Returns how many were folded.
    """
    import torch
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = 0
    for seq in [m for m in module.modules() if isinstance(m, torch.nn.Sequential)]:
        names = list(seq._modules)
        for conv_name, norm_name in zip(names, names[1:]):
            conv, norm = seq._modules[conv_name], seq._modules[norm_name]
            if isinstance(conv, torch.nn.Conv2d) and type(norm) is torch.nn.BatchNorm2d and not norm.training:
                seq._modules[conv_name] = fuse_conv_bn_eval(conv, norm)
                seq._modules[norm_name] = torch.nn.Identity()
                folded += 1
    return folded


def prepare_for_inference(model):
    """Make an eval-mode Mask R-CNN faster on the CPU without changing its outputs (beyond float rounding).

    The backbone's batch norms are folded into its convs (:func:`fold_batchnorm`) and it runs in
    ``channels_last`` memory format (weights converted, each input converted by a forward pre-hook):
    oneDNN's convolutions, MobileNetV3's depthwise ones above all, are faster in NHWC
    (docs/benchmarks.md, "Detector speed").  For inference only: returns ``model``, changed in place.
    """
    import torch

    fold_batchnorm(model.backbone)
    model.backbone.to(memory_format=torch.channels_last)
    model.backbone.register_forward_pre_hook(_channels_last_input)
    return model


def _channels_last_input(_module, args: tuple) -> tuple:
    """Forward pre-hook: the first input in ``channels_last`` (a named function, so the model still pickles)."""
    import torch

    return (args[0].contiguous(memory_format=torch.channels_last), *args[1:])


def rebuilt_with(model, config: DetectorConfig, device: str = "cpu"):
    """A fresh eval-mode Mask R-CNN for ``config`` carrying ``model``'s weights (e.g. other ``test_proposals``)."""
    rebuilt = build_maskrcnn(config).to(device).eval()
    rebuilt.load_state_dict(model.state_dict())
    return rebuilt


def load_inference_model(path: str | os.PathLike, device: str = DEFAULT_DEVICE):
    """``load_detector_checkpoint``, then :func:`prepare_for_inference`."""
    model, config, obj = load_detector_checkpoint(path, device)
    return prepare_for_inference(model), config, obj


@dataclass
class Detector:
    """Batched Mask R-CNN inference.

    ``score_threshold``: detections below it are dropped; ``mask_threshold``: soft-mask cut-off.
    """

    model: object
    config: DetectorConfig
    device: str = "cpu"
    score_threshold: float = 0.05
    mask_threshold: float = 0.5
    batch_size: int = 4
    #: Boxes overlapping more than this across categories keep only the best-scoring one: Mask R-CNN's
    #: NMS is per class, so one can may otherwise come out as a can and a bottle.
    cross_class_nms_iou: float = 0.5

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str = DEFAULT_DEVICE, **kwargs) -> "Detector":
        if not os.path.isfile(path):
            raise FileNotFoundError(f"detector checkpoint {os.fspath(path)!r} does not exist")
        device = str(resolve_device(device))
        model, config, _ = load_inference_model(path, device)
        return cls(model, config, device, **kwargs)

    def _working_image(self, image: np.ndarray) -> np.ndarray:
        """The image the network sees: large frames are shrunk to twice its input size first.

        Mask R-CNN resizes every image to ``min_size``/``max_size`` anyway, but it pastes each
        candidate's soft mask at the *input* size: on a 12-megapixel frame that alone is
        gigabytes.  Frames at most twice the network size pass unchanged (same results as
        before); larger ones are area-averaged to twice that size and only the kept masks
        are scaled back up (:meth:`_full_size_mask`).
        """
        h, w = image.shape[:2]
        short, long = self.config.inference_sizes()
        scale = min(short / min(h, w), long / max(h, w))
        if scale >= 0.5:
            return image
        size = (max(1, round(w * 2 * scale)), max(1, round(h * 2 * scale)))
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)

    def _full_size_mask(self, soft: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A soft mask of the working image, bilinearly scaled to the frame's (H, W) and thresholded."""
        return cv2.resize(soft.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) \
            >= self.mask_threshold

    def detect(self, images: Sequence[np.ndarray]):
        """Instances of each (H, W, 3) uint8 RGB image: list (per image) of ``InstanceDetection``."""
        import torch

        out = []
        with torch.no_grad():
            for start in range(0, len(images), self.batch_size):
                chunk = images[start:start + self.batch_size]
                small = [self._working_image(im) for im in chunk]
                batch = [torch.as_tensor(np.ascontiguousarray(im), device=self.device).permute(2, 0, 1).float() / 255.0
                         for im in small]
                for res, full, im in zip(self.model(batch), chunk, small):
                    from torchvision.ops import nms

                    dets = []
                    keep = torch.zeros_like(res["scores"], dtype=torch.bool)
                    candidates = torch.nonzero(res["scores"] >= self.score_threshold).flatten()
                    if len(candidates):
                        kept = nms(res["boxes"][candidates], res["scores"][candidates], self.cross_class_nms_iou)
                        keep[candidates[kept]] = True
                    soft = res["masks"][keep, 0].cpu().numpy()
                    masks = (self._full_size_mask(m, full.shape[:2]) for m in soft) if im is not full \
                        else (soft >= self.mask_threshold)
                    for label, score, mask in zip(res["labels"][keep].tolist(), res["scores"][keep].tolist(), masks):
                        bbox = mask_to_bbox(mask)
                        if bbox is None or not 1 <= label <= 6:
                            continue
                        dets.append(InstanceDetection(int(label), bbox, mask, float(score)))
                    out.append(dets)
        return out
