"""Did the NOCS head learn object coordinates?  Per-class μ error against two references.

    python bench/bench_nocs.py --ckpt stage4=models/lapose_default.pt [--ckpt LABEL=CKPT ...] \
        --data /work/data/bench --split test --instances 300 --frame-size 640x480

For each checkpoint, on the same ``--instances`` crops (drawn with ``--seed`` from the split; the
deterministic test-time crop, ground-truth masks), prints one JSON line per category: the mean
|μ − x| per channel (x, y, z; NOCS units) of each stream, of predicting μ = 0 (``zero``), and of the
true map turned by the network's own rotation error (``truth_at_predicted_rotation``).
:mod:`lapose.evaluation.nocs_agreement` defines them.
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
from lapose.model.checkpoint import load_checkpoint  # noqa: E402
from pipeline.cli.train import parse_frame_size  # noqa: E402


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
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    specs = []
    for spec in args.ckpt:
        label, _, path = spec.partition("=")
        if not path:
            p.error(f"--ckpt {spec!r}: expected LABEL=CKPT")
        specs.append((label, path))
    for label, path in specs:
        model = load_checkpoint(path).model.eval()
        ds = NocsInstanceDataset([SourceSpec(args.data, split=args.split, frame_size=parse_frame_size(args.frame_size))],
                                 SampleConfig.for_model(model.config, train=False), seed=args.seed)
        picked = np.random.RandomState(args.seed).choice(len(ds), min(args.instances, len(ds)), replace=False)
        per_key: dict[str, list[torch.Tensor]] = {}
        categories: list[torch.Tensor] = []
        for start in range(0, len(picked), args.batch_size):
            batch = collate([ds[int(i)] for i in picked[start:start + args.batch_size]])
            with torch.no_grad():
                out = model(rgb_conv=batch.get("rgb_conv"), rgb_dino=batch.get("rgb_dino"), coord2d=batch["coord2d"],
                            mask=batch["mask"], cat_index=batch["cat_index"])
            for key, value in nocs_map_errors(out, batch, model.config.out_res).items():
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
