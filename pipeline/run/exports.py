"""Exports of a run's poses: BOP results CSV and NOCS-format results pickles.

* ``exports/bop_results.csv`` and ``exports/bop_results_bop19.csv``: the BOP'19 results CSV with
  and without the extension columns ``size`` and ``track_id`` (:func:`lapose.formats.bop.write_bop_csv`).
* ``exports/nocs/results_<frame>.pkl``: one NOCS results record per frame
  (``lapose.formats.nocs_results``): ``pred_RTs`` = [d·R | t] (t in metres), ``pred_scales``
  = unit-diagonal extents, ``pred_class_ids``, ``pred_scores``, ``pred_bboxes`` [y1, x1, y2, x2];
  the ``gt_*`` fields come from a NOCS detections pkl when one was the input (empty otherwise),
  so the corrected NOCS metrics can score the run directly.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lapose.categories import category
from lapose.formats.nocs_results import make_record, write_results_folder
from lapose.formats.poses import FramePoses


def nocs_record(fp: FramePoses, extras: dict | None = None) -> dict:
    """NOCS results record of one frame (checked by ``lapose.formats.nocs_results.make_record``)."""
    extras = dict(extras or {})
    n = len(fp.instances)
    rts = np.tile(np.eye(4), (n, 1, 1))
    scales = np.zeros((n, 3))
    for i, inst in enumerate(fp.instances):
        rts[i, :3, :3] = inst.d * inst.R
        rts[i, :3, 3] = inst.t
        scales[i] = inst.s_norm / np.linalg.norm(inst.s_norm)
    gt = {key: extras.pop(key) for key in ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility",
                                           "gt_bboxes") if key in extras}
    for key in ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_RTs", "pred_scales", "image_path"):
        extras.pop(key, None)
    passthrough = {k: v for k, v in extras.items() if not k.startswith("pred_")}
    return make_record(
        gt_class_ids=gt.get("gt_class_ids", np.zeros(0, np.int64)),
        gt_RTs=gt.get("gt_RTs", np.zeros((0, 4, 4))),
        gt_scales=gt.get("gt_scales", np.zeros((0, 3))),
        gt_handle_visibility=gt.get("gt_handle_visibility"),
        gt_bboxes=gt.get("gt_bboxes"),
        pred_class_ids=[category(i.category).class_id for i in fp.instances],
        pred_scores=[i.score for i in fp.instances],
        pred_RTs=rts, pred_scales=scales,
        pred_bboxes=np.array([i.bbox for i in fp.instances], dtype=np.int64).reshape(-1, 4),
        image_path=fp.image, **passthrough)


def write_nocs_results(out_dir: str | os.PathLike, frames: list[FramePoses], names: dict[int, str],
                       extras: dict[int, dict] | None = None) -> list[Path]:
    """One ``results_<name>.pkl`` per frame under ``out_dir`` (atomic writes)."""
    records = [nocs_record(fp, (extras or {}).get(fp.frame)) for fp in frames]
    return write_results_folder(out_dir, records, [names[fp.frame] for fp in frames])
