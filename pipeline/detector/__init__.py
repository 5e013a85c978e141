"""Built-in instance segmentation for the six NOCS categories (``lapose train-detector``).

A torchvision Mask R-CNN with a MobileNetV3-Large FPN backbone, trained from scratch on
generated data (no downloaded weights).  :class:`Detector` turns frames into
:class:`lapose.formats.detections.InstanceDetection` lists for ``lapose run``.
"""
from .model import DetectorConfig, build_maskrcnn
from .inference import Detector, load_detector_checkpoint, save_detector_checkpoint

__all__ = ["DetectorConfig", "build_maskrcnn", "Detector", "load_detector_checkpoint", "save_detector_checkpoint"]
