"""An object the detector missed, from one hand-placed box: masks on every frame it stays visible in.

Used by ``lapose add-object`` (the Blender add-on's "Add missed object"): the annotator places a
box (pixels, x1, y1, x2, y2, x2/y2 exclusive) around the object on one frame.  The box is followed
forwards and backwards with pyramidal Lucas-Kanade optical flow (OpenCV) of corner features inside
the object: each step moves the box by the median feature displacement and scales it by the median
change of the features' distances to their centre, keeping only features that survive a
forward-backward check.  The object is lost (and the track ends in that direction) when fewer than
``min_points`` features survive or less than ``min_visible`` of the box stays inside the frame.
In every frame the object's mask is cut from its box with GrabCut (OpenCV); if GrabCut keeps
almost nothing, the box itself is the mask.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class BoxTrackConfig:
    """``max_points``: corner features per step; ``min_points``: fewest surviving features that still
    move the box; ``fb_error_px``: largest forward-backward error, pixels; ``min_visible``: least
    fraction of the box inside the frame; ``grabcut_iterations``: 0 uses the box as the mask."""

    max_points: int = 200
    min_points: int = 8
    fb_error_px: float = 1.5
    min_visible: float = 0.3
    grabcut_iterations: int = 3


def check_box(box, width: int, height: int) -> tuple[float, float, float, float]:
    """``box`` as floats, or ``ValueError`` when it is not x1 < x2, y1 < y2 inside a ``width`` x ``height`` frame."""
    try:
        x1, y1, x2, y2 = (float(v) for v in box)
    except (TypeError, ValueError):
        raise ValueError(f"box must be four numbers x1,y1,x2,y2 (pixels), got {box!r}") from None
    if not (0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height):
        raise ValueError(f"box {x1:g},{y1:g},{x2:g},{y2:g} is empty or outside the {width}x{height} frame "
                         "(x1 < x2 <= width, y1 < y2 <= height, pixels)")
    if x2 - x1 < 4 or y2 - y1 < 4:
        raise ValueError(f"box {x1:g},{y1:g},{x2:g},{y2:g} is smaller than 4x4 pixels")
    return x1, y1, x2, y2


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _step(prev_grey: np.ndarray, next_grey: np.ndarray, box: np.ndarray, cfg: BoxTrackConfig) -> np.ndarray | None:
    """The box in the next frame, or None when the object is lost."""
    h, w = prev_grey.shape
    x1, y1, x2, y2 = np.clip(np.round(box).astype(int), [0, 0, 0, 0], [w, h, w, h])
    if x2 - x1 < 4 or y2 - y1 < 4:
        return None
    region = np.zeros_like(prev_grey)
    region[y1:y2, x1:x2] = 255
    pts = cv2.goodFeaturesToTrack(prev_grey, cfg.max_points, 0.01, 3, mask=region)
    if pts is None or len(pts) < cfg.min_points:
        return None
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(prev_grey, next_grey, pts, None, **lk)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(next_grey, prev_grey, nxt, None, **lk)
    good = (ok.ravel() == 1) & (ok_back.ravel() == 1) & (np.linalg.norm(back - pts, axis=2).ravel() <= cfg.fb_error_px)
    if good.sum() < cfg.min_points:
        return None
    a, b = pts[good, 0], nxt[good, 0]
    shift = np.median(b - a, axis=0)
    da, db = np.linalg.norm(a - a.mean(0), axis=1), np.linalg.norm(b - b.mean(0), axis=1)
    scale = float(np.median(db[da > 1e-3] / da[da > 1e-3])) if np.any(da > 1e-3) else 1.0
    scale = float(np.clip(scale, 0.8, 1.25))
    centre = (box[:2] + box[2:]) / 2 + shift
    half = (box[2:] - box[:2]) / 2 * scale
    moved = np.concatenate([centre - half, centre + half])
    inside = np.clip(moved, [0, 0, 0, 0], [w, h, w, h])
    visible = np.prod(np.maximum(inside[2:] - inside[:2], 0)) / max(np.prod(moved[2:] - moved[:2]), 1e-9)
    return moved if visible >= cfg.min_visible else None


def box_mask(rgb: np.ndarray, box, iterations: int = 3, work_px: int = 160) -> np.ndarray:
    """(H, W) bool mask of the object in ``box`` (x1, y1, x2, y2): GrabCut on a crop around the box
    (margin of a quarter of the box, longer side resampled to ``work_px``), or the box where GrabCut fails."""
    h, w = rgb.shape[:2]
    x1, y1, x2, y2 = np.clip(np.round(np.asarray(box, float)).astype(int), [0, 0, 0, 0], [w, h, w, h])
    rect_mask = np.zeros((h, w), bool)
    rect_mask[y1:y2, x1:x2] = True
    if iterations <= 0 or x2 - x1 < 8 or y2 - y1 < 8:
        return rect_mask
    mx, my = (x2 - x1) // 4 + 2, (y2 - y1) // 4 + 2
    cx1, cy1, cx2, cy2 = max(0, x1 - mx), max(0, y1 - my), min(w, x2 + mx), min(h, y2 + my)
    crop = np.ascontiguousarray(rgb[cy1:cy2, cx1:cx2, ::-1])
    f = min(1.0, work_px / max(crop.shape[:2]))
    small = cv2.resize(crop, (max(1, round(crop.shape[1] * f)), max(1, round(crop.shape[0] * f))),
                       interpolation=cv2.INTER_AREA) if f < 1 else crop
    rect = (int((x1 - cx1) * f), int((y1 - cy1) * f), max(1, int((x2 - x1) * f)), max(1, int((y2 - y1) * f)))
    labels = np.zeros(small.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(small, labels, rect, bgd, fgd, iterations, cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return rect_mask
    fg = ((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)).astype(np.uint8)
    if f < 1:
        fg = cv2.resize(fg, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_NEAREST)
    mask = np.zeros((h, w), bool)
    mask[cy1:cy2, cx1:cx2] = fg.astype(bool)
    mask &= rect_mask
    # GrabCut can keep almost nothing on low-contrast objects: the box is a better mask then.
    return mask if mask.sum() >= 0.15 * rect_mask.sum() else rect_mask


def follow_box(frames: list[np.ndarray], seed: int, box, config: BoxTrackConfig | None = None
               ) -> dict[int, np.ndarray]:
    """Box (x1, y1, x2, y2 floats) of the object in each position of ``frames`` (RGB uint8) it is followed
    to, starting from ``box`` at position ``seed``; positions where it was lost are absent."""
    cfg = config or BoxTrackConfig()
    h, w = frames[seed].shape[:2]
    boxes = {seed: np.asarray(check_box(box, w, h), float)}
    greys = {}

    def grey(k):
        if k not in greys:
            greys[k] = _grey(frames[k])
        return greys[k]
    for direction in (1, -1):
        k, current = seed, boxes[seed]
        while 0 <= k + direction < len(frames):
            moved = _step(grey(k), grey(k + direction), current, cfg)
            if moved is None:
                break
            k, current = k + direction, moved
            boxes[k] = current
    return dict(sorted(boxes.items()))
