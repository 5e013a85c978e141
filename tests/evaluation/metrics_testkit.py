"""Helpers for the metric tests: pose construction, crowded scenes, and a plain-loop reference.

The reference (:func:`reference_aps`) transcribes the NOCS/LaPose loops of metrics_spec.md
§4-§5 one prediction and one GT at a time (no batching, NOCS's padded-AP formula), so the
vectorised evaluator can be checked against it on scenes where greedy choices matter.
"""
from __future__ import annotations

import numpy as np

from lapose.categories import CATEGORIES
from lapose.evaluation.errors import normalise_rt, rotation_error_deg, translation_error
from lapose.evaluation.iou import pose_iou_3d
from lapose.evaluation.synthetic import random_scene_gt
from lapose.geometry.rotation import axis_angle_to_matrix


def RT(R=None, t=(0.0, 0.0, 0.0), s: float = 1.0) -> np.ndarray:
    """[[s·R, t], [0, 0, 0, 1]]."""
    M = np.eye(4)
    M[:3, :3] = s * (np.eye(3) if R is None else np.asarray(R, dtype=float))
    M[:3, 3] = t
    return M


def perfect_records(n_images: int, seed: int = 0, objects=(3, 7), unique_classes: bool = False) -> list[dict]:
    """Records whose predictions equal the GT, with distinct random scores.

    ``unique_classes``: at most one object per class in an image, so that a perturbed
    prediction cannot be matched to another object of its class.
    """
    rng = np.random.default_rng(seed)
    records = []
    for i in range(n_images):
        gt = random_scene_gt(rng, int(rng.integers(objects[0], objects[1] + 1)))
        n = len(gt["gt_class_ids"])
        if unique_classes:
            keep = np.unique(gt["gt_class_ids"], return_index=True)[1]
            gt = {k: v[keep] for k, v in gt.items()}
            n = len(keep)
        records.append({**gt, "image_path": f"img{i}", "pred_class_ids": gt["gt_class_ids"].copy(),
                        "pred_scores": rng.uniform(0.05, 1.0, n), "pred_RTs": gt["gt_RTs"].copy(),
                        "pred_scales": gt["gt_scales"].copy()})
    return records


def crowded_records(n_images: int, seed: int = 0) -> list[dict]:
    """Scenes with several same-class objects close together, duplicates and false positives."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(n_images):
        gt = random_scene_gt(rng, int(rng.integers(2, 9)))
        n = len(gt["gt_class_ids"])
        # Pull objects together so that boxes of the same class overlap.
        centre = np.array([0.0, 0.0, 1.0])
        gt["gt_RTs"][:, :3, 3] = centre + 0.25 * (gt["gt_RTs"][:, :3, 3] - [0, 0, 1.0]) * [0.4, 0.4, 0.2]
        # Two classes per image, so that same-class objects compete for the predictions.
        gt["gt_class_ids"] = rng.choice(rng.choice(np.arange(1, 7), size=2, replace=False), size=n)
        preds_RT, preds_scales, preds_cls = [], [], []
        for j in range(n):
            for _ in range(int(rng.integers(0, 3))):  # 0-2 predictions per object (misses and duplicates)
                R = gt["gt_RTs"][j, :3, :3] @ axis_angle_to_matrix(np.radians(rng.normal(0, 8, 3)))
                d = np.cbrt(np.linalg.det(gt["gt_RTs"][j, :3, :3])) * np.exp(rng.normal(0, 0.1))
                M = np.eye(4)
                M[:3, :3] = R / np.cbrt(np.linalg.det(R)) * d
                M[:3, 3] = gt["gt_RTs"][j, :3, 3] + rng.normal(0, 0.03, 3)
                preds_RT.append(M)
                preds_scales.append(gt["gt_scales"][j])
                preds_cls.append(gt["gt_class_ids"][j] if rng.random() > 0.1 else rng.integers(1, 7))
        for _ in range(int(rng.integers(0, 3))):  # false positives nearby
            j = int(rng.integers(0, n))
            M = gt["gt_RTs"][j].copy()
            M[:3, 3] += rng.normal(0, 0.08, 3)
            preds_RT.append(M)
            preds_scales.append(gt["gt_scales"][j])
            preds_cls.append(int(rng.integers(1, 7)))
        m = len(preds_RT)
        records.append({**gt, "image_path": f"crowd{i}",
                        "pred_class_ids": np.asarray(preds_cls, dtype=np.int64).reshape(m),
                        "pred_scores": rng.permutation(np.linspace(0.01, 0.99, 1000))[:m] + i * 1e-6,
                        "pred_RTs": np.asarray(preds_RT).reshape(m, 4, 4),
                        "pred_scales": np.asarray(preds_scales).reshape(m, 3)})
    return records


def _nocs_ap(pred_match: np.ndarray, pred_scores: np.ndarray, n_gt: int) -> float:
    """NOCS ``compute_ap_from_matches_scores`` transcribed (padding, right-to-left max, recall steps)."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(pred_scores)[::-1]          # the public code's call, ties included
    tp = (pred_match[order] > -1).astype(float)
    precisions = np.cumsum(tp) / (np.arange(len(tp)) + 1)
    recalls = np.cumsum(tp) / n_gt
    precisions = np.concatenate([[0], precisions, [0]])
    recalls = np.concatenate([[0], recalls, [1]])
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = max(precisions[i], precisions[i + 1])
    idx = np.where(recalls[:-1] != recalls[1:])[0] + 1
    return float(np.sum((recalls[idx] - recalls[idx - 1]) * precisions[idx]))


def reference_aps(records, iou_thresholds, pose_pairs, *, normalise: bool, method: str = "hull",
                  filter_gt: bool = False, gate: float = 0.1, clip: bool = True):
    """(6, T) IoU APs and (6, P) pose APs by the NOCS loops, one pair at a time."""
    T, P = len(iou_thresholds), len(pose_pairs)
    iou_ap, pose_ap = np.zeros((6, T)), np.zeros((6, P))
    for c in range(1, 7):
        iou_scores, iou_matches = [], [[] for _ in range(T)]
        pose_scores, pose_matches = [], [[] for _ in range(P)]
        n_gt_total, n_pose_gt_total = 0, 0
        for rec in records:
            gi = np.nonzero(np.asarray(rec["gt_class_ids"]) == c)[0]
            pi = np.nonzero(np.asarray(rec["pred_class_ids"]) == c)[0]
            pi = pi[np.argsort(np.asarray(rec["pred_scores"])[pi])[::-1]]   # as compute_3d_matches
            gRT = np.asarray(rec["gt_RTs"], float)[gi]
            pRT = np.asarray(rec["pred_RTs"], float)[pi]
            if normalise:
                gRT, pRT = normalise_rt(gRT), normalise_rt(pRT)
            gs, ps = np.asarray(rec["gt_scales"], float)[gi], np.asarray(rec["pred_scales"], float)[pi]
            hv = np.asarray(rec.get("gt_handle_visibility", np.ones(len(rec["gt_class_ids"]))))[gi]
            sym = [CATEGORIES[c - 1] in ("bottle", "bowl", "can") or (CATEGORIES[c - 1] == "mug" and hv[j] == 0)
                   for j in range(len(gi))]
            scores = np.asarray(rec["pred_scores"], float)[pi]
            overlaps = np.array([[pose_iou_3d(pRT[i], gRT[j], ps[i], gs[j], sym[j], method=method)
                                  for j in range(len(gi))] for i in range(len(pi))]).reshape(len(pi), len(gi))
            gate_pred = np.full(len(pi), -1)
            gate_gt = np.full(len(gi), -1)
            for t, thr in enumerate(list(iou_thresholds) + [gate]):
                gm, pm = np.full(len(gi), -1), np.full(len(pi), -1)
                for i in range(len(pi)):
                    row = np.where(np.isnan(overlaps[i]), -np.inf, overlaps[i])
                    for j in np.argsort(-row, kind="stable"):
                        if gm[j] > -1:
                            continue
                        if row[j] < thr:
                            break
                        if row[j] > thr:
                            gm[j], pm[i] = i, j
                            break
                if t < T:
                    iou_matches[t].extend(pm.tolist())
                else:
                    gate_pred, gate_gt = pm, gm
            iou_scores.extend(scores.tolist())
            n_gt_total += len(gi)
            keep = gate_pred > -1
            kRT, kscores = pRT[keep], scores[keep]
            gsel = np.nonzero(gate_gt > -1)[0] if filter_gt else np.arange(len(gi))
            n_pose_gt_total += len(gsel)
            errors = np.zeros((len(kRT), len(gsel), 2))
            for i in range(len(kRT)):
                for jj, j in enumerate(gsel):
                    errors[i, jj] = (rotation_error_deg(kRT[i], gRT[j], sym[j], clip=clip),
                                     translation_error(kRT[i], gRT[j]))
            for p, (deg, cm) in enumerate(pose_pairs):
                gm, pm = np.full(len(gsel), -1), np.full(len(kRT), -1)
                for i in range(len(kRT)):
                    total = errors[i].sum(axis=-1)
                    for j in np.argsort(np.where(np.isnan(total), np.inf, total), kind="stable"):
                        if gm[j] > -1:
                            continue
                        if errors[i, j, 0] > deg or errors[i, j, 1] > cm:
                            continue
                        gm[j], pm[i] = i, j
                        break
                pose_matches[p].extend(pm.tolist())
            pose_scores.extend(kscores.tolist())
        for t in range(T):
            iou_ap[c - 1, t] = _nocs_ap(np.array(iou_matches[t]), np.array(iou_scores), n_gt_total)
        for p in range(P):
            pose_ap[c - 1, p] = _nocs_ap(np.array(pose_matches[p]), np.array(pose_scores), n_pose_gt_total)
    return iou_ap, pose_ap
