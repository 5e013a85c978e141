"""How much does the depth calibration help, and with how many confidence bins?

    python bench/bench_depth_calibration.py --train-eval runs/eval_train1000 --fit-images 600 \
        --bins 1,2,3,4 [--test-eval runs/eval_test]

Both folders are ``lapose eval`` outputs of the same uncalibrated checkpoint with ground-truth
masks (``--train-eval`` on ``--split train``).  For each bin count the calibration
(:mod:`lapose.model.calibration`) is fitted on the first ``--fit-images`` training images and
scored on the remaining ones (the choice of the bin count uses training images only); with
``--test-eval`` the same fit is also applied to the test split, for the report.  One JSON line per
variant: the seven headline normalised mAPs (NIoU25, NIoU50, 10°0.2d, 10°0.5d, 10°, 0.2d, 0.5d)
and their mean, on the held-back training images and on the test split.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lapose.evaluation.calibration import apply_to_results, fit_from_results  # noqa: E402
from lapose.evaluation.metrics import evaluate_results  # noqa: E402
from lapose.formats.nocs_results import read_results  # noqa: E402
from lapose.model.calibration import MIN_INSTANCES  # noqa: E402

HEADLINE = ("NIoU25", "NIoU50", "10deg0.2d", "10deg0.5d", "10deg", "0.2d", "0.5d")


def headline(records: list[dict]) -> dict:
    m = evaluate_results(records)["norm"]["mAP"]
    row = {k: round(float(m[k]), 2) for k in HEADLINE}
    row["mean"] = round(float(np.mean([m[k] for k in HEADLINE])), 2)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-eval", required=True, help="lapose eval --split train output folder")
    parser.add_argument("--test-eval", default=None, help="lapose eval output folder of the test split (report only)")
    parser.add_argument("--fit-images", type=int, default=600, help="training images the calibration is fitted on")
    parser.add_argument("--bins", default="1,2,3,4", help="comma-separated confidence bin counts to compare")
    parser.add_argument("--min-instances", type=int, default=MIN_INSTANCES)
    args = parser.parse_args(argv)
    try:
        bins = [int(b) for b in args.bins.split(",")]
    except ValueError:
        parser.error(f"--bins: expected comma-separated integers, got {args.bins!r}")
    if not bins or min(bins) < 1:
        parser.error(f"--bins: every bin count must be >= 1, got {args.bins!r}")
    train = read_results(Path(args.train_eval) / "results.pkl")
    if not 0 < args.fit_images < len(train):
        parser.error(f"--fit-images must be between 1 and {len(train) - 1} (the train eval has {len(train)} images)")
    fit, held = train[:args.fit_images], train[args.fit_images:]
    test = read_results(Path(args.test_eval) / "results.pkl") if args.test_eval else None
    base = {"variant": "uncalibrated", "held_back_train": headline(held)}
    if test is not None:
        base["test"] = headline(test)
    print(json.dumps(base), flush=True)
    for b in bins:
        calibration = fit_from_results(fit, f"{args.train_eval} (first {args.fit_images})", b, args.min_instances)
        row = {"variant": f"{b} bin(s)", "fit_images": len(fit), "held_back_images": len(held),
               "factors": calibration.by_name(), "held_back_train": headline(apply_to_results(held, calibration))}
        if test is not None:
            row["test"] = headline(apply_to_results(test, calibration))
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
