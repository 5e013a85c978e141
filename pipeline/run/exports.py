"""Exports of a run's poses: BOP results CSV and NOCS-format results pickles.

* ``exports/bop_results.csv``: the BOP'19 results columns ``scene_id,im_id,obj_id,score,R,t,time``
  (R row-major, t in **millimetres**, as the BOP toolkit expects; obj_id = NOCS class id
  1..6) plus the extension columns ``size`` (box extents x y z in mm) and ``track_id``.
  The BOP toolkit's ``load_bop_results`` rejects lines with more than 7 fields, so
  ``exports/bop_results_bop19.csv`` holds the same rows with the 7 standard columns only.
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

from lapose.formats.atomic import atomic_write_bytes

BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
BOP_EXT_HEADER = BOP_HEADER + ",size,track_id"


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def bop_rows(frames: list[FramePoses], im_ids: dict[int, int], scene_id: int = 0,
             times: dict[int, float] | None = None) -> list[tuple[str, str]]:
    """(standard line, extended line) per instance; ``im_ids`` maps frame index → BOP im_id."""
    rows = []
    for fp in frames:
        time = -1.0 if times is None else float(times.get(fp.frame, -1.0))
        for inst in fp.instances:
            base = (f"{scene_id},{im_ids[fp.frame]},{category(inst.category).class_id},{float(inst.score)!r},"
                    f"{_fmt(inst.R)},{_fmt(inst.t * 1000.0)},{time!r}")
            rows.append((base, f"{base},{_fmt(inst.size * 1000.0)},{inst.track_id}"))
    return rows


def write_bop_csv(out_dir: str | os.PathLike, frames: list[FramePoses], im_ids: dict[int, int],
                  scene_id: int = 0, times: dict[int, float] | None = None) -> list[Path]:
    """Write the extended and the standard BOP CSV (atomically) into ``out_dir``."""
    out_dir = Path(out_dir)
    rows = bop_rows(frames, im_ids, scene_id, times)
    ext = out_dir / "bop_results.csv"
    std = out_dir / "bop_results_bop19.csv"
    atomic_write_bytes(ext, ("\n".join([BOP_EXT_HEADER] + [r[1] for r in rows]) + "\n").encode())
    atomic_write_bytes(std, ("\n".join([BOP_HEADER] + [r[0] for r in rows]) + "\n").encode())
    return [ext, std]


def read_bop_csv(path: str | os.PathLike) -> list[dict]:
    """Read a BOP results CSV (standard or with our extension columns): R (3, 3), t and size in mm."""
    lines = Path(path).read_text().strip().splitlines()
    header = lines[0].split(",")
    out = []
    for line in lines[1:]:
        cells = dict(zip(header, line.split(",")))
        row = {"scene_id": int(cells["scene_id"]), "im_id": int(cells["im_id"]), "obj_id": int(cells["obj_id"]),
               "score": float(cells["score"]), "R": np.array(cells["R"].split(), float).reshape(3, 3),
               "t": np.array(cells["t"].split(), float), "time": float(cells["time"])}
        if "size" in cells:
            row["size"] = np.array(cells["size"].split(), float)
        if "track_id" in cells:
            row["track_id"] = int(cells["track_id"])
        out.append(row)
    return out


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
