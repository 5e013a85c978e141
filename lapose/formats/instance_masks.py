"""``masks/NNNNNN.png``: the instance masks of a ``lapose run`` — the pixels the pose network was given.

Written by ``lapose run`` beside ``poses.jsonl`` (one file per frame that has a pose record; NNNNNN
is the record's ``frame``, six digits); read by the Blender add-on's training export, which can
label an object with the mask the network sees at inference instead of the proxy mesh's silhouette
(docs/blender_addon.md, "Object masks: the run's own"; measured in docs/closed_loop.md, eighteenth
session).  Documented in ``docs/pose_format.md``.

Conventions:

* one-channel 16-bit PNG at the frame's full resolution (the record's ``width`` × ``height``);
* pixel value = the ``track_id`` of the instance (``poses.jsonl``) whose detection mask covers
  the pixel, 0 = no instance; track ids 1 … 65535;
* where two detection masks overlap, the instance with the higher detection ``score`` holds
  the pixel (the lower one keeps the rest of its mask).

API (numpy only; the add-on ships this module)::

    write_frame_masks(run_dir, frame, {track_id: (H, W) bool}, {track_id: score})   # atomic
    ids = read_frame_masks(run_dir, frame)        # (H, W) uint16, or None when the run wrote none
    mask = ids == track_id                        # one instance's pixels
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes
from .png import PngDecodeError, decode_png, encode_png

#: The run folder's sub-folder of instance masks.
MASKS_DIR = "masks"
#: Largest track id a mask file can hold (16-bit pixels; 0 is the background).
MAX_TRACK_ID = 65535


class InstanceMaskError(ValueError):
    """A mask file that is not a one-channel 16-bit PNG of the frame's size (the message names the file)."""


def mask_path(run_dir: str | os.PathLike, frame: int) -> Path:
    """``run_dir/masks/NNNNNN.png`` of frame index ``frame`` (poses.jsonl's ``frame``)."""
    return Path(run_dir) / MASKS_DIR / f"{int(frame):06d}.png"


def write_frame_masks(run_dir: str | os.PathLike, frame: int, masks: dict[int, np.ndarray],
                      scores: dict[int, float], size_hw: tuple[int, int] | None = None) -> Path:
    """Write one frame's instance masks (``{track_id: (H, W) bool}``) atomically; returns the path.

    Overlaps go to the higher ``scores[track_id]``.  ``size_hw`` gives the frame size for a frame
    without instances (an all-background file).  ``ValueError`` for a track id outside
    1 … 65535, masks of different sizes, or no size at all.
    """
    shapes = {np.asarray(m).shape for m in masks.values()}
    if size_hw is not None:
        shapes.add(tuple(int(v) for v in size_hw))
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"frame {frame}: instance masks need one (H, W) size, got {sorted(shapes)}")
    ids = np.zeros(next(iter(shapes)), dtype=np.uint16)
    for track_id in sorted(masks, key=lambda tid: (scores.get(tid, 0.0), -tid)):  # the highest score last
        if not 1 <= int(track_id) <= MAX_TRACK_ID:
            raise ValueError(f"frame {frame}: track id {track_id} does not fit a 16-bit mask (1 … {MAX_TRACK_ID})")
        ids[np.asarray(masks[track_id], dtype=bool)] = int(track_id)
    path = mask_path(run_dir, frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, encode_png(ids))
    return path


def read_frame_masks(run_dir: str | os.PathLike, frame: int,
                     size_hw: tuple[int, int] | None = None) -> np.ndarray | None:
    """(H, W) uint16 track ids of one frame (0 = background), or None when the run wrote no mask file.

    :class:`InstanceMaskError` when the file is not a one-channel 16-bit PNG, or (given
    ``size_hw``) not of that size.
    """
    path = mask_path(run_dir, frame)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    try:
        ids = decode_png(data)
    except PngDecodeError as exc:
        raise InstanceMaskError(f"{path}: {exc}") from None
    if ids.ndim != 2 or ids.dtype != np.uint16:
        raise InstanceMaskError(f"{path}: expected a one-channel 16-bit PNG of track ids, got "
                                f"{ids.dtype} with shape {ids.shape}")
    if size_hw is not None and ids.shape != tuple(size_hw):
        raise InstanceMaskError(f"{path}: {ids.shape[1]}x{ids.shape[0]} pixels, the frame is "
                                f"{size_hw[1]}x{size_hw[0]}")
    return ids


def remove_frame_masks(run_dir: str | os.PathLike, frames) -> int:
    """Delete the mask files of these frame indices where they exist (e.g. frames that failed on a
    resume); returns how many were removed."""
    removed = 0
    for frame in frames:
        path = mask_path(run_dir, frame)
        if path.is_file():
            path.unlink()
            removed += 1
    return removed
