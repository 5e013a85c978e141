"""Square crops of one object, as the LaPose network sees it (numpy + OpenCV).

Every map of one instance (RGB for each stream, masks, NOCS, the 2D-coordinate map) is cut
with the *same* square (centre c, side S) by one affine warp with nearest-neighbour sampling.

* :func:`square_window` — the test-time window: the tight box's longer side rounded up to the
  next multiple of 40 px, centred on the box, shifted to lie inside the frame.
* :func:`inference_crop` — window centre and S = 1.5 × window side (capped at the frame's longer side).
* :func:`dzi_crop` — training "dynamic zoom-in": random scale ×U[0.75, 1.25] and shift U[±0.25] of
  the window, then ×1.5.
* :func:`crop_and_resize` — the warp; :func:`coord_2d_map` — full-frame-normalised pixel coordinates.

Boxes are ``[y1, x1, y2, x2]`` pixels, x2/y2 exclusive (NOCS label order).  The official code
assumes 640×480 frames (window cap 440, crop cap 640, C2D centre 319.5/239.5); here they are
derived from the actual frame size (see docs/method_decisions.md), and reduce to those
numbers at 640×480.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

WINDOW_QUANTUM = 40
PAD_SCALE = 1.5
DZI_SCALE_RATIO = 0.25
DZI_SHIFT_RATIO = 0.25
#: ImageNet RGB statistics every stream's input is normalised with (values in [0, 1]).
IMAGENET_MEAN = np.asarray((0.485, 0.456, 0.406), np.float32)
IMAGENET_STD = np.asarray((0.229, 0.224, 0.225), np.float32)


@dataclass(frozen=True)
class CropBox:
    """A square crop: centre (x, y) and side ``size`` in pixels, plus the tight box size.

    ``box_wh`` is the tight box (w, h) clipped to the frame, in pixels: it normalises
    δx, δy and feeds the scale net.
    """

    center: tuple[float, float]
    size: float
    box_wh: tuple[float, float]


def _check_bbox(bbox, width: int, height: int) -> tuple[int, int, int, int]:
    b = np.asarray(bbox).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b.astype(np.float64))):
        raise ValueError(f"bbox must be 4 finite numbers [y1, x1, y2, x2], got {np.asarray(bbox).tolist()}")
    y1, x1, y2, x2 = (int(v) for v in np.round(b.astype(np.float64)))
    y1, y2 = max(0, y1), min(height, y2)
    x1, x2 = max(0, x1), min(width, x2)
    if y2 <= y1 or x2 <= x1:
        raise ValueError(f"bbox [y1, x1, y2, x2]={b.tolist()} is empty inside the {width}x{height} frame "
                         "(x2, y2 are exclusive and must exceed x1, y1)")
    return y1, x1, y2, x2


def window_cap(width: int, height: int, quantum: int = WINDOW_QUANTUM) -> int:
    """Largest window side: the biggest multiple of ``quantum`` below the frame's shorter side
    (440 for 640×480, as hard-coded in the official code), at least one quantum."""
    return max(quantum, ((min(width, height) - 1) // quantum) * quantum)


def square_window(bbox, width: int, height: int, quantum: int = WINDOW_QUANTUM) -> tuple[float, float, int]:
    """Test-time square window of a tight box: ``(centre_x, centre_y, side)`` in pixels.

    side = (⌊max(h, w)/quantum⌋ + 1)·quantum capped by :func:`window_cap`; centred on the
    integer box centre, then shifted (same size) to lie inside the frame.
    """
    y1, x1, y2, x2 = _check_bbox(bbox, width, height)
    side = min((max(y2 - y1, x2 - x1) // quantum + 1) * quantum, window_cap(width, height, quantum))
    cy, cx = (y1 + y2) // 2, (x1 + x2) // 2
    half = side // 2
    rmin, rmax, cmin, cmax = cy - half, cy + half, cx - half, cx + half
    if rmin < 0:
        rmax, rmin = rmax - rmin, 0
    if cmin < 0:
        cmax, cmin = cmax - cmin, 0
    if rmax > height:
        rmin, rmax = rmin - (rmax - height), height
    if cmax > width:
        cmin, cmax = cmin - (cmax - width), width
    return (cmin + cmax) / 2.0, (rmin + rmax) / 2.0, int(side)


def box_wh(bbox, width: int, height: int) -> tuple[float, float]:
    """Tight box (w, h) in pixels, clipped to the frame."""
    y1, x1, y2, x2 = _check_bbox(bbox, width, height)
    return float(x2 - x1), float(y2 - y1)


def inference_crop(bbox, width: int, height: int, pad_scale: float = PAD_SCALE) -> CropBox:
    """Deterministic test crop: window centre, S = min(pad_scale·side, max(width, height))."""
    cx, cy, side = square_window(bbox, width, height)
    return CropBox((cx, cy), float(min(pad_scale * side, max(width, height))), box_wh(bbox, width, height))


def dzi_crop(bbox, width: int, height: int, rng: np.random.Generator, scale_ratio: float = DZI_SCALE_RATIO,
             shift_ratio: float = DZI_SHIFT_RATIO, pad_scale: float = PAD_SCALE) -> CropBox:
    """Training crop with dynamic zoom-in (uniform DZI of the official code).

    scale ~ U[1 − scale_ratio, 1 + scale_ratio], shift (sx, sy) ~ U[−shift_ratio, shift_ratio]²;
    c = window centre + side·(sx, sy); S = min(side·scale·pad_scale, max(width, height)).
    """
    cx, cy, side = square_window(bbox, width, height)
    scale = rng.uniform(1.0 - scale_ratio, 1.0 + scale_ratio)
    sx, sy = rng.uniform(-shift_ratio, shift_ratio, size=2)
    size = min(side * scale * pad_scale, max(width, height))
    return CropBox((cx + side * sx, cy + side * sy), float(size), box_wh(bbox, width, height))


def crop_affine(center: tuple[float, float], size: float, out_size: int) -> np.ndarray:
    """2×3 affine taking the square [c − S/2, c + S/2]² onto [0, out_size]² (c ↦ out_size/2)."""
    if not size > 0 or out_size <= 0:
        raise ValueError(f"crop size and output size must be positive, got S={size}, out_size={out_size}")
    scale = out_size / float(size)
    return np.array([[scale, 0.0, out_size / 2.0 - scale * center[0]],
                     [0.0, scale, out_size / 2.0 - scale * center[1]]], dtype=np.float64)


def crop_and_resize(image: np.ndarray, center: tuple[float, float], size: float, out_size: int,
                    interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
    """Warp the square crop (centre, side ``size``) of ``image`` (H×W or H×W×C) to out_size².

    Nearest-neighbour by default (as for every map in the official code); outside the frame is 0.
    Bool masks come back as bool; other dtypes are kept.
    """
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be HxW or HxWxC, got shape {image.shape}")
    is_bool = image.dtype == bool
    src = image.astype(np.uint8) if is_bool else image
    if src.dtype == np.float64:
        src = src.astype(np.float32)
    channels = src.shape[2] if src.ndim == 3 else 1
    M = crop_affine(center, size, out_size)
    if channels > 4:  # cv2.warpAffine handles at most 4 channels
        out = np.stack([cv2.warpAffine(np.ascontiguousarray(src[..., i]), M, (out_size, out_size),
                                       flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                        for i in range(channels)], axis=-1)
    else:
        out = cv2.warpAffine(np.ascontiguousarray(src), M, (out_size, out_size), flags=interpolation,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if src.ndim == 3 and out.ndim == 2:
            out = out[..., None]
    out = out.astype(image.dtype if not is_bool else np.uint8, copy=False)
    return out.astype(bool) if is_bool else out


def coord_2d_map(width: int, height: int) -> np.ndarray:
    """(H, W, 2) float32 pixel-centre coordinates normalised to [−1, 1] over the full frame.

    Channel 0 is x = (u − (W−1)/2)/((W−1)/2), channel 1 is y (0 at the frame centre; the
    official code's 319.5/239.5 for 640×480).
    """
    if width < 2 or height < 2:
        raise ValueError(f"frame must be at least 2x2 pixels, got {width}x{height}")
    hx, hy = (width - 1) / 2.0, (height - 1) / 2.0
    xs = (np.arange(width, dtype=np.float32) - hx) / hx
    ys = (np.arange(height, dtype=np.float32) - hy) / hy
    return np.stack(np.meshgrid(xs, ys), axis=-1).astype(np.float32)


def crop_coord_2d(width: int, height: int, center: tuple[float, float], size: float, out_size: int) -> np.ndarray:
    """(out, out, 2) C2D crop; pixels outside the frame get 0 (the frame-centre value)."""
    return crop_and_resize(coord_2d_map(width, height), center, size, out_size)


def normalise_rgb(crop: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 RGB → float32 3×H×W normalised with ImageNet statistics (as every stream expects)."""
    x = np.asarray(crop, dtype=np.float32) / 255.0
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def instance_inputs(rgb: np.ndarray, mask: np.ndarray, crop: CropBox, out_res: int, conv_size: int | None,
                    dino_size: int | None, scale_size: int | None = None) -> dict[str, np.ndarray]:
    """Network inputs of one instance, all cut with the same square ``crop`` (nearest warps).

    ``rgb`` H×W×3 uint8 (the full frame), ``mask`` H×W bool (the instance).  Returns float32
    arrays: ``rgb_conv`` 3×c×c and ``rgb_dino`` 3×s×s (ImageNet-normalised; omitted when the
    size is None), ``scale_crop`` 3×k×k (when ``scale_size``), ``coord2d`` 2×r×r, ``mask`` 1×r×r,
    and the crop geometry ``crop_center`` (2,), ``crop_size`` (), ``box_wh`` (2,) in pixels.
    """
    rgb = np.asarray(rgb)
    h, w = rgb.shape[:2]
    out = {
        "coord2d": np.ascontiguousarray(crop_coord_2d(w, h, crop.center, crop.size, out_res).transpose(2, 0, 1)),
        "mask": crop_and_resize(np.asarray(mask, dtype=bool), crop.center, crop.size, out_res)[None].astype(
            np.float32),
        "crop_center": np.asarray(crop.center, np.float32),
        "crop_size": np.asarray(crop.size, np.float32),
        "box_wh": np.asarray(crop.box_wh, np.float32),
    }
    for key, size in (("rgb_conv", conv_size), ("rgb_dino", dino_size), ("scale_crop", scale_size)):
        if size is not None:
            out[key] = normalise_rgb(crop_and_resize(rgb, crop.center, crop.size, size))
    return out
