"""Per-instance pose errors of a run against the ground truth of a generated sequence.

For runs on NOCS-layout sequences (``lapose data sequence``; ``_label.pkl`` beside the frames
or in ``../nocs/``).  Each predicted instance is paired with the same-category GT instance
whose 2D box overlaps it most.  Errors: rotation in degrees (y-axis angle for bottle, bowl,
can; full geodesic angle otherwise), translation in cm, the scale-free translation error
‖t_norm − t_gt/d_gt‖ (in units of the object's diagonal), and the relative size error
|d − d_gt| / d_gt.  ``lapose metrics`` on ``exports/nocs`` gives the NOCS mAP figures; this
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
    """Arrays of per-instance errors ('rot_deg', 't_cm', 't_norm', 'd_rel') plus 'matched' and 'predicted' counts."""
    by_index = {r.index: r for r in refs}
    rot, t_cm, t_norm, d_rel = [], [], [], []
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
    return {"rot_deg": np.array(rot), "t_cm": np.array(t_cm), "t_norm": np.array(t_norm), "d_rel": np.array(d_rel),
            "matched": matched, "predicted": predicted}


def summarise(errors: dict) -> dict:
    """Medians and simple success rates of :func:`pose_errors` output (JSON-able)."""
    def med(key):
        return float(np.median(errors[key])) if len(errors[key]) else float("nan")
    rot, tn = errors["rot_deg"], errors["t_norm"]
    return {"instances": int(errors["matched"]), "predicted": int(errors["predicted"]),
            "median_rot_deg": med("rot_deg"), "median_t_cm": med("t_cm"), "median_t_norm": med("t_norm"),
            "median_d_rel": med("d_rel"),
            "frac_10deg_0.2d": float(np.mean((rot <= 10) & (tn <= 0.2))) if len(rot) else float("nan")}
