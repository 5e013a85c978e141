"""Training-step throughput of the built-in detector: fp32 vs bf16 autocast, interleaved (issue #11).

    .venv/bin/python bench/bench_detector_train.py --data DIR [--images 64] [--rounds 6] [--steps 2]
                                                   [--batch-size 4] [--image-size 256] [--threads 2]

Batches are built once from ``--data`` (``lapose data generate`` output) with the training
augmentation, so the timed part is the step alone (forward with losses, backward, gradient clip,
SGD).  The variants run in turns, ``--steps`` steps each per round, so load from other processes
hits both alike; printed are the medians over rounds of wall-clock images/s and of images per
CPU-second of this process (``time.process_time``, steadier on a shared machine).  The first
round is a warm-up and not counted.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="NOCS-layout training images (lapose data generate output)")
    parser.add_argument("--images", type=int, default=64, help="images to build the batches from")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--steps", type=int, default=2, help="steps per variant per round")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    from pipeline.detector.augment import DetectorAugConfig
    from pipeline.detector.data import DetectionDataset, collate, find_prefixes
    from pipeline.detector.model import DetectorConfig, build_maskrcnn

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    prefixes = find_prefixes(args.data)[: args.images]
    dataset = DetectionDataset(prefixes, train=True, seed=0, augment=DetectorAugConfig())
    t0 = time.perf_counter()
    batches = [collate([dataset[(i * args.batch_size + j) % len(dataset)] for j in range(args.batch_size)])
               for i in range(max(1, len(dataset) // args.batch_size))]
    data_rate = len(batches) * args.batch_size / (time.perf_counter() - t0)
    model = build_maskrcnn(DetectorConfig(min_size=args.image_size, max_size=max(640, 2 * args.image_size)))
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=1e-3, momentum=0.9, weight_decay=1e-4)

    def step(batch, bf16: bool) -> float:
        images, targets = batch
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            losses = model(list(images), list(targets))
        loss = sum(loss.float() for loss in losses.values())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        return float(loss.detach())

    variants = {"fp32": False, "bf16 autocast": True}
    wall: dict[str, list[float]] = {v: [] for v in variants}
    cpu: dict[str, list[float]] = {v: [] for v in variants}
    k = 0
    for rnd in range(args.rounds + 1):
        order = list(variants) if rnd % 2 == 0 else list(reversed(variants))
        for name in order:
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                step(batches[k % len(batches)], variants[name])
                k += 1
            n = args.steps * args.batch_size
            if rnd > 0:
                wall[name].append(n / (time.perf_counter() - w0))
                cpu[name].append(n / (time.process_time() - c0))
    print(f"detector training step, batch {args.batch_size}, short side {args.image_size}, {args.threads} threads, "
          f"{args.rounds} rounds x {args.steps} steps (data loader alone: {data_rate:.1f} images/s, 1 process)")
    base_w, base_c = statistics.median(wall["fp32"]), statistics.median(cpu["fp32"])
    for name in variants:
        w, c = statistics.median(wall[name]), statistics.median(cpu[name])
        print(f"  {name:14s} {w:6.2f} images/s wall ({w / base_w:4.2f}x)   {c:6.2f} images per CPU-s ({c / base_c:4.2f}x)"
              f"   spread {min(wall[name]):.2f}-{max(wall[name]):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
