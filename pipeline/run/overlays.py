"""Overlays: projected 3D boxes and object axes drawn on the frames (OpenCV), an overlay
video, and an optional σ² heat map (each instance's mask tinted by its mean predicted
variance, so the most uncertain objects stand out).

Axis colours follow the usual convention: x red, y green, z blue.  Boxes are drawn in a
colour fixed per track id, so a track keeps its colour through the video.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from lapose.formats.poses import FramePoses, PoseInstance
from lapose.geometry import BOX_EDGES, posed_box_corners, project, project_box

from lapose.formats.atomic import atomic_write_bytes, default_file_mode

_AXIS_COLOURS_RGB = ((230, 40, 40), (40, 200, 40), (40, 90, 240))


def track_colour(track_id: int) -> tuple[int, int, int]:
    """A stable, saturated RGB colour for a track id (golden-ratio hue steps)."""
    hue = int((track_id * 0.6180339887 % 1.0) * 179)
    hsv = np.uint8([[[hue, 220, 255]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def _in_front(R, t, size) -> bool:
    return bool((posed_box_corners(R, t, size)[:, 2] > 1e-3).all())


def draw_instance(image: np.ndarray, inst: PoseInstance, K: np.ndarray, thickness: int = 2,
                  label: bool = True) -> None:
    """Draw one instance's projected box, axes and label onto an RGB uint8 ``image`` in place."""
    if not _in_front(inst.R, inst.t, inst.size):
        return
    colour = track_colour(inst.track_id)
    corners = project_box(inst.R, inst.t, inst.size, K)
    for i, j in BOX_EDGES:
        p, q = corners[i], corners[j]
        cv2.line(image, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))), colour,
                 thickness, cv2.LINE_AA)
    centre = project(inst.t, K)
    for axis in range(3):
        tip = project(inst.t + inst.R[:, axis] * 0.5 * inst.size[axis], K)
        cv2.arrowedLine(image, (int(round(centre[0])), int(round(centre[1]))), (int(round(tip[0])), int(round(tip[1]))),
                        _AXIS_COLOURS_RGB[axis], thickness, cv2.LINE_AA, tipLength=0.15)
    if label:
        text = f"#{inst.track_id} {inst.category} {inst.score:.2f}"
        font = float(np.clip(image.shape[1] / 1400.0, 0.3, 0.8))  # readable on small and large frames
        org = (int(corners[:, 0].min()), max(12, int(corners[:, 1].min()) - 4))
        cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, colour, 1, cv2.LINE_AA)


def draw_frame(rgb: np.ndarray, poses: FramePoses) -> np.ndarray:
    """A copy of ``rgb`` with every instance of ``poses`` drawn."""
    canvas = np.ascontiguousarray(rgb.copy())
    for inst in poses.instances:
        draw_instance(canvas, inst, poses.K)
    return canvas


def draw_heatmap(rgb: np.ndarray, poses: FramePoses, masks: list[np.ndarray | None],
                 value_range: tuple[float, float], alpha: float = 0.55) -> np.ndarray:
    """``rgb`` with each instance mask tinted by log σ² (mean over streams) on a TURBO colour map.

    ``value_range`` = (low, high) σ² of the whole run, so colours compare across frames.
    """
    canvas = rgb.astype(np.float32).copy()
    low, high = np.log(max(value_range[0], 1e-12)), np.log(max(value_range[1], 1e-12))
    for inst, mask in zip(poses.instances, masks):
        if mask is None or not inst.uncertainty:
            continue
        level = (np.log(max(inst.uncertainty_score(), 1e-12)) - low) / max(high - low, 1e-9)
        level = int(np.clip(level, 0.0, 1.0) * 255)
        colour = cv2.applyColorMap(np.uint8([[level]]), cv2.COLORMAP_TURBO)[0, 0, ::-1].astype(np.float32)
        canvas[mask] = (1 - alpha) * canvas[mask] + alpha * colour
    out = np.clip(canvas + 0.5, 0, 255).astype(np.uint8)
    for inst in poses.instances:
        draw_instance(out, inst, poses.K, thickness=1, label=True)
    return out


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Encode RGB uint8 as PNG and write it atomically."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, data.tobytes())


def write_video(path: str | os.PathLike, image_paths: list[str | os.PathLike], fps: float = 10.0) -> Path | None:
    """Assemble PNG overlays into an MP4 (``mp4v``); written to a temp file in the same folder, then renamed.

    Frames of another size than the first are letter-boxed to it.  Returns None when
    there are no frames or OpenCV has no MP4 encoder.
    """
    path = Path(path)
    images = [p for p in image_paths if os.path.isfile(p)]
    if not images:
        return None
    first = cv2.imread(str(images[0]))
    h, w = first.shape[:2]
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, default_file_mode())
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    try:
        if not writer.isOpened():
            return None
        for p in images:
            frame = cv2.imread(str(p))
            if frame.shape[:2] != (h, w):
                scale = min(w / frame.shape[1], h / frame.shape[0])
                resized = cv2.resize(frame, (int(frame.shape[1] * scale), int(frame.shape[0] * scale)))
                frame = np.zeros((h, w, 3), np.uint8)
                frame[:resized.shape[0], :resized.shape[1]] = resized
            writer.write(frame)
        writer.release()
        os.replace(tmp, path)
        return path
    finally:
        writer.release()
        if os.path.exists(tmp):
            os.unlink(tmp)
