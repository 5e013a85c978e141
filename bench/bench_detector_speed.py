"""Detector speed against accuracy: batch-norm folding and the number of RPN proposals, side by side.

    .venv/bin/python bench/bench_detector_speed.py --ckpt models/detector_default.pt \
        --data /work/data/bench/test --limit 500 --proposals 300,100,50 --threads 2 --rounds 7

Variants of one checkpoint: ``unfolded`` (the model as trained, ``DetectorConfig.test_proposals``
as stored), ``folded/P`` for each ``--proposals`` P (the backbone's batch norms folded into
its convs, :func:`pipeline.detector.inference.fold_batchnorm`, and P proposals kept after the
RPN's NMS) and ``folded+channels_last/P`` (what ``Detector.from_checkpoint`` loads:
:func:`pipeline.detector.inference.prepare_for_inference`).  Each is scored (COCO box/mask AP50, pycocotools as ``lapose eval-detector``) on the
first ``--limit`` images of ``--data``, then timed on the 640×480 frames of ``--sequence``: one
warm-up pass, then ``--rounds`` rounds, each running every variant once in a rotated order, so a
drifting load on a shared machine hits every variant alike.  Prints one JSON object: per
variant AP50s, median and per-round ms per frame, and the load average around the timing.
``--limit 0`` skips the scoring and ``--rounds 0`` the timing (time on an idle machine, score
whenever).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=str(REPO / "models" / "detector_default.pt"))
    parser.add_argument("--data", default=None, help="a generated split (e.g. DATA/test) to score AP50 on")
    parser.add_argument("--limit", type=int, default=500, help="images of --data scored per variant (0: no scoring)")
    parser.add_argument("--sequence", default=str(REPO / "examples" / "sample_sequence"),
                        help="frames timed (its frames/ folder)")
    parser.add_argument("--proposals", default="300,100,50", help="comma-separated test_proposals of the folded variants")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7, help="timing rounds (0: no timing)")
    args = parser.parse_args(argv)
    try:
        proposals = [int(p) for p in args.proposals.split(",")]
    except ValueError:
        parser.error(f"--proposals: expected comma-separated integers, got {args.proposals!r}")
    if args.limit < 0 or args.rounds < 0:
        parser.error("--limit and --rounds must be >= 0")
    if args.limit and not args.data:
        parser.error("--data is needed to score (or pass --limit 0)")

    import torch

    from pipeline.detector import Detector, load_detector_checkpoint
    from pipeline.detector.evaluate import evaluate_detector, select_prefixes
    from pipeline.detector.inference import fold_batchnorm, prepare_for_inference, rebuilt_with
    from pipeline.run.inputs import FrameReader, list_frames

    torch.set_num_threads(args.threads)
    trained, config, _ = load_detector_checkpoint(args.ckpt)
    variants: dict[str, Detector] = {f"unfolded/{config.test_proposals}": Detector(trained, config)}
    for p in proposals:
        cfg = replace(config, test_proposals=p)
        folded = rebuilt_with(trained, cfg)
        fold_batchnorm(folded.backbone)
        variants[f"folded/{p}"] = Detector(folded, cfg)
        variants[f"folded+channels_last/{p}"] = Detector(prepare_for_inference(rebuilt_with(trained, cfg)), cfg)

    prefixes = select_prefixes(args.data, None, 0, args.limit) if args.limit else []
    report: dict = {"checkpoint": os.path.abspath(args.ckpt), "data": args.data and os.path.abspath(args.data),
                    "images": len(prefixes), "threads": torch.get_num_threads(),
                    "variants": {name: {} for name in variants}}
    for name, det in variants.items():
        if not prefixes:
            break
        m = evaluate_detector(det, prefixes)
        report["variants"][name].update({"box_AP50": m["box"]["AP50"], "mask_AP50": m["mask"]["AP50"],
                                    "box_AP": m["box"]["AP"], "mask_AP": m["mask"]["AP"]})
        print(f"{name}: box AP50 {m['box']['AP50']:.4f} mask AP50 {m['mask']['AP50']:.4f}", file=sys.stderr, flush=True)

    reader = FrameReader()
    frames = [reader.read(ref) for ref in list_frames(args.sequence)] if args.rounds else []
    names = list(variants)
    for name in names if frames else []:
        variants[name].detect(frames[:2])   # warm-up
    per_round: dict[str, list[float]] = {n: [] for n in names}
    load_before = os.getloadavg()
    for r in range(args.rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            start = time.perf_counter()
            variants[name].detect(frames)
            per_round[name].append(1000.0 * (time.perf_counter() - start) / len(frames))
    report["timing"] = {"frames": len(frames), "frame_size": list(frames[0].shape[:2]) if frames else None,
                        "rounds": args.rounds,
                        "load_before": [round(v, 2) for v in load_before],
                        "load_after": [round(v, 2) for v in os.getloadavg()]}
    for name in names if frames else []:
        report["variants"][name].update(ms_per_frame=round(float(np.median(per_round[name])), 1),
                                        ms_rounds=[round(v, 1) for v in per_round[name]])
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
