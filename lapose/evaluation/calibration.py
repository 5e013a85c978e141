"""Fit the per-category depth calibration (:mod:`lapose.model.calibration`) from evaluation results.

The input is what ``lapose eval --split train`` writes with ground-truth masks (``results.pkl``:
NOCS results records with ``gt_bboxes`` and ``pred_bboxes``, and the poses' own confidences as
``pred_scores``), so the model runs through the one evaluation path.  Each
prediction is paired with the same-category ground truth whose 2D box overlaps it most (IoU ≥
0.5); with ground-truth masks that is the instance itself.  Test-split records are refused: a
calibration fitted on the images it is scored on would inflate the held-out figures.
"""
from __future__ import annotations

import json
import os

import numpy as np

from lapose.formats.nocs_results import read_results
from lapose.geometry.boxes import box_iou
from lapose.model.calibration import (CONFIDENCE_BINS, MIN_INSTANCES, DepthCalibration, confidence_bins,
                                     fit_depth_calibration)
from lapose.model.checkpoint import load_checkpoint, save_checkpoint

from .errors import normalise_rt

#: Box IoU a prediction needs with its ground truth to be used.
MIN_BOX_IOU = 0.5
#: First path component of held-out images in our datasets (``<split>_list.txt`` prefixes).
HELD_OUT_SPLITS = ("test",)


def calibration_pairs(records: list[dict], source: str = "results"
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(cat_index (N,), confidence (N,), t_norm_pred (N, 3), t_norm_gt (N, 3))`` of the matched
    instances of ``records`` (validated NOCS results records, e.g. from
    :func:`lapose.formats.nocs_results.read_results`); ``confidence`` is ``pred_scores``."""
    cats, conf, pred_t, gt_t = [], [], [], []
    for i, rec in enumerate(records):
        image = str(rec.get("image_path", ""))
        first = image.replace("\\", "/").split("/", 1)[0]
        if first in HELD_OUT_SPLITS:
            raise ValueError(f"{source}: record {i} is the held-out image {image!r}; fit the depth calibration on "
                             "training images (lapose eval --split train), never on the split it is scored on")
        if "pred_bboxes" not in rec or "gt_bboxes" not in rec:
            raise ValueError(f"{source}: record {i} has no 'pred_bboxes'/'gt_bboxes'; expected the results.pkl "
                             "of lapose eval")
        gt_ids, pred_ids = np.asarray(rec["gt_class_ids"]), np.asarray(rec["pred_class_ids"])
        gt_rt, pred_rt = normalise_rt(rec["gt_RTs"]), normalise_rt(rec["pred_RTs"])
        used: set[int] = set()
        for j, cls in enumerate(pred_ids):
            cands = [(box_iou(rec["pred_bboxes"][j], rec["gt_bboxes"][g]), g) for g in range(len(gt_ids))
                     if gt_ids[g] == cls and g not in used]
            if not cands or max(cands)[0] < MIN_BOX_IOU:
                continue
            g = max(cands)[1]
            used.add(g)
            cats.append(int(cls) - 1)
            conf.append(float(rec["pred_scores"][j]))
            pred_t.append(pred_rt[j, :3, 3])
            gt_t.append(gt_rt[g, :3, 3])
    return (np.asarray(cats, np.int64), np.asarray(conf, np.float64), np.asarray(pred_t, np.float64).reshape(-1, 3),
            np.asarray(gt_t, np.float64).reshape(-1, 3))


def fit_from_results(records: list[dict], source: str | os.PathLike = "results", bins: int = CONFIDENCE_BINS,
                     min_instances: int = MIN_INSTANCES) -> DepthCalibration:
    """:func:`lapose.model.calibration.fit_depth_calibration` of :func:`calibration_pairs` of ``records``.

    Raises ``ValueError`` when no category has ``bins · min_instances`` matched crops."""
    source = os.fspath(source)
    cats, conf, pred_t, gt_t = calibration_pairs(records, source)
    calibration = fit_depth_calibration(cats, conf, pred_t, gt_t, source=f"{source} ({len(records)} images)",
                                        bins=bins, min_instances=min_instances)
    if not any(calibration.instances):
        raise ValueError(f"{source}: no category has {bins * min_instances} matched instances ({bins} bins of "
                         f"{min_instances}; {len(cats)} matched in {len(records)} images); evaluate more training "
                         "images (lapose eval --split train --limit N)")
    return calibration


def calibrate_checkpoint(ckpt: str | os.PathLike, eval_dir: str | os.PathLike, out: str | os.PathLike,
                         bins: int = CONFIDENCE_BINS, min_instances: int = MIN_INSTANCES,
                         overwrite: bool = False) -> DepthCalibration:
    """Write ``out``: checkpoint ``ckpt`` plus the depth calibration fitted on ``eval_dir``.

    ``eval_dir`` is a ``lapose eval`` output folder (``results.pkl``, ``eval_summary.json``) of this
    very checkpoint on training images with ground-truth masks.  Everything is checked before
    anything is written; ``ckpt`` is only read, and ``out`` is written atomically (an existing
    ``out`` needs ``overwrite``).
    """
    ckpt, eval_dir, out = os.fspath(ckpt), os.fspath(eval_dir), os.fspath(out)
    if os.path.exists(out) and os.path.realpath(out) == os.path.realpath(ckpt):
        raise ValueError(f"--out {out} is the input checkpoint; write the calibrated model to a new file (the "
                         "input is never changed)")
    if os.path.exists(out) and not overwrite:
        raise FileExistsError(f"--out {out} already exists; pass --overwrite to replace it")
    if os.path.isdir(out):
        raise IsADirectoryError(f"--out {out} is a folder; expected a checkpoint file path")
    summary_path = os.path.join(eval_dir, "eval_summary.json")
    results_path = os.path.join(eval_dir, "results.pkl")
    for name, value in (("bins (--confidence-bins)", bins), ("min_instances (--min-instances)", min_instances)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    for path in (summary_path, results_path):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"--eval {eval_dir}: no {os.path.basename(path)}; expected the output folder of "
                                    "lapose eval --ckpt CKPT --split train")
    try:
        with open(summary_path, encoding="utf-8") as f:
            config = json.load(f)["config"]
        evaluated, split, detections = str(config["ckpt"]), str(config["split"]), str(config["detections"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{summary_path}: expected lapose eval's summary with config.ckpt and config.split "
                         f"({exc})") from None
    if split in HELD_OUT_SPLITS:
        raise ValueError(f"{summary_path}: the evaluation ran on the {split!r} split; fit the depth calibration "
                         "on training images (lapose eval --split train), never on the split it is scored on")
    if detections != "gt":
        raise ValueError(f"{summary_path}: the evaluation used detections ({detections}); fit the depth "
                         "calibration with ground-truth masks (lapose eval without --detections), whose scores are "
                         "the poses' own confidences")
    if not os.path.isfile(evaluated) or not os.path.samefile(evaluated, ckpt):
        raise ValueError(f"{summary_path}: the evaluation ran {evaluated}, not --ckpt {ckpt}; evaluate the "
                         "checkpoint you calibrate")
    loaded = load_checkpoint(ckpt)
    if not loaded.config.scale_agnostic:
        raise ValueError(f"{ckpt}: a metric-translation model (ablation B) has no t/d to calibrate")
    if loaded.depth_calibration is not None:
        raise ValueError(f"{ckpt} is already depth-calibrated ({loaded.depth_calibration.source}); calibrate the "
                         "uncalibrated checkpoint instead")
    calibration = fit_from_results(read_results(results_path), results_path, bins, min_instances)
    extra = dict(loaded.extra)
    extra["depth_calibrated_from"] = os.path.basename(ckpt)
    save_checkpoint(out, loaded.model, loaded.scale_net, extra=extra, depth_calibration=calibration)
    return calibration


def apply_to_results(records: list[dict], calibration: DepthCalibration) -> list[dict]:
    """Copies of ``records`` (uncalibrated poses with the poses' own confidences as ``pred_scores``) with
    ``calibration`` applied, as :func:`lapose.model.inference.forward_poses` would have: each
    prediction's translation (t = d·t/d) times its category and confidence bin's factor."""
    out = []
    for rec in records:
        rec = dict(rec)
        cats = np.asarray(rec["pred_class_ids"], np.int64) - 1
        conf = np.asarray(rec["pred_scores"], np.float64)
        rts = np.array(rec["pred_RTs"], dtype=np.float64, copy=True)
        if len(cats):
            bins = confidence_bins(np.asarray(calibration.edges, np.float64).reshape(len(calibration.edges), -1),
                                   cats, conf)
            factors = np.asarray(calibration.factors, np.float64)[cats, bins]
            rts[:, :3, 3] *= factors[:, None]
        rec["pred_RTs"] = rts
        out.append(rec)
    return out
