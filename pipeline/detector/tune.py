"""Choose a detector checkpoint's inference input size by measurement (``lapose tune-detector``).

The detector trains at one short side (``lapose train-detector --image-size``) with zoom jitter, so
it has seen objects larger than the training size makes them; at inference a larger input can find
small objects better, at a CPU cost that grows with the pixel count.  This module scores each
candidate size on the held-out split ``lapose train-detector`` made (never the test split: the
choice would then be fitted to the figures it is judged by), times each on the same images, and
writes a copy of the checkpoint whose :attr:`DetectorConfig.inference_size` is the size with the
best mask AP50 (ties: the smaller size) among those within ``max_ms`` per image.
"""
from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from lapose.device import DEFAULT_DEVICE, resolve_device
from lapose.formats.atomic import atomic_write_bytes

from .data import load_targets
from .evaluate import DEFAULT_MIN_SCORE, evaluate_detector, select_prefixes
from .inference import Detector, load_inference_model
from .model import MAX_INPUT_SIZE, MIN_INPUT_SIZE


@dataclass(frozen=True)
class InputSizeTuneConfig:
    """``sizes``: candidate short sides in pixels; ``data``/``val_fraction``/``seed``: the training data and
    the held-out split of the ``lapose train-detector`` run (the same fraction and seed);
    ``max_ms``: only sizes whose median time per image is at most this many milliseconds are chosen
    (None: no limit); ``timing_images``/``timing_rounds``: how many held-out images are timed, in how many
    interleaved rounds (the machine's load varies; each size's figure is the median over rounds)."""

    ckpt: str
    data: str
    out: str
    sizes: tuple[int, ...] = (256, 320, 384, 448)
    val_fraction: float = 0.05
    seed: int = 0
    limit: int | None = None
    max_ms: float | None = None
    timing_images: int = 16
    timing_rounds: int = 3
    min_score: float = DEFAULT_MIN_SCORE
    device: str = DEFAULT_DEVICE
    overwrite: bool = False


def parse_sizes(text: str) -> tuple[int, ...]:
    """``"256,320,384"`` → (256, 320, 384); ``ValueError`` naming the expected form."""
    try:
        sizes = tuple(int(part) for part in text.replace(" ", "").split(","))
    except ValueError:
        raise ValueError(f"--sizes must be comma-separated whole pixel counts (e.g. 256,320,384), got {text!r}") from None
    return sizes


def _check(cfg: InputSizeTuneConfig) -> None:
    """Every refusal before any work: options, checkpoint paths, data (the checkpoint is loaded later)."""
    if not cfg.sizes:
        raise ValueError("--sizes must name at least one size")
    if len(set(cfg.sizes)) != len(cfg.sizes):
        raise ValueError(f"--sizes repeats a size: {','.join(map(str, cfg.sizes))}")
    bad = [s for s in cfg.sizes if not MIN_INPUT_SIZE <= s <= MAX_INPUT_SIZE]
    if bad:
        raise ValueError(f"--sizes must lie in [{MIN_INPUT_SIZE}, {MAX_INPUT_SIZE}] pixels, got {bad}")
    if cfg.max_ms is not None and not cfg.max_ms > 0:
        raise ValueError(f"--max-ms must be > 0 milliseconds, got {cfg.max_ms}")
    if cfg.timing_images < 1 or cfg.timing_rounds < 1:
        raise ValueError("--timing-images and --timing-rounds must be >= 1")
    if not 0.0 <= cfg.min_score <= 1.0:
        raise ValueError(f"--min-score must be in [0, 1], got {cfg.min_score}")
    if not os.path.isfile(cfg.ckpt):
        raise ValueError(f"--ckpt {cfg.ckpt!r} does not exist")
    if os.path.abspath(cfg.out) == os.path.abspath(cfg.ckpt):
        raise ValueError("--out must not be --ckpt: the tuned checkpoint is written beside the original")
    if os.path.isdir(cfg.out):
        raise ValueError(f"--out {cfg.out!r} is a folder; give the tuned checkpoint's file name")
    if os.path.exists(cfg.out) and not cfg.overwrite:
        raise ValueError(f"--out {cfg.out!r} exists; pass --overwrite to replace it")


def _timed_ms(detector: Detector, images: Sequence[np.ndarray]) -> float:
    """Mean milliseconds per image of one :meth:`Detector.detect` call per image."""
    start = time.perf_counter()
    for image in images:
        detector.detect([image])
    return 1000.0 * (time.perf_counter() - start) / len(images)


def choose_size(table: Sequence[dict], max_ms: float | None) -> int | None:
    """The size with the best mask AP50 among rows within ``max_ms`` (ties: the smaller); None if none is."""
    allowed = [row for row in table if max_ms is None or row["ms_per_image"] <= max_ms]
    if not allowed:
        return None
    return min(allowed, key=lambda row: (-(row["mask_AP50"] or 0.0), row["size"]))["size"]


def tune_input_size(cfg: InputSizeTuneConfig) -> dict:
    """Measure every size, write the tuned checkpoint to ``cfg.out`` (atomically); returns the report.

    Nothing is written when no size is within ``max_ms`` (``ValueError``) or any input is refused.
    """
    import torch

    _check(cfg)
    prefixes = select_prefixes(cfg.data, cfg.val_fraction, cfg.seed, cfg.limit)
    try:
        model, config, obj = load_inference_model(cfg.ckpt, cfg.device)
    except ValueError as exc:
        raise ValueError(f"cannot use detector checkpoint {cfg.ckpt!r}: {exc}") from exc
    device = str(resolve_device(cfg.device))

    def use(size: int) -> Detector:
        """The one loaded model, its resize transform set to ``size``, as a Detector."""
        sized = replace(config, inference_size=size)
        short, long = sized.inference_sizes()
        model.transform.min_size, model.transform.max_size = (short,), long
        return Detector(model, sized, device)

    rows = {}
    for size in cfg.sizes:
        metrics = evaluate_detector(use(size), prefixes, cfg.min_score)
        rows[size] = {"size": size, "box_AP50": metrics["box"]["AP50"], "mask_AP50": metrics["mask"]["AP50"],
                      "box_AP": metrics["box"]["AP"], "mask_AP": metrics["mask"]["AP"]}
    timing = [load_targets(p)[0] for p in prefixes[:cfg.timing_images]]
    use(cfg.sizes[0]).detect(timing[:1])  # warm-up outside the timing
    per_round: dict[int, list[float]] = {s: [] for s in cfg.sizes}
    for r in range(cfg.timing_rounds):  # rotate the order so drifting load hits every size alike
        order = list(cfg.sizes[r % len(cfg.sizes):]) + list(cfg.sizes[:r % len(cfg.sizes)])
        for size in order:
            per_round[size].append(_timed_ms(use(size), timing))
    table = [{**rows[s], "ms_per_image": float(np.median(per_round[s])), "ms_rounds": per_round[s]}
             for s in cfg.sizes]
    chosen = choose_size(table, cfg.max_ms)
    report = {"checkpoint": os.path.abspath(cfg.ckpt), "out": os.path.abspath(cfg.out),
              "data": os.path.abspath(cfg.data), "split": {"val_fraction": cfg.val_fraction, "seed": cfg.seed},
              "images": len(prefixes), "timing_images": len(timing), "threads": torch.get_num_threads(),
              "training_size": config.min_size, "max_ms": cfg.max_ms, "table": table, "chosen": chosen}
    if chosen is None:
        fastest = min(table, key=lambda row: row["ms_per_image"])
        raise ValueError(f"no size is within --max-ms {cfg.max_ms:g}: the fastest, {fastest['size']} px, took "
                         f"{fastest['ms_per_image']:.0f} ms per image; nothing written")
    tuned = dict(obj)
    tuned["config"] = replace(config, inference_size=chosen).to_dict()
    tuned["metrics"] = {**obj.get("metrics", {}), "inference_size_tuning": report}
    buf = io.BytesIO()
    torch.save(tuned, buf)
    atomic_write_bytes(cfg.out, buf.getvalue())
    return report


def _fmt(value: float | None) -> str:
    return "  n/a" if value is None else f"{value:.3f}"


def format_tuning(report: dict) -> str:
    lines = [f"tune-detector: {report['images']} held-out images (val fraction {report['split']['val_fraction']}, "
             f"seed {report['split']['seed']}), trained at {report['training_size']} px, "
             f"{report['threads']} thread(s)"]
    for row in report["table"]:
        mark = "  <- chosen" if row["size"] == report["chosen"] else ""
        lines.append(f"  {row['size']:5d} px: mask AP50 {_fmt(row['mask_AP50'])}  box AP50 {_fmt(row['box_AP50'])}  "
                     f"mask AP {_fmt(row['mask_AP'])}  {row['ms_per_image']:.0f} ms/image{mark}")
    lines.append(f"  wrote {report['out']} (inference size {report['chosen']} px)")
    return "\n".join(lines)
