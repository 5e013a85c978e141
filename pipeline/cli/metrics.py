"""``lapose metrics RESULTS --out DIR``: LaPose's corrected NOCS metrics of a NOCS-format results set."""
from __future__ import annotations

import argparse
import sys
import time

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "metrics", help="compute the (corrected) NOCS metrics of NOCS-format results",
        description="Compute LaPose's corrected NOCS metrics (absolute and scale-agnostic) of a results set "
                    "and write OUT/metrics.json and OUT/curves.json (docs/metrics.md).")
    parser.add_argument("results", help="a folder of results_*.pkl files, or one .pkl holding a list of per-image dicts")
    parser.add_argument("--out", required=True, help="output folder for metrics.json, curves.json and plots")
    parser.add_argument("--plots", action="store_true", help="also write ap_curves_norm.png and ap_curves_abs.png")
    parser.add_argument("--no-legacy", action="store_true",
                        help="skip the original-NOCS variant (the 'legacy_nocs' block)")
    parser.add_argument("--no-clip", action="store_true",
                        help="do not clip the arccos argument of the rotation error (exactly LaPose's code: a "
                             "rounding NaN then passes every threshold)")
    parser.add_argument("--quiet", action="store_true", help="do not print the tables")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lapose.evaluation.metrics import LAPOSE, MetricsConfig, evaluate_and_write, format_table
    from lapose.formats.atomic import check_output_folder
    from lapose.formats.nocs_results import convention_warnings, read_results

    start = time.perf_counter()
    check_output_folder(args.out, "--out")
    records = read_results(args.results)
    for message in convention_warnings(records):
        print(f"lapose metrics: warning: {message}", file=sys.stderr)
    config = MetricsConfig(clip_arccos=False) if args.no_clip else LAPOSE
    metrics = evaluate_and_write(records, args.out, config=config, legacy=not args.no_legacy, plots=args.plots)
    if not args.quiet:
        print(format_table(metrics, "norm", "scale-agnostic (norm), AP %"))
        print()
        print(format_table(metrics, "abs", "metric (abs), AP %"))
        if "legacy_nocs" in metrics:
            print()
            print(format_table(metrics["legacy_nocs"], "abs",
                               "original NOCS protocol (legacy_nocs.abs: axis-0 IoU, GT-filtered) - not comparable"))
        n_gt = sum(len(r["gt_class_ids"]) for r in records)
        n_pred = sum(len(r["pred_class_ids"]) for r in records)
        print(f"\n{len(records)} images, {n_gt} ground truths, {n_pred} predictions; "
              f"{time.perf_counter() - start:.1f} s; wrote {args.out}/metrics.json")
    return 0
