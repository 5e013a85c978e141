"""Run the pose pipeline on the bundled sample sequence through ``pipeline.api`` and print the result.

Usage (from the repository root):
    .venv/bin/python examples/run_pipeline/run_pipeline.py [--ckpt MODEL.pt] [--out out/examples/run_pipeline]

The sample's ground-truth masks stand in for a detector (``gt_masks=True``).  Without --ckpt the
bundled model (models/) is used; if there is none, a randomly initialised *tiny* checkpoint is
written under OUT and used, so the mechanics can be seen (its poses are meaningless).
"""
import argparse
import os
import sys
import time
from pathlib import Path

from pipeline import api

REPO = Path(__file__).resolve().parents[2]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", default=None, help="pose checkpoint (default: bundled, else a random tiny one)")
    parser.add_argument("--out", default="out/examples/run_pipeline")
    args = parser.parse_args()

    ckpt = args.ckpt
    if ckpt is None:
        try:
            api.load_estimator()  # is there a bundled model?
        except ValueError as exc:
            from lapose.model.checkpoint import write_random_checkpoint

            print(f"no bundled model ({str(exc).split(';')[0]}); using an UNTRAINED tiny checkpoint")
            os.makedirs(args.out, exist_ok=True)
            ckpt = write_random_checkpoint(os.path.join(args.out, "random_tiny.pt"), "tiny")
    start = time.perf_counter()
    summary = api.run_sequence(REPO / "examples" / "sample_sequence", Path(args.out) / "run", ckpt=ckpt,
                               gt_masks=True, no_video=True, overwrite=True, progress="none")
    print(summary.text())
    frames = api.read_poses(Path(args.out) / "run" / "poses.jsonl")
    first = frames[0].instances[0]
    print(f"{len(frames)} frames in poses.jsonl; frame 0, track {first.track_id} ({first.category}): "
          f"t = {[round(v, 3) for v in first.t]} m, size = {[round(v, 3) for v in first.size]} m")
    print(f"wall {time.perf_counter() - start:.1f} s")
    return 1 if summary.failed else 0


if __name__ == "__main__":
    sys.exit(main())
