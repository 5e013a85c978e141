"""Per-instance pose errors of a run against the ground truth of a generated sequence.

For runs on NOCS-layout sequences (``lapose data sequence``; ``_label.pkl`` beside the frames
or in ``../nocs/``).  Each predicted instance is paired with the same-category GT instance
whose 2D box overlaps it most.  Errors: rotation in degrees (y-axis angle for bottle, bowl,
can; full geodesic angle otherwise), translation in cm, the scale-free translation error
‖t_norm − t_gt/d_gt‖ (in units of the object's diagonal), and the relative size error
|d − d_gt| / d_gt, and the signed error of t/d along the true viewing ray (positive: placed too
far from the camera).  :func:`miss_breakdown` counts, per ground-truth object, the hits and what
the rest miss on.  ``lapose metrics`` on ``exports/nocs`` gives the NOCS mAP figures; this
module gives the simple per-object numbers the pipeline tests and benchmarks use.
"""
from __future__ import annotations

import numpy as np

from lapose.categories import CATEGORIES, is_symmetric
from lapose.formats import nocs_dataset as nd
from lapose.formats.poses import FramePoses
from lapose.geometry import geodesic_angle_deg, y_axis_angle_deg

from .detections import gt_prefix
from .inputs import FrameRef
from .tracking import box_iou


def pose_errors(frames: list[FramePoses], refs: list[FrameRef], min_box_iou: float = 0.5) -> dict:
    """Per matched instance, aligned arrays: 'rot_deg', 't_cm', 't_norm', 'd_rel', 't_along_norm'
    (signed t/d error along the true viewing ray, in units of d; + = too far), 'object' (the GT model
    name) and 'category'; plus the 'matched' and 'predicted' counts."""
    by_index = {r.index: r for r in refs}
    rot, t_cm, t_norm, d_rel, t_along, objects, categories = [], [], [], [], [], [], []
    predicted = matched = 0
    for fp in frames:
        ref = by_index.get(fp.frame)
        prefix = gt_prefix(ref) if ref is not None else None
        if prefix is None:
            continue
        label = nd.read_label(prefix + "_label.pkl")
        gt_ids = list(label["class_ids"])
        for inst in fp.instances:
            predicted += 1
            cid = CATEGORIES.index(inst.category) + 1
            cands = [(box_iou(inst.bbox, label["bboxes"][j]), j) for j, c in enumerate(gt_ids) if c == cid]
            if not cands or max(cands)[0] < min_box_iou:
                continue
            j = max(cands)[1]
            matched += 1
            R_gt = np.asarray(label["rotations"][j], np.float64)
            t_gt = np.asarray(label["translations"][j], np.float64)
            d_gt = float(label["scales"][j])
            sym = is_symmetric(inst.category, bool(label["handle_visibility"][j]))
            rot.append(float(y_axis_angle_deg(inst.R, R_gt) if sym else geodesic_angle_deg(inst.R, R_gt)))
            t_cm.append(float(np.linalg.norm(inst.t - t_gt) * 100.0))
            t_norm.append(float(np.linalg.norm(inst.t_norm - t_gt / d_gt)))
            d_rel.append(abs(inst.d - d_gt) / d_gt)
            t_along.append(float(np.dot(inst.t_norm - t_gt / d_gt, t_gt / np.linalg.norm(t_gt))))
            objects.append(str(label["model_list"][j]))
            categories.append(inst.category)
    return {"rot_deg": np.array(rot), "t_cm": np.array(t_cm), "t_norm": np.array(t_norm), "d_rel": np.array(d_rel),
            "t_along_norm": np.array(t_along), "object": objects, "category": categories,
            "matched": matched, "predicted": predicted}


def true_objects(refs: list[FrameRef]) -> dict[str, int]:
    """Ground-truth instances per object (model name) over the frames of ``refs`` that have labels."""
    counts: dict[str, int] = {}
    for ref in refs:
        prefix = gt_prefix(ref)
        if prefix is None:
            continue
        for name in nd.read_label(prefix + "_label.pkl")["model_list"]:
            counts[str(name)] = counts.get(str(name), 0) + 1
    return counts


def miss_breakdown(errors: dict, truth: dict[str, int], max_rot_deg: float = 10.0,
                   max_t_norm: float = 0.2) -> dict[str, dict]:
    """Per ground-truth object (``truth``: its instance count, see :func:`true_objects`): hits within
    ``max_rot_deg`` and ``max_t_norm``·d, and the rest by what they miss on: rotation only,
    translation only, both, or no prediction matched ('unmatched').  Medians are of the matched
    instances (``t_along_norm``: + = too far along the ray); ``category`` is None for an object
    nothing matched.  JSON-able."""
    out = {}
    for name in sorted(set(truth) | set(errors["object"])):
        picked = [k for k, o in enumerate(errors["object"]) if o == name]
        rot, tn = errors["rot_deg"][picked], errors["t_norm"][picked]
        rot_ok, t_ok = rot <= max_rot_deg, tn <= max_t_norm

        def med(key):
            return float(np.median(errors[key][picked])) if picked else None
        out[name] = {"category": errors["category"][picked[0]] if picked else None,
                     "true_instances": int(truth.get(name, 0)), "matched": len(picked),
                     "hits": int(np.sum(rot_ok & t_ok)), "missed_rotation": int(np.sum(~rot_ok & t_ok)),
                     "missed_translation": int(np.sum(rot_ok & ~t_ok)), "missed_both": int(np.sum(~rot_ok & ~t_ok)),
                     "unmatched": max(int(truth.get(name, 0)) - len(picked), 0),
                     "median_rot_deg": med("rot_deg"), "median_t_norm": med("t_norm"),
                     "median_t_along_norm": med("t_along_norm")}
    return out


def summarise(errors: dict) -> dict:
    """Medians and simple success rates of :func:`pose_errors` output (JSON-able)."""
    def med(key):
        return float(np.median(errors[key])) if len(errors[key]) else float("nan")
    rot, tn = errors["rot_deg"], errors["t_norm"]
    return {"instances": int(errors["matched"]), "predicted": int(errors["predicted"]),
            "median_rot_deg": med("rot_deg"), "median_t_cm": med("t_cm"), "median_t_norm": med("t_norm"),
            "median_d_rel": med("d_rel"),
            "frac_10deg_0.2d": float(np.mean((rot <= 10) & (tn <= 0.2))) if len(rot) else float("nan")}
