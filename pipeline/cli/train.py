"""``lapose train`` and ``lapose train-scale``: train the pose network / the scale net (docs/training.md)."""
from __future__ import annotations

import argparse
import json

from lapose.model.config import SIZE_HEAD_FEATURES

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).


def parse_mix(text: str | None, n_sources: int) -> list[float]:
    """``--mix`` ``3:1`` (or ``3,1``; a single number R means R:1 for two sources) → one weight per source."""
    if text is None:
        return [1.0] * n_sources
    parts = [p for p in text.replace(",", ":").split(":") if p.strip()]
    try:
        weights = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--mix {text!r}: expected weights like 3:1") from None
    if len(weights) == 1 and n_sources == 2:
        weights = [weights[0], 1.0]
    if len(weights) != n_sources:
        raise ValueError(f"--mix {text!r} gives {len(weights)} weights for {n_sources} --data sources")
    if any(w <= 0 for w in weights):
        raise ValueError(f"--mix {text!r}: weights must be positive")
    return weights


def parse_category_weights(text: str | None) -> tuple[tuple[str, float], ...]:
    """``--category-weights camera=2,mug=2`` → (("camera", 2.0), ("mug", 2.0)); None → ().  Only the
    syntax is checked here; names and values are checked by :class:`lapose.training.TrainConfig`."""
    if text is None:
        return ()
    pairs = []
    for item in (p.strip() for p in text.split(",")):
        name, sep, value = item.partition("=")
        try:
            weight = float(value)
        except ValueError:
            weight = None
        if not sep or weight is None:
            raise ValueError(f"--category-weights {text!r}: expected CATEGORY=WEIGHT pairs like camera=2,mug=2")
        pairs.append((name.strip(), weight))
    return tuple(pairs)


def parse_frame_size(text: str | None) -> tuple[int, int] | None:
    """``640x480`` → (640, 480); None stays None."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--frame-size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if w < 2 or h < 2:
        raise ValueError(f"--frame-size {text!r}: width and height must be >= 2")
    return w, h


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", required=True,
                   help="NOCS-layout folder with <split>_list.txt (repeat to mix several; see --mix)")
    p.add_argument("--mix", default=None, help="mixing weights of the --data folders, e.g. 3:1 (default equal)")
    p.add_argument("--split", default="train", help="list file to read in every --data folder (default train)")
    p.add_argument("--category-weights", default=None, metavar="CAT=W,...",
                   help="sample these categories more (or less) often, e.g. camera=2,mug=2 (others keep 1)")
    p.add_argument("--frame-size", default=None,
                   help="resample frames to WIDTHxHEIGHT before cropping (e.g. 640x480 for half-size renders)")
    p.add_argument("--out", required=True, help="run folder (log.csv, last.pt, the final checkpoint)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--samples-per-epoch", type=int, default=None,
                   help="instances per epoch (default: all instances of all sources)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (schedule fits it)")
    p.add_argument("--time-budget-min", type=float, default=None,
                   help="wall-clock cap in minutes of the training loop: the step count is fitted to it after "
                        "each epoch, and a run still short of its steps stops when it is spent")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup-steps", type=int, default=100, help="linear warm-up steps (official 100)")
    p.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (a visible GPU, else CPU), cpu or cuda[:N]")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last finished epoch")
    p.add_argument("--no-augment", action="store_true", help="no colour augmentation / mask noise (DZI stays)")
    p.add_argument("--no-dzi", action="store_true", help="no dynamic zoom-in: train on the test-time crop")
    p.add_argument("--refresh-sources", action="store_true",
                   help="re-read the list files every epoch (train while the generator is still adding images)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="forward-pass precision: auto (bf16 where the CPU has AMX/AVX-512-BF16 or the GPU "
                        "supports it, else fp32), bf16 autocast (losses and pose decoding stay fp32) or fp32")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train the LaPose pose network on NOCS-layout data",
                              description="Train the pose network (Ranger, lr 1e-3, warm-up, flat + cosine from 72%%, "
                                          "grad clip 5); writes OUT/model.pt.")
    p.add_argument("--preset", default="small", help="model preset: paper, small or tiny (default small)")
    p.add_argument("--ablation", default=None, help="paper ablation row A-G on top of the preset")
    p.add_argument("--coord-weight", type=float, default=None, metavar="W",
                   help="weight of each stream's NOCS uncertainty loss in the total (the paper's λ_3D; default: with "
                        "--init, the weight that checkpoint was trained with, else the paper's 0.1)")
    p.add_argument("--init", default=None,
                   help="start from this pose checkpoint (fine-tuning; its architecture is kept when its preset "
                        "is --preset)")
    p.add_argument("--init-partial", action="store_true",
                   help="with --init: load the tensors whose name and shape match; new or changed modules (e.g. "
                        "another --size-head) start fresh")
    p.add_argument("--keep-depth-calibration", action="store_true",
                   help="with --init: keep its depth calibration (lapose calibrate-depth) in this run's checkpoints "
                        "(default: dropped, fit it again after training; the factors are per confidence bin, and a "
                        "fine-tune moves the confidences: docs/training.md)")
    p.add_argument("--size-head", choices=SIZE_HEAD_FEATURES, default=None,
                   help="size head input: both/conv = pooled stream features (paper/official code), geometry = a "
                        "conv net on the NOCS/PnP maps (default: the preset's or the --init checkpoint's)")
    p.add_argument("--train-only", action="append", default=None, metavar="MODULE",
                   help="train only this top-level module of the network (repeatable, e.g. size_head); the rest "
                        "is frozen")
    p.add_argument("--anchor-weight", type=float, default=0.0, metavar="LAMBDA",
                   help="with --init: add LAMBDA x the squared distance of the trained weights from --init's to the "
                        "loss (L2-SP: keeps a fine-tune near its start; default 0: off)")
    p.add_argument("--ema-decay", type=float, default=None, metavar="BETA",
                   help="also average the weights (exponential moving average with decay BETA after every step, "
                        "0 < BETA < 1; 0.995 spans about the last 200 steps) and write the average as OUT/model.pt "
                        "(default: off, the last weights)")
    p.add_argument("--snapshot-every", type=int, default=None, metavar="EPOCHS",
                   help="also write OUT/snapshots/step_NNNNNNN.pt every this many epochs (learning curves)")
    p.add_argument("--dino-weights", default=None, help="local DINOv2 weights file (the stream is then frozen)")
    p.add_argument("--conv-weights", default=None, help="local ConvNeXt weights file")
    _common(p)
    p.set_defaults(func=run_train)

    s = subparsers.add_parser("train-scale", help="train the scale net (metric box diagonal d)",
                              description="Train the scale net of a preset; writes OUT/scale.pt.")
    s.add_argument("--preset", default="small", help="preset whose scale-net configuration is used")
    s.add_argument("--init", default=None, help="start from this scale (or pose+scale) checkpoint")
    _common(s)
    s.set_defaults(func=run_train_scale)


def _config(args):
    from lapose.data.dataset import SourceSpec

    from lapose.losses import LossWeights
    from lapose.training import OptimConfig, TrainConfig

    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    weights = parse_mix(args.mix, len(args.data))
    size = parse_frame_size(args.frame_size)
    sources = tuple(SourceSpec(root=d, split=args.split, weight=w, frame_size=size) for d, w in zip(args.data, weights))
    return TrainConfig(out=args.out, sources=sources, preset=args.preset, ablation=getattr(args, "ablation", None),
                       epochs=args.epochs, batch_size=args.batch_size, samples_per_epoch=args.samples_per_epoch,
                       category_weights=parse_category_weights(args.category_weights),
                       workers=args.workers, seed=args.seed, device=args.device, init=args.init, resume=args.resume,
                       dino_weights=getattr(args, "dino_weights", None), conv_weights=getattr(args, "conv_weights", None),
                       augment=not args.no_augment, dzi=not args.no_dzi, refresh_sources=args.refresh_sources, max_steps=args.max_steps,
                       precision=args.precision, progress=not args.no_progress, optim=OptimConfig(lr=args.lr, warmup_steps=args.warmup_steps),
                       loss=None if getattr(args, "coord_weight", None) is None else LossWeights(coord=args.coord_weight),
                       time_budget_s=None if args.time_budget_min is None else 60.0 * args.time_budget_min,
                       init_partial=getattr(args, "init_partial", False), size_head=getattr(args, "size_head", None),
                       keep_depth_calibration=getattr(args, "keep_depth_calibration", False),
                       snapshot_every=getattr(args, "snapshot_every", None),
                       anchor_weight=getattr(args, "anchor_weight", 0.0),
                       ema_decay=getattr(args, "ema_decay", None),
                       train_only=tuple(getattr(args, "train_only", None) or ()))


def _report(result) -> None:
    print(json.dumps({"out": result.out, "steps": result.steps, "epochs_done": result.epochs_done,
                      "seconds": round(result.seconds, 1), "samples_per_s": round(result.samples_per_second, 3),
                      "final": result.final, "first_total": result.first_losses.get("total"),
                      "last_total": result.last_losses.get("total")}))


def run_train(args) -> int:
    from lapose.training import train

    _report(train(_config(args)))
    return 0


def run_train_scale(args) -> int:
    from lapose.training import train_scale

    _report(train_scale(_config(args)))
    return 0
