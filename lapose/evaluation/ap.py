"""Average precision of pooled matches (NOCS ``compute_ap_from_matches_scores``), batched over thresholds."""
from __future__ import annotations

import numpy as np


def descending_score_order(scores: np.ndarray) -> np.ndarray:
    """Indices of ``scores`` from the highest to the lowest, as the public NOCS/LaPose evaluation
    sorts them (``np.argsort(scores)[::-1]``: numpy's default quicksort, then reversed).

    With distinct scores this is the plain descending order.  With ties it is numpy's
    deterministic but not input-ordered result, reversed; using the same call is the only way to
    reproduce the public code's AP on tied scores (they differed by up to 8 AP points under a
    stable sort)."""
    return np.argsort(np.asarray(scores, dtype=np.float64))[::-1]


def voc_ap(matched: np.ndarray, scores: np.ndarray, n_gt) -> np.ndarray | float:
    """VOC all-point AP (a fraction in [0, 1]) of predictions pooled over a dataset.

    ``matched`` (..., K) bool (or a NOCS match array, where ``>= 0`` means matched) is the
    true-positive flag of each of K predictions under one or more thresholds, ``scores`` (K,)
    their confidences, ``n_gt`` the number of ground truths (scalar or broadcastable to ``...``).

    Predictions are ranked by :func:`descending_score_order` — exactly the public NOCS/LaPose
    code's ``np.argsort(scores)[::-1]``, so tied scores (e.g. every score 1.0 with ground-truth
    masks) are ordered as that code orders them; P_i = TP_i/i and R_i = TP_i/N_gt; precision is
    made non-increasing from the right and AP = Σ over recall steps of ΔR·P.  It never exceeds
    the maximum recall; N_gt = 0 gives NaN; no predictions give 0.
    """
    matched = np.asarray(matched)
    if matched.dtype != bool:
        matched = matched >= 0
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if matched.shape[-1] != len(scores):
        raise ValueError(f"{matched.shape[-1]} match flags for {len(scores)} scores")
    n_gt = np.asarray(n_gt, dtype=np.float64)
    batch = np.broadcast_shapes(matched.shape[:-1], n_gt.shape)
    if len(scores) == 0:
        ap = np.zeros(batch)
    else:
        order = descending_score_order(scores)
        tp = matched[..., order]
        precision = np.cumsum(tp, axis=-1) / np.arange(1, len(scores) + 1)
        interpolated = np.maximum.accumulate(precision[..., ::-1], axis=-1)[..., ::-1]
        # Recall rises by 1/N_gt exactly at each true positive; the final pad (R = 1, P = 0) adds nothing.
        with np.errstate(invalid="ignore", divide="ignore"):
            ap = np.sum(interpolated * tp, axis=-1) / n_gt
    ap = np.where(n_gt > 0, np.broadcast_to(ap, batch), np.nan)
    return float(ap) if ap.ndim == 0 else ap
