"""Training augmentations of the LaPose input pipeline (numpy + Pillow + OpenCV).

* :func:`color_augment` — the official "new" colour augmentation: with probability 0.8, the four
  Pillow enhancers (sharpness, contrast, brightness, colour) in random order, each applied with
  its own probability and a uniform factor.  It runs on the full uint8 RGB frame, before cropping.
* :func:`mask_boundary_noise` — the official ``defor_2D``: with probability 0.5, the one-pixel band
  where a 2×2-ellipse dilation and erosion of the mask differ is re-drawn pixel by pixel with a
  fair coin.

Every function takes an explicit :class:`numpy.random.Generator`.  The dataset derives it from
(seed, epoch, sample index), so augmentation does not depend on which DataLoader worker draws a
sample — unlike the official code, whose imgaug generator is copied unchanged into every worker
and every epoch.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, ImageEnhance


@dataclass(frozen=True)
class ColorAugConfig:
    """Probabilities and factor ranges of the colour augmentation (official ``color_aug_type='new'``)."""

    prob: float = 0.8
    sharpness: tuple[float, float, float] = (0.3, 0.0, 2.0)   # (probability, low, high)
    contrast: tuple[float, float, float] = (0.5, 0.5, 1.5)
    brightness: tuple[float, float, float] = (0.5, 0.5, 1.5)
    color: tuple[float, float, float] = (0.3, 0.0, 3.0)


def color_augment(rgb: np.ndarray, rng: np.random.Generator, config: ColorAugConfig = ColorAugConfig()) -> np.ndarray:
    """Colour-augmented copy of an (H, W, 3) uint8 RGB image (the input is not modified).

    With probability ``config.prob`` the four enhancers run in a random order; each of them is
    applied with its own probability and a factor drawn uniformly from its range (1 = identity).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"color_augment expects an HxWx3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
    if rng.random() >= config.prob:
        return rgb.copy()
    ops = [(ImageEnhance.Sharpness, config.sharpness), (ImageEnhance.Contrast, config.contrast),
           (ImageEnhance.Brightness, config.brightness), (ImageEnhance.Color, config.color)]
    image = Image.fromarray(rgb)
    for k in rng.permutation(len(ops)):
        enhancer, (p, lo, hi) = ops[int(k)]
        if rng.random() < p:
            image = enhancer(image).enhance(float(rng.uniform(lo, hi)))
    return np.asarray(image, dtype=np.uint8).copy()


_BAND_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2, 2))


def mask_boundary_noise(mask: np.ndarray, rng: np.random.Generator, prob: float = 0.5) -> np.ndarray:
    """Noisy copy of a binary (H, W) mask: boundary-band pixels re-drawn at random (official ``defor_2D``).

    With probability ``prob`` the band where dilation ≠ erosion (2×2 elliptical kernel, one
    iteration — the official code's effective setting) gets each pixel set to 0 or 1 with a fair
    coin; otherwise the mask is returned unchanged.  Output dtype: float32 in {0, 1}.
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    if rng.random() >= prob:
        return m.astype(np.float32)
    band = cv2.dilate(m, _BAND_KERNEL) != cv2.erode(m, _BAND_KERNEL)
    coin = rng.random(m.shape) < 0.5
    out = m.copy()
    out[band] = coin[band].astype(np.uint8)
    return out.astype(np.float32)
