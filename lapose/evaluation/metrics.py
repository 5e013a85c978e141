"""LaPose's corrected NOCS metrics over a set of NOCS-format results records (docs/metrics.md).

:func:`evaluate_results` returns the ``metrics.json`` layout::

    {"abs":  {"mAP": {IoU25, IoU50, IoU75, 5deg5cm, 10deg5cm, 10deg10cm, 10deg, 10cm},
              "per_class": {"bottle": {...}, ..., "mug": {...}}},
     "norm": {"mAP": {NIoU25, NIoU50, NIoU75, 5deg0.2d, 10deg0.2d, 10deg0.5d, 10deg, 0.2d, 0.5d},
              "per_class": {...}},
     "legacy_nocs": {"abs": {...}, "norm": {...}}}

APs are in percent, unrounded; a class without ground truth gives ``None`` (NaN), and so does
the mean (the unweighted mean over the 6 classes, as NOCS).  ``abs`` uses the metric poses,
``norm`` the scale-agnostic ones (every RT divided by its own cbrt(det)).  ``legacy_nocs`` is
the original NOCS protocol (:data:`LEGACY_NOCS`) on the same two passes, for comparison with
older papers only.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

import numpy as np

from lapose.categories import CATEGORIES, NUM_CATEGORIES, Y_SYMMETRIC
from lapose.evaluation import curves as curves_mod
from lapose.evaluation.ap import descending_score_order, voc_ap
from lapose.evaluation.curves import plot_ap_curves
from lapose.evaluation.errors import normalise_rt, rotation_error_deg, translation_error
from lapose.evaluation.iou import SYMMETRY_STEPS, IouMethod, pose_iou_3d
from lapose.evaluation.matching import ANY_ROTATION_DEG, greedy_iou_match, greedy_pose_match
from lapose.formats.atomic import atomic_write_bytes
from lapose.formats.nocs_results import read_results, validate_record

PassName = Literal["abs", "norm"]

@dataclass(frozen=True)
class MetricsConfig:
    """How the metrics are computed.  The defaults are LaPose's corrected protocol.

    iou_method: ``"hull"`` (corrected, camera-axis hull) or ``"legacy_axis0"`` (the NOCS bug).
    filter_gt_for_pose: False (LaPose) keeps every GT in the pose APs; True (NOCS, SPD, DMSR)
        drops GTs not matched at ``pose_iou_gate``, so missed objects leave the denominator.
    pose_iou_gate: pose APs only use predictions matched at IoU > this (strict).
    shift_sentinel: the translation threshold of the metrics without a translation limit
        (``10deg``): LaPose 100000 (unlimited), NOCS 100 (cm, or 1.0 d in the normalised pass).
    clip_arccos: clip the arccos argument of the rotation error to [−1, 1].  NOCS and LaPose do
        not: a rounding-induced NaN then passes every threshold but is visited last in the
        θ + Δ ordering (docs/metrics.md, "Deviations").
    symmetry_steps: prediction rotations about y tried for symmetric objects (18° steps).
    """

    iou_method: IouMethod = "hull"
    filter_gt_for_pose: bool = False
    pose_iou_gate: float = 0.1
    shift_sentinel: float = 100000.0
    clip_arccos: bool = True
    symmetry_steps: int = SYMMETRY_STEPS

    def __post_init__(self) -> None:
        if self.iou_method not in ("hull", "legacy_axis0"):
            raise ValueError(f"iou_method must be 'hull' or 'legacy_axis0', got {self.iou_method!r}")
        if not 0.0 <= self.pose_iou_gate < 1.0:
            raise ValueError(f"pose_iou_gate must be in [0, 1), got {self.pose_iou_gate}")
        if self.symmetry_steps < 1:
            raise ValueError("symmetry_steps must be >= 1")


#: LaPose's corrected metrics (the paper's tables), with the arccos argument clipped.
LAPOSE = MetricsConfig()
#: The original NOCS protocol: axis-0 IoU, GT-filtered pose APs, sentinel 100.  The arccos is
#: clipped (as in the SPD family most older papers used): unclipped, a perfect prediction whose
#: argument rounds just above 1 gets θ = NaN, its own GT sorts *last* (NaN θ + Δ) and it can take
#: another nearby GT of its class, so perfect float32 results would not score 100.
LEGACY_NOCS = MetricsConfig(iou_method="legacy_axis0", filter_gt_for_pose=True, shift_sentinel=100.0)

#: Named IoU metrics: key → IoU threshold.
IOU_METRICS: dict[PassName, dict[str, float]] = {
    "abs": {"IoU25": 0.25, "IoU50": 0.5, "IoU75": 0.75},
    "norm": {"NIoU25": 0.25, "NIoU50": 0.5, "NIoU75": 0.75},
}
#: Named pose metrics: key → (degrees, shift); shift in cm (abs) or hundredths of d (norm);
#: ``None`` stands for the config's ``shift_sentinel``.
POSE_METRICS: dict[PassName, dict[str, tuple[float, float | None]]] = {
    "abs": {"5deg5cm": (5, 5), "10deg5cm": (10, 5), "10deg10cm": (10, 10), "10deg": (10, None),
            "10cm": (ANY_ROTATION_DEG, 10)},
    "norm": {"5deg0.2d": (5, 20), "10deg0.2d": (10, 20), "10deg0.5d": (10, 50), "10deg": (10, None),
             "0.2d": (ANY_ROTATION_DEG, 20), "0.5d": (ANY_ROTATION_DEG, 50)},
}
#: Key order of each pass in metrics.json.
METRIC_KEYS: dict[PassName, tuple[str, ...]] = {
    "abs": ("IoU25", "IoU50", "IoU75", "5deg5cm", "10deg5cm", "10deg10cm", "10deg", "10cm"),
    "norm": ("NIoU25", "NIoU50", "NIoU75", "5deg0.2d", "10deg0.2d", "10deg0.5d", "10deg", "0.2d", "0.5d"),
}


# --------------------------------------------------------------------------------------------
# Flattened records
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FlatResults:
    """All records flattened into arrays (index ``img`` = record number, ``cls`` = 1..6)."""

    gt_img: np.ndarray
    gt_cls: np.ndarray
    gt_RT: np.ndarray
    gt_scales: np.ndarray
    gt_visible_handle: np.ndarray
    pred_img: np.ndarray
    pred_cls: np.ndarray
    pred_score: np.ndarray
    pred_RT: np.ndarray
    pred_scales: np.ndarray
    n_images: int

    @classmethod
    def from_records(cls, records: Iterable[Mapping], validate: bool = True) -> "FlatResults":
        recs = [validate_record(r, "records", i) if validate else r for i, r in enumerate(records)]

        def cat(key: str, tail: tuple[int, ...], dtype) -> np.ndarray:
            parts = [np.asarray(r[key], dtype=dtype).reshape((-1,) + tail) for r in recs]
            return np.concatenate(parts) if parts else np.zeros((0,) + tail, dtype=dtype)

        def img(key: str) -> np.ndarray:
            parts = [np.full(len(r[key]), i, dtype=np.int64) for i, r in enumerate(recs)]
            return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

        gt_cls = cat("gt_class_ids", (), np.int64)
        visibility = [np.asarray(r.get("gt_handle_visibility", np.ones(len(r["gt_class_ids"]))), dtype=np.int64)
                      for r in recs]
        return cls(
            gt_img=img("gt_class_ids"), gt_cls=gt_cls,
            gt_RT=cat("gt_RTs", (4, 4), np.float64), gt_scales=cat("gt_scales", (3,), np.float64),
            gt_visible_handle=(np.concatenate(visibility) if visibility else np.zeros(0, np.int64)) != 0,
            pred_img=img("pred_class_ids"), pred_cls=cat("pred_class_ids", (), np.int64),
            pred_score=cat("pred_scores", (), np.float64),
            pred_RT=cat("pred_RTs", (4, 4), np.float64), pred_scales=cat("pred_scales", (3,), np.float64),
            n_images=len(recs))

    def normalised(self) -> "FlatResults":
        """The scale-agnostic copy: every RT[:3, :] divided by its own cbrt(det RT[:3, :3])."""
        return replace(self, gt_RT=normalise_rt(self.gt_RT), pred_RT=normalise_rt(self.pred_RT))


# --------------------------------------------------------------------------------------------
# One pass: APs at arbitrary IoU thresholds and (degree, shift) pairs
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PassAPs:
    """APs (fractions) of one pass: ``iou`` (6, T) and ``pose`` (6, P) in category order."""

    iou_thresholds: np.ndarray
    pose_pairs: np.ndarray
    iou: np.ndarray
    pose: np.ndarray
    n_gt: np.ndarray  # (6,) ground truths per class
    n_pred: np.ndarray  # (6,) predictions per class
    n_pose_gt: np.ndarray  # (6,) GTs in the pose-AP denominator
    n_pose_pred: np.ndarray  # (6,) predictions kept for the pose APs (matched at the gate)


def _pow2(n: np.ndarray) -> np.ndarray:
    return (1 << np.ceil(np.log2(np.maximum(n, 1))).astype(np.int64)).astype(np.int64)


def _padded(index_lists: np.ndarray, starts: np.ndarray, counts: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(G, width) indices into ``index_lists`` rows [start, start+count), padded with 0; and the validity mask."""
    offsets = np.arange(width)[None, :]
    valid = offsets < counts[:, None]
    positions = np.where(valid, starts[:, None] + offsets, 0)
    return index_lists[positions] if len(index_lists) else np.zeros_like(positions), valid


def _rank_within_groups(grouped: np.ndarray, group_key: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """``grouped`` (indices sorted by group, input order within) with every group's run re-ordered
    by :func:`descending_score_order` of its scores."""
    out = grouped.copy()
    keys = group_key[grouped]
    bounds = np.flatnonzero(np.diff(keys)) + 1
    for run in np.split(np.arange(len(grouped)), bounds):
        if len(run) > 1:
            members = grouped[run]
            out[run] = members[descending_score_order(scores[members])]
    return out


def compute_pass_aps(flat: FlatResults, iou_thresholds, pose_pairs, config: MetricsConfig = LAPOSE) -> PassAPs:
    """APs of every class at each IoU threshold and each (degrees, shift) pair, in one sweep.

    Matching is per (image, class) group: IoU matching independently per threshold; then the
    predictions matched at ``config.pose_iou_gate`` (which is always computed) enter the pose
    matching against all GTs of the group (or only the gate-matched GTs when
    ``config.filter_gt_for_pose``).  Everything is pooled per class over the dataset and scored
    with :func:`lapose.evaluation.ap.voc_ap`.
    """
    user_thresholds = np.atleast_1d(np.asarray(iou_thresholds, dtype=np.float64))
    thresholds = np.concatenate([user_thresholds, [config.pose_iou_gate]])
    gate_index = len(thresholds) - 1
    pairs = np.asarray(pose_pairs, dtype=np.float64).reshape(-1, 2)
    T, P = len(thresholds), len(pairs)
    n_gt_all, n_pred_all = len(flat.gt_cls), len(flat.pred_cls)

    # Predictions grouped by (image, class) in input order, then each group ranked as the public
    # code ranks it (np.argsort(scores)[::-1] of the group's scores), so ties match it exactly.
    pred_order = _rank_within_groups(np.lexsort((np.arange(n_pred_all), flat.pred_cls, flat.pred_img)),
                                     flat.pred_img * (NUM_CATEGORIES + 1) + flat.pred_cls, flat.pred_score)
    gt_order = np.lexsort((np.arange(n_gt_all), flat.gt_cls, flat.gt_img))
    pred_key = (flat.pred_img * (NUM_CATEGORIES + 1) + flat.pred_cls)[pred_order]
    gt_key = (flat.gt_img * (NUM_CATEGORIES + 1) + flat.gt_cls)[gt_order]
    keys = np.union1d(pred_key, gt_key)
    p_start = np.searchsorted(pred_key, keys, "left")
    p_count = np.searchsorted(pred_key, keys, "right") - p_start
    g_start = np.searchsorted(gt_key, keys, "left")
    g_count = np.searchsorted(gt_key, keys, "right") - g_start
    group_cls = keys % (NUM_CATEGORIES + 1)

    iou_tp = np.zeros((n_pred_all, T), dtype=bool)  # per prediction (input index)
    pose_tp = np.zeros((n_pred_all, P), dtype=bool)
    kept = np.zeros(n_pred_all, dtype=bool)
    gt_gated = np.zeros(n_gt_all, dtype=bool)

    both = (p_count > 0) & (g_count > 0)
    bucket_of = np.stack([_pow2(p_count), _pow2(g_count)], axis=1)
    for m_pad, n_pad in {tuple(b) for b in bucket_of[both]}:
        sel = np.nonzero(both & (bucket_of[:, 0] == m_pad) & (bucket_of[:, 1] == n_pad))[0]
        p_idx, p_valid = _padded(pred_order, p_start[sel], p_count[sel], int(m_pad))
        g_idx, g_valid = _padded(gt_order, g_start[sel], g_count[sel], int(n_pad))
        cls = group_cls[sel]
        RT_p, RT_g = flat.pred_RT[p_idx][:, :, None], flat.gt_RT[g_idx][:, None, :]
        sc_p, sc_g = flat.pred_scales[p_idx][:, :, None], flat.gt_scales[g_idx][:, None, :]
        always_symmetric = np.isin(cls, [CATEGORIES.index(c) + 1 for c in Y_SYMMETRIC])
        mug = cls == CATEGORIES.index("mug") + 1
        symmetric_gt = always_symmetric[:, None] | (mug[:, None] & ~flat.gt_visible_handle[g_idx])  # (G, N)
        symmetric = np.broadcast_to(symmetric_gt[:, None, :], (len(sel), int(m_pad), int(n_pad)))
        iou = pose_iou_3d(RT_p, RT_g, sc_p, sc_g, symmetric & p_valid[:, :, None] & g_valid[:, None, :],
                          method=config.iou_method, steps=config.symmetry_steps)
        pm, gm = greedy_iou_match(iou, thresholds, p_valid, g_valid)
        rows = p_idx[p_valid]
        iou_tp[rows] = np.moveaxis(pm >= 0, 1, 2)[p_valid]
        keep = (pm[:, gate_index] >= 0) & p_valid
        gated = (gm[:, gate_index] >= 0) & g_valid
        kept[p_idx[keep]] = True
        gt_gated[g_idx[gated]] = True
        if not keep.any():
            continue
        rot = rotation_error_deg(RT_p, RT_g, symmetric, clip=config.clip_arccos)
        shift = translation_error(RT_p, RT_g)
        pose_gt_valid = gated if config.filter_gt_for_pose else g_valid
        ppm, _ = greedy_pose_match(rot, shift, pairs, keep, pose_gt_valid)
        pose_tp[p_idx[keep]] = np.moveaxis(ppm >= 0, 1, 2)[keep]

    # Pool per class in (image, score) order and compute the APs.
    iou_ap = np.zeros((NUM_CATEGORIES, T))
    pose_ap = np.zeros((NUM_CATEGORIES, P))
    counts = {k: np.zeros(NUM_CATEGORIES, dtype=np.int64) for k in ("gt", "pred", "pose_gt", "pose_pred")}
    pooled_cls = flat.pred_cls[pred_order]
    for c in range(1, NUM_CATEGORIES + 1):
        preds = pred_order[pooled_cls == c]
        n_gt = int(np.sum(flat.gt_cls == c))
        n_pose_gt = int(np.sum(gt_gated & (flat.gt_cls == c))) if config.filter_gt_for_pose else n_gt
        iou_ap[c - 1] = voc_ap(iou_tp[preds].T, flat.pred_score[preds], n_gt)
        pose_preds = preds[kept[preds]]
        pose_ap[c - 1] = voc_ap(pose_tp[pose_preds].T, flat.pred_score[pose_preds], n_pose_gt)
        for name, value in (("gt", n_gt), ("pred", len(preds)), ("pose_gt", n_pose_gt),
                            ("pose_pred", len(pose_preds))):
            counts[name][c - 1] = value
    return PassAPs(user_thresholds, pairs, iou_ap[:, :-1], pose_ap, counts["gt"], counts["pred"],
                   counts["pose_gt"], counts["pose_pred"])


# --------------------------------------------------------------------------------------------
# Named metrics and the metrics.json layout
# --------------------------------------------------------------------------------------------

def _named_thresholds(pass_name: PassName, config: MetricsConfig) -> tuple[list[float], list[tuple[float, float]]]:
    ious = list(IOU_METRICS[pass_name].values())
    pairs = [(deg, config.shift_sentinel if shift is None else shift) for deg, shift in POSE_METRICS[pass_name].values()]
    return ious, pairs


def _percent(x: float) -> float | None:
    return None if not np.isfinite(x) else float(100.0 * x)


def _mean_over_classes(values: np.ndarray) -> np.ndarray:
    """Unweighted mean over the 6 classes (NaN if any class is NaN, as ``np.mean(aps[1:-1])``)."""
    return np.mean(values, axis=0)


def named_metrics(aps: PassAPs, pass_name: PassName, config: MetricsConfig, n_iou: int, n_pose: int) -> dict:
    """The ``{"mAP": {...}, "per_class": {...}}`` block of one pass from the first named APs."""
    iou_keys, pose_keys = list(IOU_METRICS[pass_name]), list(POSE_METRICS[pass_name])
    table = np.concatenate([aps.iou[:, :n_iou], aps.pose[:, :n_pose]], axis=1)  # (6, K)
    keys = iou_keys + pose_keys
    order = [keys.index(k) for k in METRIC_KEYS[pass_name]]
    mean = _mean_over_classes(table)
    return {
        "mAP": {keys[k]: _percent(mean[k]) for k in order},
        "per_class": {name: {keys[k]: _percent(table[c, k]) for k in order} for c, name in enumerate(CATEGORIES)},
    }


def _evaluate_pass(flat: FlatResults, pass_name: PassName, config: MetricsConfig,
                   extra_ious=(), extra_pairs=()) -> tuple[dict, PassAPs]:
    ious, pairs = _named_thresholds(pass_name, config)
    aps = compute_pass_aps(flat, list(ious) + list(extra_ious), list(pairs) + list(extra_pairs), config)
    return named_metrics(aps, pass_name, config, len(ious), len(pairs)), aps


def evaluate_results(records: Iterable[Mapping] | str | os.PathLike, *, config: MetricsConfig = LAPOSE,
                     legacy: bool = True, return_curves: bool = False, validate: bool = True):
    """Every metric of ``records`` (NOCS-format results dicts, or a path for ``read_results``).

    Returns the ``metrics.json`` dict (module docstring): ``abs`` and ``norm`` computed with
    ``config`` (LaPose's corrected protocol by default) and, if ``legacy``, ``legacy_nocs``
    computed with :data:`LEGACY_NOCS`.  With ``return_curves=True`` returns
    ``(metrics, curves)``, ``curves`` being the dense AP-vs-threshold data of
    :mod:`lapose.evaluation.curves` (for ``config``).
    """
    if isinstance(records, (str, os.PathLike)):
        records, validate = read_results(records), False
    flat = FlatResults.from_records(records, validate=validate)
    passes = {"abs": flat, "norm": flat.normalised()}
    metrics: dict[str, Any] = {}
    curve_aps: dict[str, tuple[PassAPs, int, int]] = {}
    for name, data in passes.items():
        if return_curves:
            ious, pairs = curves_mod.dense_thresholds(name, config)
            n_named_iou, n_named_pose = len(IOU_METRICS[name]), len(POSE_METRICS[name])
            metrics[name], aps = _evaluate_pass(data, name, config, ious, pairs)
            curve_aps[name] = (aps, n_named_iou, n_named_pose)
        else:
            metrics[name], _ = _evaluate_pass(data, name, config)
    if legacy:
        metrics["legacy_nocs"] = {name: _evaluate_pass(data, name, LEGACY_NOCS)[0] for name, data in passes.items()}
    if not return_curves:
        return metrics
    curves = {name: curves_mod.curves_from_aps(aps, name, n_iou, n_pose) for name, (aps, n_iou, n_pose) in curve_aps.items()}
    curves["counts"] = {
        "gt": dict(zip(CATEGORIES, curve_aps["abs"][0].n_gt.tolist())),
        "pred": dict(zip(CATEGORIES, curve_aps["abs"][0].n_pred.tolist())),
        "n_images": flat.n_images,
    }
    return metrics, curves


# --------------------------------------------------------------------------------------------
# Writing and printing
# --------------------------------------------------------------------------------------------

def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def atomic_write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN → null) atomically (temp file in the same folder, os.replace)."""
    text = json.dumps(_json_safe(data), indent=2, allow_nan=False) + "\n"
    return atomic_write_bytes(path, text.encode("utf-8"))


def format_table(metrics: Mapping, pass_name: str = "norm", title: str | None = None) -> str:
    """A plain-text table of one pass (1 decimal, like LaPose's ``evaluate.py``): classes × metrics."""
    block = metrics[pass_name]
    keys = list(block["mAP"])
    fmt = lambda v: "   -" if v is None else f"{v:6.1f}"  # noqa: E731
    lines = [title or pass_name]
    lines.append(f"{'':8s}" + "".join(f"{k:>10s}" for k in keys))
    for name, row in list(block["per_class"].items()) + [("mAP", block["mAP"])]:
        lines.append(f"{name:8s}" + "".join(f"{fmt(row[k]):>10s}" for k in keys))
    return "\n".join(lines)


def write_metrics(out_dir: str | os.PathLike, metrics: Mapping, curves: Mapping | None = None,
                  plots: bool = False) -> dict[str, Path]:
    """Write ``out_dir/metrics.json`` (and ``curves.json``, and with ``plots`` the PNG curves).

    Returns the written paths by name.  ``plots`` needs ``curves``.
    """
    out_dir = Path(out_dir)
    written = {"metrics": atomic_write_json(out_dir / "metrics.json", metrics)}
    if curves is not None:
        written["curves"] = atomic_write_json(out_dir / "curves.json", curves)
    if plots:
        if curves is None:
            raise ValueError("write_metrics: plots=True needs the curves (evaluate_results(..., return_curves=True))")

        for i, path in enumerate(plot_ap_curves(curves, out_dir)):
            written[f"plot{i}"] = path
    return written


def evaluate_and_write(records: Iterable[Mapping] | str | os.PathLike, out_dir: str | os.PathLike, *,
                       config: MetricsConfig = LAPOSE, legacy: bool = True, plots: bool = False) -> dict:
    """Compute every metric and the curves of ``records`` and write them into ``out_dir``; returns the metrics.

    The single code path behind ``lapose metrics`` (and ``lapose eval``).
    """
    metrics, curves = evaluate_results(records, config=config, legacy=legacy, return_curves=True)
    write_metrics(out_dir, metrics, curves, plots=plots)
    return metrics
