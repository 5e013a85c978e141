"""How well predicted box shapes follow the true ones: per-class agreement of size/d.

NIoU mostly rewards a box close to the class-mean shape, so a size head that has collapsed to the
class mean still scores; this module measures the collapse itself.  Works on ground-truth-mask
results (``lapose eval`` without detections), where prediction j belongs to ground truth j.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from lapose.categories import CATEGORIES


def _unit(scales: np.ndarray) -> np.ndarray:
    """Box extents (N, 3) → extents / diagonal (size/d, unit norm)."""
    return scales / np.linalg.norm(scales, axis=1, keepdims=True)


def size_agreement(records: Iterable[Mapping]) -> dict[str, dict]:
    """Per category: ``n``, ``true_std`` / ``pred_std`` (3,) spreads of size/d, ``corr`` (3,) the
    Pearson correlation of predicted with true size/d per axis (NaN with no spread), and
    ``mean_abs_error`` (3,) of size/d.  Axes are the NOCS box axes x, y (up), z.

    Raises ``ValueError`` when a record's predictions do not pair with its ground truths (a
    detection result: match them first).
    """
    true: dict[str, list[np.ndarray]] = {c: [] for c in CATEGORIES}
    pred: dict[str, list[np.ndarray]] = {c: [] for c in CATEGORIES}
    for i, record in enumerate(records):
        gt_ids = np.asarray(record["gt_class_ids"]).reshape(-1)
        pred_ids = np.asarray(record["pred_class_ids"]).reshape(-1)
        if gt_ids.shape != pred_ids.shape or not np.array_equal(gt_ids, pred_ids):
            raise ValueError(f"record {i}: predictions do not pair with the ground truths (class ids "
                             f"{pred_ids.tolist()} vs {gt_ids.tolist()}); size_agreement needs ground-truth-mask "
                             "results")
        if not len(gt_ids):
            continue
        g = _unit(np.asarray(record["gt_scales"], dtype=np.float64).reshape(-1, 3))
        p = _unit(np.asarray(record["pred_scales"], dtype=np.float64).reshape(-1, 3))
        for j, class_id in enumerate(gt_ids):
            name = CATEGORIES[int(class_id) - 1]
            true[name].append(g[j])
            pred[name].append(p[j])
    out: dict[str, dict] = {}
    for name in CATEGORIES:
        if not true[name]:
            continue
        g, p = np.stack(true[name]), np.stack(pred[name])
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = [float(np.corrcoef(g[:, k], p[:, k])[0, 1]) if len(g) > 1 and g[:, k].std() > 0
                    and p[:, k].std() > 0 else float("nan") for k in range(3)]
        out[name] = {"n": len(g), "true_std": g.std(0).tolist(), "pred_std": p.std(0).tolist(), "corr": corr,
                     "mean_abs_error": np.abs(g - p).mean(0).tolist()}
    return out
