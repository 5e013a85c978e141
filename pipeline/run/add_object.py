"""``lapose add-object``: estimate and track one object the detector missed, from a box on one frame.

Input: the ``poses.jsonl`` of an earlier run (its frames and camera), the frame index, a box
(x1, y1, x2, y2 pixels, x2/y2 exclusive) and the object's category.  The box is followed through
the frames and cut into masks (:mod:`.box_track`); those masks become the detections of a
normal ``lapose run`` (same model, same outputs) restricted to this one object, written to
``--out``: ``poses.jsonl`` holds a single track (id 1) that the Blender add-on adds to the scene
as a new proxy, ``added_object.json`` records the box, the frames it was followed to and the
COCO detections (RLE masks) that were posed.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapose.categories import CATEGORIES
from lapose.device import DEFAULT_DEVICE
from lapose.formats.atomic import atomic_write_bytes
from lapose.formats.coco import rle_encode
from lapose.formats.poses import read_poses

from .box_track import BoxTrackConfig, box_mask, check_box, follow_box
from .inputs import FrameReader, list_frames
from .config import RunConfig
from .runner import RunSummary, run_pipeline
from .tracking import TrackerConfig

RECORD_FILE = "added_object.json"


@dataclass(frozen=True)
class AddObjectConfig:
    """``poses``: an earlier run's poses.jsonl; ``frame``: frame index (poses.jsonl ``frame``) of ``box``
    (x1, y1, x2, y2 pixels); ``category``: NOCS category name; ``out``: output folder; ``input``: the
    frames (folder, video or glob; default: found from the image paths in ``poses``)."""

    poses: str
    frame: int
    box: tuple[float, float, float, float]
    category: str
    out: str
    input: str | None = None
    checkpoint: str | None = None
    scale_checkpoint: str | None = None
    device: str = DEFAULT_DEVICE
    overwrite: bool = False
    overlays: bool = True
    follow: BoxTrackConfig = field(default_factory=BoxTrackConfig)


def _frames_input(poses_path: str, frames) -> str:
    """The run input (folder or video) whose frames are the poses file's frames, by image path."""
    paths = {str(f.image_path(poses_path)) for f in frames}
    if any(f.video_frame is not None for f in frames):
        if len(paths) != 1:
            raise ValueError(f"{poses_path}: its frames come from several videos or files; give the input with --input")
        return paths.pop()
    folders = {os.path.dirname(p) for p in paths}
    if len(folders) != 1:
        raise ValueError(f"{poses_path}: its frames lie in {len(folders)} folders; give the input with --input")
    return folders.pop()


def _camera_file(frames, seed_record, folder: str) -> str:
    if any(np.abs(f.K - seed_record.K).max() > 1e-9 for f in frames):
        raise ValueError("the poses file's K changes between frames; add-object needs one camera")
    path = os.path.join(folder, "camera.json")
    Path(path).write_text(json.dumps({"K": np.asarray(seed_record.K).tolist(), "width": seed_record.width,
                                      "height": seed_record.height}))
    return path


def add_object(cfg: AddObjectConfig) -> tuple[RunSummary, dict]:
    """Follow ``cfg.box`` from ``cfg.frame``, pose the object on every frame it was followed to and write
    ``cfg.out``; returns the run summary and the record written to ``OUT/added_object.json``.

    Everything is checked (poses file, frame, box, category, input frames) before anything is written.
    """
    if cfg.category not in CATEGORIES:
        raise ValueError(f"--category {cfg.category!r} is not one of {', '.join(CATEGORIES)}")
    if not os.path.isfile(cfg.poses):
        raise FileNotFoundError(f"poses file {cfg.poses!r} does not exist")
    records = read_poses(cfg.poses)
    by_frame = {r.frame: r for r in records}
    if cfg.frame not in by_frame:
        raise ValueError(f"--frame {cfg.frame} is not a frame of {cfg.poses} (frames {records[0].frame}.."
                         f"{records[-1].frame})")
    seed_record = by_frame[cfg.frame]
    box = check_box(cfg.box, seed_record.width, seed_record.height)
    source = cfg.input or _frames_input(cfg.poses, records)
    refs = list_frames(source)
    positions = {ref.index: k for k, ref in enumerate(refs)}
    if cfg.frame not in positions:
        raise ValueError(f"--frame {cfg.frame} is not a frame of the input {source!r} ({len(refs)} frames)")
    with FrameReader() as reader:
        images = [reader.read(ref) for ref in refs]
    if images[positions[cfg.frame]].shape[:2] != (seed_record.height, seed_record.width):
        h, w = images[positions[cfg.frame]].shape[:2]
        raise ValueError(f"frame {cfg.frame} of {source!r} is {w}x{h} but {cfg.poses} says "
                         f"{seed_record.width}x{seed_record.height}: not the same footage")

    boxes = follow_box(images, positions[cfg.frame], box, cfg.follow)
    cat_id = CATEGORIES.index(cfg.category) + 1
    coco_images, annotations, followed = [], [], {}
    for k, b in boxes.items():
        ref = refs[k]
        mask = box_mask(images[k], b, cfg.follow.grabcut_iterations)
        name = os.path.basename(ref.path) if ref.video_frame is None else ref.name
        coco_images.append({"id": k + 1, "file_name": name, "width": int(mask.shape[1]), "height": int(mask.shape[0])})
        annotations.append({"id": len(annotations) + 1, "image_id": k + 1, "category_id": cat_id, "score": 1.0,
                            "segmentation": rle_encode(mask)})
        followed[ref.index] = [round(float(v), 2) for v in b]
    detections = {"images": coco_images, "annotations": annotations,
                  "categories": [{"id": i + 1, "name": n} for i, n in enumerate(CATEGORIES)]}
    # One object: every detection continues the one track, whatever its overlap with the previous one.
    tracker = TrackerConfig(min_iou=0.0, max_gap=len(refs), max_centre_shift=float("inf"), min_track_frames=1)
    with tempfile.TemporaryDirectory(prefix="lapose_add_object_") as tmp:
        det_path = os.path.join(tmp, "detections.json")
        Path(det_path).write_text(json.dumps(detections))
        run = RunConfig(input=source, out=cfg.out, checkpoint=cfg.checkpoint, scale_checkpoint=cfg.scale_checkpoint,
                        detections=det_path, camera=_camera_file(records, seed_record, tmp), tracker=tracker,
                        device=cfg.device, overlays=cfg.overlays, video=False, overwrite=cfg.overwrite,
                        progress="none")
        summary = run_pipeline(run)
    record = {"poses": os.path.abspath(cfg.poses), "input": os.path.abspath(source), "frame": cfg.frame,
              "box": list(box), "category": cfg.category, "followed_frames": sorted(followed),
              "boxes": {str(k): v for k, v in followed.items()}, "detections": detections}
    atomic_write_bytes(Path(cfg.out) / RECORD_FILE, (json.dumps(record) + "\n").encode())
    return summary, record
