"""Poses of the objects in one frame with ``pipeline.api.estimate_poses`` (no tracking, no files written).

Usage (from the repository root):
    .venv/bin/python examples/run_pipeline/estimate_frame.py --ckpt MODEL.pt [--frame 0]

Detections come from the sample's ground-truth masks (nocs/<frame>_mask.png + _meta.txt), in the
form a detector would give them.  Without --ckpt the bundled model is used (an error says so if
there is none); ``--random`` uses an untrained tiny network instead, to see the call work.
"""
import argparse
import tempfile
from pathlib import Path

import numpy as np

from pipeline import api
from lapose.formats import nocs_dataset as nd
from lapose.geometry.boxes import mask_to_bbox

SAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sample_sequence"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--random", action="store_true", help="untrained tiny network (meaningless poses)")
    parser.add_argument("--frame", type=int, default=0)
    args = parser.parse_args()

    if args.random:
        from lapose.model.checkpoint import write_random_checkpoint

        args.ckpt = write_random_checkpoint(Path(tempfile.mkdtemp()) / "tiny.pt", "tiny")
    estimator = api.load_estimator(args.ckpt, device="cpu")

    prefix = SAMPLE / "nocs" / f"{args.frame:06d}"
    rgb = nd.read_color(f"{prefix}_color.png")
    instance_ids = nd.read_mask(f"{prefix}_mask.png")
    detections = []
    for row in nd.read_meta(f"{prefix}_meta.txt"):
        mask = instance_ids == row.inst_id
        if row.cls_id > 0 and mask.any():
            detections.append({"class_id": row.cls_id, "bbox": mask_to_bbox(mask), "mask": mask, "score": 1.0})

    poses = api.estimate_poses(rgb, api.read_camera(SAMPLE), detections, estimator)
    for det, pose in zip(detections, poses):
        print(f"class {det['class_id']}: t = {np.round(pose.t, 3).tolist()} m, "
              f"size = {np.round(pose.size, 3).tolist()} m, d = {pose.d:.3f} m")
    gt = api.read_poses(SAMPLE / "poses_gt.jsonl")[args.frame].instances
    print(f"{len(poses)} objects; ground truth t (m): {[np.round(g.t, 3).tolist() for g in gt]}")


if __name__ == "__main__":
    main()
