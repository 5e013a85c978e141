"""Greedy prediction ↔ ground-truth matching of the NOCS protocol, batched over groups and thresholds.

A *group* is one (image, class): matching never crosses images or classes.  Inputs are padded
(G, M, N) matrices whose M predictions are already in descending score order; ``pred_valid``
(G, M) and ``gt_valid`` (G, N) mark the real entries.  Every threshold (or threshold pair) is
matched independently, exactly as the NOCS loops do, but all of them at once.

Outputs follow the NOCS code: ``pred_match`` (G, T, M) holds the matched GT index or −1,
``gt_match`` (G, T, N) the matched prediction index or −1.
"""
from __future__ import annotations

import numpy as np

#: Rotation threshold meaning "any rotation" (the NOCS code appends 360 to the degree list).
ANY_ROTATION_DEG = 360.0


def _masks(shape: tuple[int, int, int], pred_valid, gt_valid) -> tuple[np.ndarray, np.ndarray]:
    G, M, N = shape
    pv = np.ones((G, M), dtype=bool) if pred_valid is None else np.asarray(pred_valid, dtype=bool)
    gv = np.ones((G, N), dtype=bool) if gt_valid is None else np.asarray(gt_valid, dtype=bool)
    if pv.shape != (G, M) or gv.shape != (G, N):
        raise ValueError(f"masks of shape {pv.shape} / {gv.shape} do not fit matrices of shape {shape}")
    return pv, gv


def greedy_iou_match(iou: np.ndarray, thresholds, pred_valid: np.ndarray | None = None,
                     gt_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """NOCS ``compute_3d_matches`` for every threshold τ at once.

    For each prediction in score order, the unmatched GT of highest IoU is taken if its
    IoU > τ (strict: IoU = τ never matches).  NaN IoUs never match.  ``iou`` (G, M, N),
    ``thresholds`` (T,); returns ``pred_match`` (G, T, M) and ``gt_match`` (G, T, N).
    """
    iou = np.asarray(iou, dtype=np.float64)
    if iou.ndim != 3:
        raise ValueError(f"iou must be (groups, predictions, ground truths), got shape {iou.shape}")
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    G, M, N = iou.shape
    T = len(thresholds)
    pv, gv = _masks(iou.shape, pred_valid, gt_valid)
    pred_match = np.full((G, T, M), -1, dtype=np.int64)
    gt_match = np.full((G, T, N), -1, dtype=np.int64)
    if N == 0 or M == 0 or G == 0:
        return pred_match, gt_match
    values = np.where(np.isnan(iou) | ~gv[:, None, :], -np.inf, iou)
    taken = np.zeros((G, T, N), dtype=bool)
    g_all, t_all = np.meshgrid(np.arange(G), np.arange(T), indexing="ij")
    for i in range(M):
        candidates = np.where(taken, -np.inf, values[:, None, i, :])  # (G, T, N)
        j = np.argmax(candidates, axis=-1)  # (G, T)
        best = np.take_along_axis(candidates, j[..., None], axis=-1)[..., 0]
        ok = (best > thresholds[None, :]) & pv[:, i, None]
        pred_match[:, :, i] = np.where(ok, j, -1)
        g, t, jj = g_all[ok], t_all[ok], j[ok]
        taken[g, t, jj] = True
        gt_match[g, t, jj] = i
    return pred_match, gt_match


def greedy_pose_match(rotation_error: np.ndarray, translation_error: np.ndarray, threshold_pairs,
                      pred_valid: np.ndarray | None = None,
                      gt_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """NOCS ``compute_match_from_degree_cm`` for every (δ degrees, σ shift) pair at once.

    For each prediction in score order, GTs are visited in ascending θ + Δ and the first one
    that is unmatched with θ ≤ δ and Δ ≤ σ (both non-strict) is taken; there is no early stop.
    As in the NOCS code a NaN error fails no test (``θ > δ`` is false) and NaN sums sort last.
    ``rotation_error``/``translation_error`` (G, M, N), ``threshold_pairs`` (P, 2); returns
    ``pred_match`` (G, P, M) and ``gt_match`` (G, P, N).
    """
    rot = np.asarray(rotation_error, dtype=np.float64)
    shift = np.asarray(translation_error, dtype=np.float64)
    if rot.ndim != 3 or rot.shape != shift.shape:
        raise ValueError(f"error matrices must both be (groups, predictions, ground truths), got "
                         f"{rot.shape} and {shift.shape}")
    pairs = np.asarray(threshold_pairs, dtype=np.float64).reshape(-1, 2)
    G, M, N = rot.shape
    P = len(pairs)
    pv, gv = _masks(rot.shape, pred_valid, gt_valid)
    pred_match = np.full((G, P, M), -1, dtype=np.int64)
    gt_match = np.full((G, P, N), -1, dtype=np.int64)
    if N == 0 or M == 0 or G == 0:
        return pred_match, gt_match
    key = rot + shift
    key = np.where(np.isnan(key), np.finfo(np.float64).max, key)  # NaN sums are visited last
    deg, cm = pairs[:, 0][None, :, None], pairs[:, 1][None, :, None]
    taken = np.zeros((G, P, N), dtype=bool)
    g_all, p_all = np.meshgrid(np.arange(G), np.arange(P), indexing="ij")
    for i in range(M):
        passes = (~(rot[:, None, i, :] > deg) & ~(shift[:, None, i, :] > cm) & ~taken
                  & gv[:, None, :] & pv[:, i, None, None])  # (G, P, N)
        candidates = np.where(passes, key[:, None, i, :], np.inf)
        j = np.argmin(candidates, axis=-1)
        ok = np.take_along_axis(passes, j[..., None], axis=-1)[..., 0]
        pred_match[:, :, i] = np.where(ok, j, -1)
        g, p, jj = g_all[ok], p_all[ok], j[ok]
        taken[g, p, jj] = True
        gt_match[g, p, jj] = i
    return pred_match, gt_match
