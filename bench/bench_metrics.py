"""Time the NOCS evaluator (``lapose metrics``) on a synthetic REAL275-size results set and print the metrics.

    .venv/bin/python bench/bench_metrics.py [--images 2750] [--seed 0] [--no-curves] [--no-legacy]

The set comes from :func:`lapose.evaluation.synthetic.synthetic_results` (about 5 objects and 6
predictions per image, mid-quality noise); the figure is the wall time of
:func:`lapose.evaluation.metrics.evaluate_results` on it.
"""
from __future__ import annotations

import argparse
import time

from lapose.evaluation.metrics import evaluate_results, format_table
from lapose.evaluation.synthetic import synthetic_results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="time the evaluator on a synthetic results set")
    parser.add_argument("--images", type=int, default=2750)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-curves", action="store_true")
    parser.add_argument("--no-legacy", action="store_true")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    records = synthetic_results(args.images, args.seed)
    made = time.perf_counter()
    result = evaluate_results(records, legacy=not args.no_legacy, return_curves=not args.no_curves)
    done = time.perf_counter()
    metrics = result[0] if isinstance(result, tuple) else result
    n_gt = sum(len(r["gt_class_ids"]) for r in records)
    n_pred = sum(len(r["pred_class_ids"]) for r in records)
    print(format_table(metrics, "norm"))
    print(format_table(metrics, "abs"))
    print(f"{args.images} images, {n_gt} GTs, {n_pred} predictions: generated in {made - start:.2f} s, "
          f"evaluated in {done - made:.2f} s (curves: {not args.no_curves}, legacy: {not args.no_legacy})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
