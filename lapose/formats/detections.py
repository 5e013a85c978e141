"""The instance record every detections source yields (COCO JSON, NOCS results pkl, GT masks, the detector).

Readers of the file formats (:mod:`lapose.formats.coco`, the NOCS pkl reader of ``lapose run``)
and the built-in detector produce :class:`InstanceDetection` lists; the pose model takes them
as they are (:class:`lapose.model.inference.Detection` is the same class).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class InstanceDetection:
    """One detected instance in one frame.

    ``class_id`` is the 1-based NOCS class id, ``bbox`` = [y1, x1, y2, x2] int pixels with
    x2/y2 exclusive, ``mask`` an (H, W) bool array of the frame's size, ``score`` in [0, 1].
    """

    class_id: int
    bbox: np.ndarray
    mask: np.ndarray
    score: float


class DetectionsFormatError(ValueError):
    """A detections file is malformed; the message names the file and the problem."""
