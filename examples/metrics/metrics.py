"""NOCS-format results -> metrics.json with ``pipeline.api.evaluate_results``.

Builds one results record per frame of the bundled sample sequence: the ground truth from
poses_gt.jsonl, and "predictions" = the ground truth perturbed by a known error (6 cm along
the camera z axis, 7 degrees about the object y axis), then writes OUT/metrics.json and curves.json.

Usage (from the repository root):
    .venv/bin/python examples/metrics/metrics.py [--out out/examples/metrics]
Then the same file from the CLI:  .venv/bin/lapose metrics OUT/results.pkl --out OUT/cli
"""
import argparse
from pathlib import Path

import numpy as np

from pipeline import api
from lapose.categories import category
from lapose.evaluation.metrics import format_table
from lapose.formats.nocs_results import make_record, write_results
from lapose.geometry.rotation import rot_y

REPO = Path(__file__).resolve().parents[2]


def nocs_rt(R, t, d) -> np.ndarray:
    """NOCS convention: [[d·R, t], [0, 0, 0, 1]] (R object->camera, t metres, d the box diagonal)."""
    RT = np.eye(4)
    RT[:3, :3], RT[:3, 3] = d * np.asarray(R), t
    return RT


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/examples/metrics")
    args = parser.parse_args()

    records = []
    for frame in api.read_poses(REPO / "examples" / "sample_sequence" / "poses_gt.jsonl"):
        insts = frame.instances
        ids = [category(i.category).class_id for i in insts]
        gt = [nocs_rt(i.R, i.t, i.d) for i in insts]
        pred = [nocs_rt(np.asarray(i.R) @ rot_y(7.0), np.asarray(i.t) + [0, 0, 0.06], i.d) for i in insts]
        scales = [i.s_norm for i in insts]
        records.append(make_record(gt_class_ids=ids, gt_RTs=gt, gt_scales=scales, pred_class_ids=ids,
                                   pred_scores=np.ones(len(ids)), pred_RTs=pred, pred_scales=scales,
                                   image_path=frame.image))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_results(out / "results.pkl", records)
    metrics = api.evaluate_results(records, out=out)
    print(format_table(metrics, "abs", "abs (metric) APs, %"))
    print(f"wrote {out / 'metrics.json'} and {out / 'results.pkl'}")


if __name__ == "__main__":
    main()
