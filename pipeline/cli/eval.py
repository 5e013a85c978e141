"""``lapose eval --ckpt CKPT --data DIR --out DIR``: run a model on a test split and compute every metric."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).
from pipeline.cli.train import parse_frame_size


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help="run a trained model on a NOCS-layout test split and compute the metrics",
        description="Run the model on every test image (ground-truth boxes and masks, or a detection pkl), write "
                    "OUT/results.pkl, OUT/metrics.json (same code as 'lapose metrics'), AP curves, μ/σ² "
                    "visualisations and the PnP-RANSAC baseline in OUT/baseline_pnp/ (docs/training.md).")
    p.add_argument("--ckpt", required=True, help="pose checkpoint (e.g. RUN/model.pt or models/lapose_default.pt)")
    p.add_argument("--scale-ckpt", default=None, help="scale-net checkpoint (default: the one inside --ckpt, if any)")
    p.add_argument("--data", required=True, help="NOCS-layout folder with <split>_list.txt")
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--detections", default="gt",
                   help="'gt' (ground-truth boxes and masks, default) or a DualPoseNet/NOCS detection pkl or folder")
    p.add_argument("--frame-size", default=None, help="resample frames to WIDTHxHEIGHT (as in training)")
    p.add_argument("--limit", type=int, default=None, help="only the first N images")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="network precision: fp32, or bf16 autocast (pose decoding stays fp32)")
    p.add_argument("--device", default="auto", help="auto (a visible GPU, else CPU), cpu or cuda[:N]")
    p.add_argument("--no-baseline", action="store_true", help="skip the PnP-RANSAC baseline")
    p.add_argument("--visualise", type=int, default=4, help="objects in the μ/σ² figures (0: none)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--quiet", action="store_true", help="do not print the tables")
    p.set_defaults(func=run)

    c = subparsers.add_parser(
        "calibrate-depth", help="fit the per-category depth calibration of a pose checkpoint on training images",
        description="Fit one factor per category on t/d (the median of z_gt/z_pred; docs/training.md, "
                    "'Depth calibration') from 'lapose eval --ckpt CKPT --split train' output, and write CKPT with the "
                    "factors to --out (the input checkpoint is never changed).")
    c.add_argument("--ckpt", required=True, help="the (uncalibrated) pose checkpoint that --eval evaluated")
    c.add_argument("--eval", required=True, dest="eval_dir",
                   help="output folder of lapose eval --ckpt CKPT --split train (results.pkl, eval_summary.json)")
    c.add_argument("--out", required=True, help="calibrated checkpoint file to write")
    c.add_argument("--confidence-bins", type=int, default=None,
                   help="equal-count confidence bins per category, one factor each [3]")
    c.add_argument("--min-instances", type=int, default=None,
                   help="fewest matched crops per bin for a category to be fitted (others keep 1.0) [30]")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    c.set_defaults(func=run_calibrate)


def run_calibrate(args) -> int:
    from lapose.evaluation.calibration import calibrate_checkpoint
    from lapose.model.calibration import CONFIDENCE_BINS, MIN_INSTANCES

    bins = CONFIDENCE_BINS if args.confidence_bins is None else args.confidence_bins
    min_instances = MIN_INSTANCES if args.min_instances is None else args.min_instances
    calibration = calibrate_checkpoint(args.ckpt, args.eval_dir, args.out, bins, min_instances, args.overwrite)
    for (name, factors), n in zip(calibration.by_name().items(), calibration.instances):
        shown = " ".join(f"{f:.4f}" for f in factors)
        print(f"  {name:7s} factors {shown}" + (f" ({n} crops)" if n else " (not fitted: too few crops)"))
    print(f"factors per confidence bin, lowest confidence first; wrote {args.out}")
    return 0


def run(args) -> int:
    from lapose.evaluation.eval_model import EvalConfig, evaluate_model
    from lapose.evaluation.metrics import format_table

    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    config = EvalConfig(ckpt=args.ckpt, data=args.data, out=args.out, split=args.split, scale_ckpt=args.scale_ckpt,
                        detections=args.detections, frame_size=parse_frame_size(args.frame_size), device=args.device,
                        batch_size=args.batch_size, precision=args.precision, limit=args.limit, baseline=not args.no_baseline,
                        visualise=args.visualise, progress=not args.no_progress)
    summary = evaluate_model(config)
    if not args.quiet:
        metrics = json.loads((Path(args.out) / "metrics.json").read_text())
        print(format_table(metrics, "norm", "LaPose, scale-agnostic (norm), AP %"))
        print()
        print(format_table(metrics, "abs", "LaPose, metric (abs), AP %"))
        if config.baseline:
            base = json.loads((Path(args.out) / "baseline_pnp" / "metrics.json").read_text())
            print()
            print(format_table(base, "norm", "PnP-RANSAC baseline, scale-agnostic (norm), AP %"))
        print(f"\n{summary['images']} images, {summary['objects']} objects; model {summary['objects_per_s_model']:.2f} "
              f"objects/s, end to end {summary['objects_per_s_total']:.2f} objects/s; wrote {args.out}")
    return 0
