"""Domain-randomised augmentation of detector training images (``lapose train-detector --augment domain``).

Generated images are cleaner and more uniform than footage; each training sample is varied,
in this order:

1. **scale and crop jitter** — zoom by a factor in ``scale_range`` about a random point, cropped
   or padded back to the image size (padding: a random flat colour); masks follow exactly;
2. **background** — with ``background_prob``, every pixel that belongs to no object (distractors
   count as objects) is replaced by a random crop of a photograph
   (:func:`pipeline.synth.appearance.photo_library`: scikit-image's CC0/public-domain photos, the
   generator's table textures, which leave the check-set photos out) or by coloured noise;
3. **colour** — :func:`lapose.data.augment.color_augment` (the pose training's colour jitter,
   with ``colour_prob``), a
   hue rotation with ``hue_prob``, and grayscale with ``grayscale_prob`` (footage can be B/W);
4. **camera effects** — with ``camera_prob``, the generator's post-render camera model
   (:func:`pipeline.synth.appearance.sample_camera_effects` / ``apply_camera_effects``: defocus
   or motion blur, exposure, vignetting, shot and read noise, white balance, JPEG).

Instances left with fewer than ``min_pixels`` pixels are dropped.  Every draw comes from the
``numpy.random.Generator`` passed in.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lapose.data.augment import ColorAugConfig, color_augment
from lapose.formats.image import read_image
from pipeline.synth.appearance import apply_camera_effects, sample_camera_effects


@dataclass(frozen=True)
class DetectorAugConfig:
    """Probabilities and ranges of :func:`augment_sample` (see the module docstring)."""

    scale_range: tuple[float, float] = (0.6, 2.5)
    scale_prob: float = 0.7
    colour_prob: float = 0.8
    background_prob: float = 0.3
    hue_prob: float = 0.3
    grayscale_prob: float = 0.1
    camera_prob: float = 0.8
    min_pixels: int = 16


def _zoom(rgb: np.ndarray, masks: np.ndarray, background: np.ndarray, scale: float,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zoom by ``scale`` about a random point; the output keeps the input size."""
    h, w = rgb.shape[:2]
    cx, cy = rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h
    # Affine map: output pixel p = scale * (input - c) + c', with c' chosen so the zoom centre stays in view.
    tx, ty = cx - scale * cx, cy - scale * cy
    M = np.array([[scale, 0.0, tx], [0.0, scale, ty]], np.float64)
    fill = tuple(int(v) for v in rng.integers(0, 256, 3))
    out = cv2.warpAffine(rgb, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    warp = lambda m, v: cv2.warpAffine(m.astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST,  # noqa: E731
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=v).astype(bool)
    masks = np.array([warp(m, 0) for m in masks], bool).reshape(-1, h, w)
    return out, masks, warp(background, 1)


def _background_texture(shape: tuple[int, int], rng: np.random.Generator, photos: list[str]) -> np.ndarray:
    """An (H, W, 3) uint8 texture: a random crop of a photograph, or smooth coloured noise."""
    h, w = shape
    if photos and rng.uniform() < 0.7:
        photo = read_image(photos[int(rng.integers(len(photos)))])
        ph, pw = photo.shape[:2]
        f = max(h / ph, w / pw) * rng.uniform(1.0, 2.0)
        photo = cv2.resize(photo, (int(np.ceil(pw * f)), int(np.ceil(ph * f))), interpolation=cv2.INTER_LINEAR)
        y0 = int(rng.integers(0, photo.shape[0] - h + 1))
        x0 = int(rng.integers(0, photo.shape[1] - w + 1))
        return np.ascontiguousarray(photo[y0:y0 + h, x0:x0 + w])
    cells = int(rng.integers(2, 24))
    small = rng.integers(0, 256, (cells, max(2, cells * w // h), 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _hue_rotate(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(rng.integers(0, 180))) % 180).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def augment_sample(rgb: np.ndarray, masks: np.ndarray, labels: list[int], background: np.ndarray,
                   rng: np.random.Generator, config: DetectorAugConfig = DetectorAugConfig(),
                   photos: list[str] | None = None) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Augmented ``(rgb (H, W, 3) uint8, masks (N, H, W) bool, labels)``; ``background`` (H, W) bool marks the
    pixels of no object at all (distractors included).  The inputs are not modified."""
    rgb, masks, background = np.ascontiguousarray(rgb), np.asarray(masks, bool), np.asarray(background, bool)
    if rng.uniform() < config.scale_prob:
        rgb, masks, background = _zoom(rgb, masks, background, float(rng.uniform(*config.scale_range)), rng)
    if rng.uniform() < config.background_prob and background.any():
        texture = _background_texture(rgb.shape[:2], rng, photos or [])
        rgb = np.where(background[..., None], texture, rgb)
    rgb = color_augment(rgb, rng, ColorAugConfig(prob=config.colour_prob))
    if rng.uniform() < config.hue_prob:
        rgb = _hue_rotate(rgb, rng)
    if rng.uniform() < config.grayscale_prob:
        rgb = np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    if rng.uniform() < config.camera_prob:
        rgb = apply_camera_effects(rgb[..., ::-1].copy(), sample_camera_effects(rng))[..., ::-1]
    keep = [k for k, m in enumerate(masks) if m.sum() >= config.min_pixels]
    return np.ascontiguousarray(rgb), masks[keep].reshape(-1, *rgb.shape[:2]), [labels[k] for k in keep]
