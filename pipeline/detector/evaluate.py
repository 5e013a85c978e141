"""COCO-style detector quality (``lapose eval-detector``), computed by pycocotools.

Ground truth comes from NOCS-layout images (``<prefix>_color.png|jpg``, ``_mask.png``,
``_meta.txt``; distractors are not targets); the detector's instances become COCO results
(RLE masks, xywh boxes in pixels).  ``COCOeval`` gives box and mask AP averaged over IoU
0.50:0.95 (``AP``), at 0.50 (``AP50``) and 0.75 (``AP75``), overall and per category.
Precision/recall at one score threshold (the pipeline's ``--min-score``) are read from the
same ``COCOeval`` matching at IoU 0.5 (area 'all', up to 100 detections per image), so the
two figures never disagree on what a hit is.  A category with no ground truth has
``null`` AP (COCO's -1) and is left out of the mean.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import time
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from lapose.categories import CATEGORIES
from lapose.device import DEFAULT_DEVICE
from lapose.formats.atomic import atomic_write_bytes

from .data import find_prefixes, load_targets, split_prefixes
from .inference import Detector

#: Score below which ``lapose run`` drops the built-in detector's instances (its ``--min-score`` default).
DEFAULT_MIN_SCORE = 0.3
METRICS_FILE = "detector_metrics.json"


class _Detects(Protocol):
    def detect(self, images: Sequence[np.ndarray]) -> list[list]: ...


@dataclass(frozen=True)
class DetectorEvalConfig:
    """``lapose eval-detector``: ``ckpt`` detector checkpoint, ``data`` NOCS-layout folder, ``out``
    folder receiving ``detector_metrics.json``; ``val_fraction``/``seed`` re-create the held-out split
    of ``lapose train-detector`` (None: every image under ``data``); ``limit``: first N images only."""

    ckpt: str
    data: str
    out: str
    min_score: float = DEFAULT_MIN_SCORE
    val_fraction: float | None = None
    seed: int = 0
    limit: int | None = None
    device: str = DEFAULT_DEVICE


def _bbox_xywh(mask: np.ndarray) -> list[float]:
    ys, xs = np.nonzero(mask)
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1 - xs.min()), float(ys.max() + 1 - ys.min())]


def _rle(mask: np.ndarray) -> dict:
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode("ascii")
    return rle


def coco_ground_truth_and_results(detector: _Detects, prefixes: list[str]) -> tuple[dict, list[dict]]:
    """(COCO ground-truth dataset dict, COCO results list) of ``detector`` on ``prefixes``."""
    images, annotations, results = [], [], []
    for image_id, prefix in enumerate(prefixes, 1):
        rgb, instances = load_targets(prefix)
        h, w = rgb.shape[:2]
        images.append({"id": image_id, "file_name": prefix, "width": w, "height": h})
        for class_id, mask in instances:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": class_id,
                                "segmentation": _rle(mask), "bbox": _bbox_xywh(mask), "area": float(mask.sum()),
                                "iscrowd": 0})
        for det in detector.detect([rgb])[0]:
            if not det.mask.any():
                continue
            results.append({"image_id": image_id, "category_id": int(det.class_id), "segmentation": _rle(det.mask),
                            "bbox": _bbox_xywh(det.mask), "score": float(det.score)})
    categories = [{"id": i, "name": name} for i, name in enumerate(CATEGORIES, 1)]
    return {"images": images, "annotations": annotations, "categories": categories}, results


def _none_if_missing(value: float) -> float | None:
    return None if value < 0 else float(value)


def _ap_at(precision: np.ndarray, iou_index: int | slice) -> float:
    """Mean of COCO's precision array over recall, IoU and categories, ignoring -1 (no ground truth)."""
    values = precision[iou_index]
    values = values[values > -1]
    return float(values.mean()) if values.size else -1.0


def _precision_recall_at(ev, min_score: float) -> dict:
    """Precision/recall at score >= ``min_score``, IoU 0.5, area 'all', from ``COCOeval.evalImgs``."""
    t = int(np.argmin(np.abs(ev.params.iouThrs - 0.5)))
    tp = fp = n_gt = 0
    for item in ev.evalImgs:
        if item is None or item["aRng"] != ev.params.areaRng[0]:
            continue
        n_gt += int(np.count_nonzero(~np.asarray(item["gtIgnore"], bool)))
        scores = np.asarray(item["dtScores"], float)
        matched = np.asarray(item["dtMatches"])[t] > 0 if len(scores) else np.zeros(0, bool)
        ignored = np.asarray(item["dtIgnore"])[t].astype(bool) if len(scores) else np.zeros(0, bool)
        keep = (scores >= min_score) & ~ignored
        tp += int(np.count_nonzero(matched & keep))
        fp += int(np.count_nonzero(~matched & keep))
    return {"precision": tp / (tp + fp) if tp + fp else 0.0, "recall": tp / n_gt if n_gt else 0.0,
            "true_positives": tp, "false_positives": fp, "instances": n_gt}


def coco_metrics(gt: dict, results: list[dict], min_score: float = DEFAULT_MIN_SCORE) -> dict:
    """``{"box": {...}, "mask": {...}}`` with AP, AP50, AP75, per_class and precision/recall at ``min_score``."""
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress and tables
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(results) if results else None
    out = {}
    for name, iou_type in (("box", "bbox"), ("mask", "segm")):
        if coco_dt is None:  # nothing detected: every AP is 0 where there is ground truth
            present = sorted({a["category_id"] for a in gt["annotations"]})
            zero = {"AP": 0.0, "AP50": 0.0, "AP75": 0.0}
            out[name] = {**zero, "per_class": {CATEGORIES[c - 1]: dict(zero) for c in present},
                         "at_min_score": {"min_score": min_score, "precision": 0.0, "recall": 0.0,
                                          "true_positives": 0, "false_positives": 0,
                                          "instances": len(gt["annotations"])}}
            continue
        ev = COCOeval(coco_gt, coco_dt, iou_type)
        with contextlib.redirect_stdout(io.StringIO()):
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
        # precision: (IoU thresholds, recall points, categories, area ranges, max dets); area 'all', 100 dets.
        precision = ev.eval["precision"][:, :, :, 0, -1]
        i50 = int(np.argmin(np.abs(ev.params.iouThrs - 0.5)))
        i75 = int(np.argmin(np.abs(ev.params.iouThrs - 0.75)))
        per_class = {}
        for k, cat_id in enumerate(ev.params.catIds):
            p = precision[:, :, k]
            ap = _ap_at(p, slice(None))
            if ap < 0:
                continue  # no ground truth of this category
            per_class[CATEGORIES[cat_id - 1]] = {"AP": ap, "AP50": _none_if_missing(_ap_at(p, i50)),
                                                 "AP75": _none_if_missing(_ap_at(p, i75))}
        stats = ev.stats  # [AP, AP50, AP75, ...] as COCO prints them
        out[name] = {"AP": _none_if_missing(stats[0]), "AP50": _none_if_missing(stats[1]),
                     "AP75": _none_if_missing(stats[2]), "per_class": per_class,
                     "at_min_score": {"min_score": min_score, **_precision_recall_at(ev, min_score)}}
    return out


def evaluate_detector(detector: _Detects, prefixes: list[str], min_score: float = DEFAULT_MIN_SCORE) -> dict:
    """COCO box and mask metrics of ``detector`` on NOCS-layout ``prefixes`` (see the module docstring)."""
    gt, results = coco_ground_truth_and_results(detector, prefixes)
    metrics = coco_metrics(gt, results, min_score)
    metrics.update(images=len(prefixes), instances=len(gt["annotations"]), detections=len(results))
    return metrics


def select_prefixes(data: str, val_fraction: float | None, seed: int, limit: int | None) -> list[str]:
    """Images of ``data`` to score: all, or the held-out split ``lapose train-detector`` made with the same
    ``val_fraction`` and ``seed``; then the first ``limit``."""
    if val_fraction is not None and not 0.0 < val_fraction < 1.0:
        raise ValueError(f"--val-fraction must be in (0, 1), got {val_fraction}")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1, got {limit}")
    prefixes = find_prefixes(data)
    if val_fraction is not None:
        prefixes = split_prefixes(prefixes, val_fraction, seed)[1]
        if not prefixes:
            raise ValueError(f"--val-fraction {val_fraction} of {data} holds no image")
    return prefixes[:limit] if limit is not None else prefixes


def run_detector_eval(cfg: DetectorEvalConfig) -> dict:
    """Score ``cfg.ckpt`` and write ``cfg.out/detector_metrics.json`` atomically; returns what it wrote.

    Inputs are checked (checkpoint, data, options) before anything is written.
    """
    if not 0.0 <= cfg.min_score <= 1.0:
        raise ValueError(f"--min-score must be in [0, 1], got {cfg.min_score}")
    prefixes = select_prefixes(cfg.data, cfg.val_fraction, cfg.seed, cfg.limit)
    try:
        detector = Detector.from_checkpoint(cfg.ckpt, device=cfg.device)
    except ValueError as exc:
        raise ValueError(f"cannot use detector checkpoint {cfg.ckpt!r}: {exc}") from exc
    if os.path.exists(cfg.out) and not os.path.isdir(cfg.out):
        raise ValueError(f"--out {cfg.out!r} exists and is not a folder")
    start = time.perf_counter()
    metrics = evaluate_detector(detector, prefixes, cfg.min_score)
    seconds = time.perf_counter() - start
    report = {**metrics, "checkpoint": os.path.abspath(cfg.ckpt), "data": os.path.abspath(cfg.data),
              "split": {"val_fraction": cfg.val_fraction, "seed": cfg.seed} if cfg.val_fraction else "all",
              "limit": cfg.limit, "seconds": round(seconds, 2),
              "evaluator": "pycocotools COCOeval (AP = mean over IoU 0.50:0.95, area all, 100 detections)"}

    os.makedirs(cfg.out, exist_ok=True)
    atomic_write_bytes(os.path.join(cfg.out, METRICS_FILE), (json.dumps(report, indent=1) + "\n").encode())
    return report


def format_report(report: dict) -> str:
    """Human-readable table of :func:`run_detector_eval`'s report."""
    lines = [f"detector on {report['images']} images, {report['instances']} instances, "
             f"{report['detections']} detections"]
    fmt = lambda v: "  -  " if v is None else f"{v:.3f}"  # noqa: E731
    for name in ("box", "mask"):
        m = report[name]
        at = m["at_min_score"]
        lines.append(f"  {name:4s}: AP {fmt(m['AP'])}  AP50 {fmt(m['AP50'])}  AP75 {fmt(m['AP75'])}; at score >= "
                     f"{at['min_score']:g} (IoU 0.5): precision {at['precision']:.3f}, recall {at['recall']:.3f}")
        lines.append("        per class AP50: " + ", ".join(f"{k} {fmt(v['AP50'])}" for k, v in m["per_class"].items()))
    return "\n".join(lines)
