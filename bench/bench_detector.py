"""Quality and speed of a detector checkpoint: COCO box/mask AP on held-out generated images and on the sample.

    .venv/bin/python bench/bench_detector.py --ckpt models/detector_default.pt \
        [--data DIR --val-fraction 0.15 --seed 0] [--sequence examples/sample_sequence] [--threads 1]

``--data`` re-creates the training run's held-out split (same fraction and seed as
``lapose train-detector``); ``--sequence`` scores the ground-truth masks of a generated
sequence's ``nocs/`` folder.  Prints COCO box and mask AP/AP50/AP75 (pycocotools, as
``lapose eval-detector``), precision/recall at the pipeline's default --min-score and images/s.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=str(REPO / "models" / "detector_default.pt"))
    parser.add_argument("--data", default=None, help="training data root (scores its held-out split)")
    parser.add_argument("--val-fraction", type=float, default=0.15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sequence", default=str(REPO / "examples" / "sample_sequence"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    import torch

    from pipeline.detector import Detector
    from pipeline.detector.data import find_prefixes, split_prefixes
    from pipeline.detector.evaluate import evaluate_detector, format_report

    torch.set_num_threads(args.threads)
    det = Detector.from_checkpoint(args.ckpt)
    sets = {}
    if args.data:
        sets["held_out"] = split_prefixes(find_prefixes(args.data), args.val_fraction, args.seed)[1]
    if args.sequence and Path(args.sequence, "nocs").is_dir():
        sets["sample_sequence"] = find_prefixes(Path(args.sequence, "nocs"))
    results = {"checkpoint": args.ckpt, "threads": args.threads}
    for name, prefixes in sets.items():
        t0 = time.perf_counter()
        metrics = evaluate_detector(det, prefixes)
        metrics["images_per_s"] = len(prefixes) / (time.perf_counter() - t0)
        results[name] = metrics
        print(f"{name}: {format_report(metrics)}; {metrics['images_per_s']:.2f} images/s (incl. scoring)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
