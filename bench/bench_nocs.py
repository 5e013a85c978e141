"""Did the NOCS head learn object coordinates?  Per-class μ error against two references.

    python bench/bench_nocs.py --ckpt stage4=models/lapose_default.pt [--ckpt LABEL=CKPT ...] \
        --data /work/data/bench --split test --instances 300 --frame-size 640x480

For each checkpoint, on the same ``--instances`` crops (drawn with ``--seed`` from the split; the
deterministic test-time crop, ground-truth masks), prints one JSON line per category: the mean
|μ − x| per channel (x, y, z; NOCS units) of each stream, of predicting μ = 0 (``zero``), and of the
true map turned by the network's own rotation error (``truth_at_predicted_rotation``).
:mod:`lapose.evaluation.nocs_agreement` defines them.

``--overfit STEPS`` asks instead whether the head *can* fit those coordinates: it trains a copy of
the (single) checkpoint for STEPS steps on the picked crops only (``--categories``, asymmetric
instances; AdamW, ``--lr``, ``--coord-weight``, batches of 16 drawn from them, fp32) and prints the
same errors on those crops every 50 steps.  Errors that fall far below ``zero`` mean targets, head
and loss are sound and a failure on held-out crops is one of generalisation.

    python bench/bench_nocs.py --ckpt stage5=models/lapose_default.pt --data /work/data/bench \
        --frame-size 640x480 --instances 32 --categories camera,laptop,mug --overfit 200
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lapose.categories import CATEGORIES  # noqa: E402
from lapose.data.dataset import NocsInstanceDataset, SampleConfig, SourceSpec, collate  # noqa: E402
from lapose.evaluation.nocs_agreement import nocs_map_errors  # noqa: E402
from lapose.losses.total import LossWeights  # noqa: E402
from lapose.model.checkpoint import load_checkpoint  # noqa: E402
from lapose.training.trainer import batch_outputs, pose_losses  # noqa: E402
from pipeline.cli.train import parse_frame_size  # noqa: E402


def batch_errors(model, batch: dict) -> dict[str, torch.Tensor]:
    """Per-instance (B, 3) errors of :func:`nocs_map_errors` for one collated batch, in eval mode."""
    was = model.training
    model.eval()
    with torch.no_grad():
        out = batch_outputs(model, batch)
    model.train(was)
    return nocs_map_errors(out, batch, model.config.out_res)


def overfit(model, samples: list[dict], steps: int, lr: float, coord_weight: float, seed: int) -> None:
    """Train ``model`` on ``samples`` only and print their μ errors every 50 steps (see the docstring)."""
    batch = collate(samples)
    torch.manual_seed(seed)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr)
    weights = LossWeights(coord=coord_weight)

    def show(step: int) -> None:
        errors = batch_errors(model, batch)
        print(json.dumps({"step": step, "n": len(samples),
                          **{k: [round(float(x), 3) for x in v.mean(dim=0)] for k, v in errors.items()}}), flush=True)

    show(0)
    model.train()
    for step in range(1, steps + 1):
        pick = torch.randint(0, len(samples), (min(16, len(samples)),))
        terms = pose_losses(model, {k: v[pick] for k, v in batch.items()}, "fp32", weights)
        optimiser.zero_grad()
        terms["total"].backward()
        optimiser.step()
        if step % 50 == 0 or step == steps:
            show(step)


def pick_samples(ds, count: int, seed: int, categories: list[str] | None, asymmetric_only: bool) -> list[dict]:
    """Up to ``count`` samples in a seeded random order, of ``categories`` only (all when None).

    The order is ``RandomState(seed).permutation``, so with no filter these are the crops that
    ``RandomState(seed).choice(len(ds), count, replace=False)`` draws."""
    wanted = None if categories is None else {CATEGORIES.index(c) for c in categories}
    samples = []
    for i in np.random.RandomState(seed).permutation(len(ds)):
        sample = ds[int(i)]
        if (wanted is None or int(sample["cat_index"]) in wanted) and not (asymmetric_only and bool(sample["symmetric"])):
            samples.append(sample)
            if len(samples) == count:
                break
    return samples


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", action="append", required=True, metavar="LABEL=CKPT")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--instances", type=int, default=300)
    p.add_argument("--frame-size", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--categories", default=None, help="comma-separated; only these classes' crops are picked")
    p.add_argument("--overfit", type=int, default=0, metavar="STEPS")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--coord-weight", type=float, default=1.0)
    args = p.parse_args(argv)
    wanted = None
    if args.categories:
        wanted = [c.strip() for c in args.categories.split(",") if c.strip()]
        unknown = [c for c in wanted if c not in CATEGORIES]
        if unknown:
            p.error(f"--categories: unknown {unknown}; expected some of {', '.join(CATEGORIES)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    specs = []
    for spec in args.ckpt:
        label, _, path = spec.partition("=")
        if not path:
            p.error(f"--ckpt {spec!r}: expected LABEL=CKPT")
        specs.append((label, path))
    if args.instances < 1:
        p.error(f"--instances {args.instances}: expected a number of crops ≥ 1")
    if args.overfit < 0 or (args.overfit and len(specs) != 1):
        p.error("--overfit: expected a number of steps ≥ 0 and exactly one --ckpt")
    for label, path in specs:
        model = load_checkpoint(path).model.eval()
        ds = NocsInstanceDataset([SourceSpec(args.data, split=args.split, frame_size=parse_frame_size(args.frame_size))],
                                 SampleConfig.for_model(model.config, train=False), seed=args.seed)
        samples = pick_samples(ds, args.instances, args.seed, wanted, asymmetric_only=bool(args.overfit))
        if not samples:
            p.error(f"{args.data} ({args.split}): no crops match --categories {args.categories}"
                    + (" (asymmetric instances only, for --overfit)" if args.overfit else ""))
        if args.overfit:
            overfit(model, samples, args.overfit, args.lr, args.coord_weight, args.seed)
            return 0
        per_key: dict[str, list[torch.Tensor]] = {}
        categories: list[torch.Tensor] = []
        for start in range(0, len(samples), args.batch_size):
            batch = collate(samples[start:start + args.batch_size])
            for key, value in batch_errors(model, batch).items():
                per_key.setdefault(key, []).append(value)
            categories.append(batch["cat_index"])
        cats = torch.cat(categories).numpy()
        errors = {k: torch.cat(v).numpy() for k, v in per_key.items()}
        for c, name in enumerate(CATEGORIES):
            sel = cats == c
            if sel.any():
                print(json.dumps({"label": label, "category": name, "n": int(sel.sum()),
                                  **{k: [round(float(x), 3) for x in v[sel].mean(axis=0)] for k, v in errors.items()}}))
        print(json.dumps({"label": label, "category": "all", "n": int(len(cats)),
                          **{k: [round(float(x), 3) for x in v.mean(axis=0)] for k, v in errors.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
