"""Instance detections (category, 2D box, mask, score) read from a file.

Two formats are accepted by :func:`load_detections`:

* **COCO-style instance JSON**: a dataset dict ``{"images": [...], "annotations": [...],
  "categories": [...]}`` or a results list ``[{"image_id", "category_id", "segmentation",
  "score"}, ...]``.  Masks are RLE (compressed string or uncompressed counts, column-major
  as in pycocotools) or polygons.  Categories are mapped by name onto the six NOCS
  categories (others are skipped and counted); without a ``categories`` table the
  ``category_id`` must be the NOCS class id 1..6.  Annotations reach frames through the
  image ``file_name`` (matched by file name or stem); in a results list without ``images``
  the ``image_id`` is the frame's number (``000012.png`` → 12) or else its 0-based index.
* **NOCS / DualPoseNet results pkl** (``../shared/docs/lapose_reference.md`` §6.1): one
  ``results_*.pkl`` per image with ``pred_class_ids`` (N,) 1..6, ``pred_bboxes`` (N, 4)
  y1, x1, y2, x2, ``pred_scores`` (N,), ``pred_masks`` (H, W, N) and ``image_path``; a folder
  of them, a single one, or one pkl holding a list of such dicts.  Files reach frames by
  the last component of ``image_path`` (``…/scene_1/0000`` ↔ ``0000_color.png``).  The
  ``gt_*`` fields are kept so that the NOCS export can be evaluated.

Everything is validated when the file is loaded, so a malformed file stops the run
before any work starts.  Masks are decoded again per frame, to keep memory flat.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from lapose.categories import CATEGORIES
from lapose.formats import nocs_dataset as nd
from lapose.formats import coco as coco_format
from lapose.formats.detections import DetectionsFormatError, InstanceDetection
from lapose.formats.nocs_results import load_results_pickle
from lapose.geometry import mask_to_bbox

from .inputs import FrameRef, natural_key


# ---------------------------------------------------------------------------- the set
@dataclass
class DetectionSet:
    """Detections of a sequence, decoded lazily per frame.

    ``loaders`` maps a frame index to a callable returning that frame's instances;
    ``extras`` holds per-frame pass-through fields (NOCS ``gt_*``); ``skipped`` counts
    annotations of non-NOCS categories that were ignored.
    """

    source: str
    kind: str
    loaders: dict[int, Callable[[], list[InstanceDetection]]]
    extras: dict[int, dict] = field(default_factory=dict)
    skipped: int = 0
    frame_size: tuple[int, int] | None = None  # (width, height) declared by the file, if any

    def for_frame(self, ref: FrameRef) -> list[InstanceDetection]:
        """Instances of frame ``ref`` (an empty list when the file has none for it)."""
        loader = self.loaders.get(ref.index)
        return loader() if loader is not None else []

    def extras_for(self, ref: FrameRef) -> dict:
        return self.extras.get(ref.index, {})


def _frame_lookup(frames: list[FrameRef]) -> dict[str, int]:
    """Names a file may use for a frame: file name, stem, stem without ``_color``."""
    lookup: dict[str, int] = {}
    for ref in frames:
        base = os.path.basename(ref.path) if ref.video_frame is None else ref.name
        stem = os.path.splitext(base)[0]
        for key in (base, stem, re.sub(r"_color$", "", stem)):
            lookup.setdefault(key, ref.index)
    return lookup


def _numeric_lookup(frames: list[FrameRef]) -> dict[int, int]:
    """Integer image id → frame index: numerically named frames use their number, else the index."""
    lookup = {}
    stems = [re.sub(r"_color$", "", os.path.splitext(os.path.basename(r.path))[0]) for r in frames]
    if all(s.isdigit() for s in stems) and frames[0].video_frame is None:
        for ref, stem in zip(frames, stems):
            lookup[int(stem)] = ref.index
    else:
        lookup = {ref.index: ref.index for ref in frames}
    return lookup


def _check_instance(det: InstanceDetection, where: str) -> InstanceDetection:
    if not 1 <= det.class_id <= len(CATEGORIES):
        raise DetectionsFormatError(f"{where}: class id {det.class_id} is not a NOCS class id 1..{len(CATEGORIES)}")
    if not np.isfinite(det.score):
        raise DetectionsFormatError(f"{where}: score {det.score} is not finite")
    return det


# ---------------------------------------------------------------------------- COCO JSON
def _coco_frames(coco: coco_format.CocoFile, frames: list[FrameRef]) -> tuple[dict[int, int], dict[int, tuple[int, int]]]:
    """(COCO image id → frame index, image id → (width, height)) of the images that are input frames."""
    if coco.images is None:
        return _numeric_lookup(frames), {}
    by_name = _frame_lookup(frames)
    image_to_frame: dict[int, int] = {}
    image_sizes: dict[int, tuple[int, int]] = {}
    unmatched = []
    for image in coco.images:
        base = os.path.basename(image.file_name)
        stem = os.path.splitext(base)[0]
        index = by_name.get(base, by_name.get(stem, by_name.get(re.sub(r"_color$", "", stem))))
        if index is None:
            unmatched.append(base)
            continue
        image_to_frame[image.id] = index
        size = coco_format.image_size(image, coco.path)
        if size is not None:
            image_sizes[image.id] = size
    if coco.images and not image_to_frame:
        raise DetectionsFormatError(f"{coco.path}: none of its {len(coco.images)} images matches an input frame by "
                                    f"file name (first: {unmatched[0]!r})")
    return image_to_frame, image_sizes


def _coco_loader(entries: list[tuple[coco_format.CocoAnnotation, int | None, int | None]]):
    def load() -> list[InstanceDetection]:
        out = []
        for ann, h, w in entries:
            mask = coco_format.decode_segmentation(ann.entry.get("segmentation"), h, w, ann.where)
            bbox = mask_to_bbox(mask)
            if bbox is None:
                continue  # an empty mask carries no instance
            out.append(InstanceDetection(ann.class_id, bbox, mask, float(ann.entry.get("score", 1.0))))
        return out
    return load


def _load_coco(path: str, data, frames: list[FrameRef]) -> DetectionSet:
    """Check a COCO file whole (:mod:`lapose.formats.coco`) against the frames; masks decode per frame."""
    coco = coco_format.read_coco(path, data)
    image_to_frame, image_sizes = _coco_frames(coco, frames)
    known_ids = {image.id for image in coco.images} if coco.images is not None else set()
    per_frame: dict[int, list] = {}
    skipped = [0]
    declared_size = None
    for ann in coco_format.annotations(coco, skipped):
        if ann.image_id not in image_to_frame:
            if coco.images is not None and ann.image_id not in known_ids:
                raise DetectionsFormatError(f"{ann.where}: image_id {ann.image_id} is not in 'images'")
            skipped[0] += 1
            continue
        w, h = image_sizes.get(ann.image_id, (None, None))
        mask = coco_format.decode_segmentation(ann.entry.get("segmentation"), h, w, ann.where)  # checked now
        if h is not None and mask.shape != (h, w):
            raise DetectionsFormatError(f"{ann.where}: mask is {mask.shape[1]}x{mask.shape[0]} but the image is {w}x{h}")
        declared_size = declared_size or (mask.shape[1], mask.shape[0])
        score = coco_format.annotation_score(ann.entry, ann.where)
        _check_instance(InstanceDetection(ann.class_id, np.zeros(4, np.int64), mask, score), ann.where)
        per_frame.setdefault(image_to_frame[ann.image_id], []).append((ann, h, w))
    loaders = {index: _coco_loader(entries) for index, entries in per_frame.items()}
    return DetectionSet(path, "coco", loaders, skipped=skipped[0], frame_size=declared_size)


# ---------------------------------------------------------------------------- NOCS pkl
_NOCS_PRED_KEYS = ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_masks")


def _validate_nocs(result, where: str) -> int:
    """Check one NOCS results dict; return its instance count."""
    if not isinstance(result, dict):
        raise DetectionsFormatError(f"{where}: expected a dict of NOCS results, got {type(result).__name__}")
    missing = [k for k in _NOCS_PRED_KEYS if k not in result]
    if missing:
        raise DetectionsFormatError(f"{where}: missing NOCS field(s) {', '.join(missing)}")
    ids = np.asarray(result["pred_class_ids"]).reshape(-1)
    n = len(ids)
    boxes = np.asarray(result["pred_bboxes"])
    scores = np.asarray(result["pred_scores"]).reshape(-1)
    masks = np.asarray(result["pred_masks"])
    if boxes.shape != (n, 4) and not (n == 0 and boxes.size == 0):
        raise DetectionsFormatError(f"{where}: pred_bboxes has shape {boxes.shape}, expected ({n}, 4)")
    if scores.shape != (n,):
        raise DetectionsFormatError(f"{where}: pred_scores has {scores.size} entries for {n} instances")
    if masks.ndim != 3 or (n and masks.shape[2] != n):
        raise DetectionsFormatError(f"{where}: pred_masks has shape {masks.shape}, expected (H, W, {n})")
    if not np.issubdtype(ids.dtype, np.number) or not np.all(np.isfinite(ids.astype(np.float64))) \
            or np.any(ids.astype(np.float64) != np.round(ids.astype(np.float64))):
        raise DetectionsFormatError(f"{where}: pred_class_ids must be integers 1..{len(CATEGORIES)}, got {ids.tolist()[:8]}")
    if not np.issubdtype(scores.dtype, np.number) or not np.all(np.isfinite(scores.astype(np.float64))):
        raise DetectionsFormatError(f"{where}: pred_scores must be finite numbers, got {scores.tolist()[:8]}")
    bad = [int(c) for c in ids if not 1 <= int(c) <= len(CATEGORIES)]
    if bad:
        raise DetectionsFormatError(f"{where}: pred_class_ids {bad} are not NOCS class ids 1..{len(CATEGORIES)}")
    return n


def _nocs_instances(result: dict) -> list[InstanceDetection]:
    masks = np.asarray(result["pred_masks"]).astype(bool)
    out = []
    for i, (cid, score) in enumerate(zip(np.asarray(result["pred_class_ids"]).reshape(-1),
                                         np.asarray(result["pred_scores"]).reshape(-1))):
        mask = masks[:, :, i]
        bbox = mask_to_bbox(mask)
        if bbox is None:
            continue
        out.append(InstanceDetection(int(cid), bbox, mask, float(score)))
    return out


def _read_pkl(path: str):
    """Unpickle with the NOCS results module's restricted unpickler (plain containers + numpy only)."""
    try:
        return load_results_pickle(Path(path))
    except ValueError as exc:
        raise DetectionsFormatError(str(exc)) from exc


def _nocs_name(result: dict, fallback: str) -> str:
    image_path = str(result.get("image_path", "")) or fallback
    stem = os.path.splitext(os.path.basename(image_path.rstrip("/")))[0]
    return re.sub(r"^results_(test|val|train)_", "", re.sub(r"_color$", "", stem))


def _load_nocs(path: str, frames: list[FrameRef]) -> DetectionSet:
    # (name, loader of the dict, dict-once-for-validation) per image
    items: list[tuple[str, Callable[[], dict], dict]] = []
    if os.path.isdir(path):
        files = sorted((f for f in os.listdir(path) if f.endswith(".pkl")), key=natural_key)
        if not files:
            raise DetectionsFormatError(f"{path}: folder holds no .pkl files")
        for f in files:
            full = os.path.join(path, f)
            result = _read_pkl(full)
            _validate_nocs(result, full)
            # keep only the mask shape in memory; masks are read again per frame
            light = {k: v for k, v in result.items() if k != "pred_masks"}
            light["pred_masks"] = np.empty(np.asarray(result["pred_masks"]).shape[:2] + (0,), bool)
            light["_n"] = len(np.asarray(result["pred_class_ids"]).reshape(-1))
            items.append((_nocs_name(result, f), lambda full=full: _read_pkl(full), light))
    else:
        data = _read_pkl(path)
        results = data if isinstance(data, list) else [data]
        for i, result in enumerate(results):
            items.append((_nocs_name(result, f"{i}") if isinstance(result, dict) else str(i),
                          lambda result=result: result, result))
    extras: dict[int, dict] = {}
    for name, _, result in items:
        if "_n" not in result:
            _validate_nocs(result, f"{path} ({name})")
    lookup = _frame_lookup(frames)
    matched = [lookup.get(name) for name, _, _ in items]
    if all(m is None for m in matched):
        if len(items) != len(frames):
            raise DetectionsFormatError(f"{path}: no image_path matches an input frame name and it holds "
                                        f"{len(items)} images for {len(frames)} frames, so they cannot be paired")
        matched = list(range(len(frames)))  # same count, natural order
    loaders, frame_size = {}, None
    for (name, load, result), index in zip(items, matched):
        if index is None:
            continue
        if index in loaders:
            raise DetectionsFormatError(f"{path}: two results name the same frame {name!r}")
        loaders[index] = lambda load=load: _nocs_instances(load())
        extras[index] = {k: v for k, v in result.items() if k not in ("pred_masks", "_n")}
        h, w = np.asarray(result["pred_masks"]).shape[:2]
        frame_size = frame_size or (w, h)
    return DetectionSet(path, "nocs", loaders, extras, frame_size=frame_size)


# ---------------------------------------------------------------------------- entry point
def load_detections(path: str, frames: list[FrameRef]) -> DetectionSet:
    """Load and validate a detections file or folder for ``frames``.

    Raises ``FileNotFoundError`` for a missing path and :class:`DetectionsFormatError`
    (a ``ValueError``) naming the problem for anything malformed.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"detections {path!r} do not exist")
    if os.path.isdir(path) or path.endswith((".pkl", ".pickle")):
        return _load_nocs(path, frames)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DetectionsFormatError(f"{path}: not valid JSON ({exc}); expected COCO instance JSON or a NOCS pkl")
    return _load_coco(path, data, frames)


# ---------------------------------------------------------------------------- GT masks
def gt_prefix(ref: FrameRef) -> str | None:
    """NOCS-layout prefix holding this frame's ground-truth mask and meta, or None.

    Looked for beside the frame (``0003_color.png`` → ``0003_mask.png``) and in a sibling
    ``nocs/`` folder (the ``lapose data sequence`` layout: ``frames/000003.png`` →
    ``nocs/000003_mask.png``).
    """
    if ref.video_frame is not None:
        return None
    folder = os.path.dirname(os.path.abspath(ref.path))
    stem = re.sub(r"_color$", "", os.path.splitext(os.path.basename(ref.path))[0])
    for base in (folder, os.path.join(os.path.dirname(folder), "nocs")):
        prefix = os.path.join(base, stem)
        if os.path.isfile(prefix + "_mask.png") and os.path.isfile(prefix + "_meta.txt"):
            return prefix
    return None


def gt_label_extras(label: dict) -> dict:
    """NOCS results ``gt_*`` fields from a ``_label.pkl`` (poses = sRT, extents of unit diagonal)."""
    scales = np.asarray(label["size"], np.float64).reshape(-1, 3)
    if not np.all(np.linalg.norm(scales, axis=1) > 0):  # train labels without 'size'
        return {}
    return {"gt_class_ids": np.asarray(label["class_ids"], np.int64),
            "gt_RTs": np.asarray(label["poses"], np.float64).reshape(-1, 4, 4),
            "gt_scales": scales,
            "gt_handle_visibility": np.asarray(label.get("handle_visibility", np.ones(len(scales))), np.int64),
            "gt_bboxes": np.asarray(label["bboxes"], np.int64).reshape(-1, 4)}


def load_gt_detections(frames: list[FrameRef]) -> DetectionSet:
    """Detections from the ground-truth masks of a NOCS-layout sequence (score 1, distractors skipped).

    The ``_label.pkl`` poses, when present, become the NOCS export's ``gt_*`` fields, so the
    run can be scored with ``lapose metrics``.  Raises ``ValueError`` when no frame has GT.
    """
    loaders, extras = {}, {}
    for ref in frames:
        prefix = gt_prefix(ref)
        if prefix is None:
            continue

        def load(prefix=prefix) -> list[InstanceDetection]:
            mask = nd.read_mask(prefix + "_mask.png")
            out = []
            for row in nd.read_meta(prefix + "_meta.txt"):
                if not 1 <= row.cls_id <= len(CATEGORIES):
                    continue
                m = mask == row.inst_id
                bbox = mask_to_bbox(m)
                if bbox is not None:
                    out.append(InstanceDetection(int(row.cls_id), bbox, m, 1.0))
            return out
        loaders[ref.index] = load
        if os.path.isfile(prefix + "_label.pkl"):
            extras[ref.index] = gt_label_extras(nd.read_label(prefix + "_label.pkl"))
    if not loaders:
        raise ValueError("--gt-masks: no frame has a ground-truth <name>_mask.png and <name>_meta.txt beside it "
                         "or in a sibling nocs/ folder")
    return DetectionSet("gt-masks", "gt", loaders, extras)
