"""pipeline.run.accuracy: per-instance errors and the per-object miss breakdown, on the bundled
sample's ground-truth poses (no model needed) with known perturbations."""
from pathlib import Path

import numpy as np
import pytest

from lapose.formats.poses import read_poses
from lapose.geometry.rotation import rot_x
from pipeline.run.accuracy import miss_breakdown, pose_errors, true_objects
from pipeline.run.inputs import list_frames

SAMPLE = Path(__file__).resolve().parents[3] / "examples" / "sample_sequence"

pytestmark = pytest.mark.skipif(not (SAMPLE / "poses_gt.jsonl").is_file(), reason="bundled sample missing")


def _truth_as_run():
    return read_poses(SAMPLE / "poses_gt.jsonl"), list_frames(str(SAMPLE))


def test_ground_truth_poses_are_all_hits():
    frames, refs = _truth_as_run()
    errors = pose_errors(frames, refs)
    truth = true_objects(refs)
    assert sum(truth.values()) == errors["matched"] == 96
    rows = miss_breakdown(errors, truth)
    assert set(rows) == set(truth)
    for row in rows.values():
        assert row["hits"] == row["true_instances"] == 24
        assert row["missed_rotation"] == row["missed_translation"] == row["missed_both"] == row["unmatched"] == 0
        assert abs(row["median_t_along_norm"]) < 1e-6


def test_each_kind_of_miss_lands_in_its_column():
    frames, refs = _truth_as_run()
    for fp in frames:
        for inst in fp.instances:
            if inst.category == "camera":       # too far along the viewing ray by 0.3·d: a translation miss
                ray = inst.t_norm / np.linalg.norm(inst.t_norm)
                inst.t_norm = inst.t_norm + 0.3 * ray
            elif inst.category == "mug":        # tilted 20° about its own x axis: a rotation miss
                inst.R = inst.R @ rot_x(20.0)
            elif inst.category == "bowl":       # the same 0.3·d toward the camera, and 20° about x: both
                ray = inst.t_norm / np.linalg.norm(inst.t_norm)
                inst.t_norm = inst.t_norm - 0.3 * ray
                inst.R = inst.R @ rot_x(20.0)
        fp.instances = [i for i in fp.instances if not (i.category == "bottle" and fp.frame % 2)]
    errors = pose_errors(frames, refs)
    rows = {row["category"]: row for row in miss_breakdown(errors, true_objects(refs)).values()}
    assert (rows["camera"]["missed_translation"], rows["camera"]["hits"]) == (24, 0)
    assert rows["camera"]["median_t_along_norm"] == pytest.approx(0.3, abs=1e-4)
    assert (rows["mug"]["missed_rotation"], rows["mug"]["median_rot_deg"]) == (24, pytest.approx(20.0, abs=0.01))
    assert rows["bowl"]["missed_both"] == 24 and rows["bowl"]["median_t_along_norm"] == pytest.approx(-0.3, abs=1e-4)
    assert (rows["bottle"]["hits"], rows["bottle"]["unmatched"], rows["bottle"]["matched"]) == (12, 12, 12)


def test_an_object_nothing_matched_has_no_category_or_medians():
    frames, refs = _truth_as_run()
    for fp in frames:
        fp.instances = [i for i in fp.instances if i.category != "mug"]
    rows = miss_breakdown(pose_errors(frames, refs), true_objects(refs))
    mug = next(row for name, row in rows.items() if name.startswith("mug"))
    assert mug == {"category": None, "true_instances": 24, "matched": 0, "hits": 0, "missed_rotation": 0,
                   "missed_translation": 0, "missed_both": 0, "unmatched": 24, "median_rot_deg": None,
                   "median_t_norm": None, "median_t_along_norm": None}
