"""Choose a detector checkpoint's inference input size and proposals by measurement (``lapose tune-detector``).

The detector trains at one short side (``lapose train-detector --image-size``) with zoom jitter, so
it has seen objects larger than the training size makes them; at inference a larger input can find
small objects better, at a CPU cost that grows with the pixel count.  This module scores each
candidate size on the held-out split ``lapose train-detector`` made (never the test split: the
choice would then be fitted to the figures it is judged by), times each on the same images, and
writes a copy of the checkpoint whose :attr:`DetectorConfig.inference_size` is the size with the
best mask AP50 (ties: the smaller size) among those within ``max_ms`` per image.  With
``proposals`` every size is also tried with each number of RPN proposals
(:attr:`DetectorConfig.test_proposals`: fewer run the box and mask heads on fewer regions), and the
best (size, proposals) pair within ``max_ms`` is written (ties: the smaller size, then the faster).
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
from .inference import Detector, load_detector_checkpoint, prepare_for_inference, rebuilt_with
from .model import MAX_INPUT_SIZE, MAX_TEST_PROPOSALS, MIN_INPUT_SIZE


@dataclass(frozen=True)
class InputSizeTuneConfig:
    """``sizes``: candidate short sides in pixels; ``data``/``val_fraction``/``seed``: the training data and
    the held-out split of the ``lapose train-detector`` run (the same fraction and seed);
    ``max_ms``: only sizes whose median time per image is at most this many milliseconds are chosen
    (None: no limit); ``timing_images``/``timing_rounds``: how many held-out images are timed, in how many
    interleaved rounds (the machine's load varies; each size's figure is the median over rounds);
    ``proposals``: candidate ``test_proposals`` tried with every size (None: the checkpoint's own)."""

    ckpt: str
    data: str
    out: str
    sizes: tuple[int, ...] = (256, 320, 384, 448)
    proposals: tuple[int, ...] | None = None
    val_fraction: float = 0.05
    seed: int = 0
    limit: int | None = None
    max_ms: float | None = None
    timing_images: int = 16
    timing_rounds: int = 3
    min_score: float = DEFAULT_MIN_SCORE
    device: str = DEFAULT_DEVICE
    overwrite: bool = False


def parse_sizes(text: str, option: str = "--sizes", unit: str = "pixel counts (e.g. 256,320,384)") -> tuple[int, ...]:
    """``"256,320,384"`` → (256, 320, 384); ``ValueError`` naming ``option`` and the expected form."""
    try:
        sizes = tuple(int(part) for part in text.replace(" ", "").split(","))
    except ValueError:
        raise ValueError(f"{option} must be comma-separated whole {unit}, got {text!r}") from None
    return sizes


def parse_proposals(text: str) -> tuple[int, ...]:
    """``"300,100"`` → (300, 100); ``ValueError`` naming ``--proposals`` and the expected form."""
    return parse_sizes(text, "--proposals", "numbers of proposals (e.g. 300,100)")


def _check(cfg: InputSizeTuneConfig) -> None:
    """Every refusal before any work: options, checkpoint paths, data (the checkpoint is loaded later)."""
    if not cfg.sizes:
        raise ValueError("--sizes must name at least one size")
    if len(set(cfg.sizes)) != len(cfg.sizes):
        raise ValueError(f"--sizes repeats a size: {','.join(map(str, cfg.sizes))}")
    bad = [s for s in cfg.sizes if not MIN_INPUT_SIZE <= s <= MAX_INPUT_SIZE]
    if bad:
        raise ValueError(f"--sizes must lie in [{MIN_INPUT_SIZE}, {MAX_INPUT_SIZE}] pixels, got {bad}")
    if cfg.proposals is not None:
        if not cfg.proposals or len(set(cfg.proposals)) != len(cfg.proposals):
            raise ValueError(f"--proposals must name distinct numbers, got {','.join(map(str, cfg.proposals))!r}")
        bad = [p for p in cfg.proposals if not 1 <= p <= MAX_TEST_PROPOSALS]
        if bad:
            raise ValueError(f"--proposals must lie in [1, {MAX_TEST_PROPOSALS}], got {bad}")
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


def choose(table: Sequence[dict], max_ms: float | None) -> dict | None:
    """The row with the best mask AP50 among those within ``max_ms`` (ties: the smaller size, then the
    faster); None if none is."""
    allowed = [row for row in table if max_ms is None or row["ms_per_image"] <= max_ms]
    if not allowed:
        return None
    return min(allowed, key=lambda row: (-(row["mask_AP50"] or 0.0), row["size"], row["ms_per_image"]))


def choose_size(table: Sequence[dict], max_ms: float | None) -> int | None:
    """The size of :func:`choose`'s row; None if no row is within ``max_ms``."""
    row = choose(table, max_ms)
    return None if row is None else row["size"]


def tune_input_size(cfg: InputSizeTuneConfig) -> dict:
    """Measure every size, write the tuned checkpoint to ``cfg.out`` (atomically); returns the report.

    Nothing is written when no size is within ``max_ms`` (``ValueError``) or any input is refused.
    """
    import torch

    _check(cfg)
    prefixes = select_prefixes(cfg.data, cfg.val_fraction, cfg.seed, cfg.limit)
    try:
        trained, config, obj = load_detector_checkpoint(cfg.ckpt, cfg.device)
    except ValueError as exc:
        raise ValueError(f"cannot use detector checkpoint {cfg.ckpt!r}: {exc}") from exc
    device = str(resolve_device(cfg.device))
    proposals = cfg.proposals or (config.test_proposals,)
    models = {}
    for p in proposals:  # one inference model (prepare_for_inference) per number of proposals, same weights
        models[p] = prepare_for_inference(rebuilt_with(trained, replace(config, test_proposals=p), device))

    def use(size: int, p: int) -> Detector:
        """The model with ``p`` proposals, its resize transform set to ``size``, as a Detector."""
        sized = replace(config, inference_size=size, test_proposals=p)
        short, long = sized.inference_sizes()
        models[p].transform.min_size, models[p].transform.max_size = (short,), long
        return Detector(models[p], sized, device)

    combos = [(size, p) for size in cfg.sizes for p in proposals]
    rows = {}
    for size, p in combos:
        metrics = evaluate_detector(use(size, p), prefixes, cfg.min_score)
        rows[size, p] = {"size": size, "proposals": p, "box_AP50": metrics["box"]["AP50"],
                         "mask_AP50": metrics["mask"]["AP50"], "box_AP": metrics["box"]["AP"],
                         "mask_AP": metrics["mask"]["AP"]}
    timing = [load_targets(prefix)[0] for prefix in prefixes[:cfg.timing_images]]
    for p in proposals:
        use(cfg.sizes[0], p).detect(timing[:1])  # warm-up outside the timing
    per_round: dict[tuple[int, int], list[float]] = {c: [] for c in combos}
    for r in range(cfg.timing_rounds):  # rotate the order so drifting load hits every combination alike
        for combo in combos[r % len(combos):] + combos[:r % len(combos)]:
            per_round[combo].append(_timed_ms(use(*combo), timing))
    table = [{**rows[c], "ms_per_image": float(np.median(per_round[c])), "ms_rounds": per_round[c]} for c in combos]
    best = choose(table, cfg.max_ms)
    report = {"checkpoint": os.path.abspath(cfg.ckpt), "out": os.path.abspath(cfg.out),
              "data": os.path.abspath(cfg.data), "split": {"val_fraction": cfg.val_fraction, "seed": cfg.seed},
              "images": len(prefixes), "timing_images": len(timing), "threads": torch.get_num_threads(),
              "training_size": config.min_size, "max_ms": cfg.max_ms, "table": table,
              "chosen": None if best is None else best["size"],
              "chosen_proposals": None if best is None else best["proposals"]}
    if best is None:
        fastest = min(table, key=lambda row: row["ms_per_image"])
        measured = "; ".join(f"{row['size']} px/{row['proposals']}: mask AP50 {_fmt(row['mask_AP50']).strip()}, "
                             f"{row['ms_per_image']:.0f} ms" for row in table)
        raise ValueError(f"no size is within --max-ms {cfg.max_ms:g}: the fastest, {fastest['size']} px with "
                         f"{fastest['proposals']} proposals, took {fastest['ms_per_image']:.0f} ms per image; "
                         f"nothing written (measured: {measured})")
    tuned = dict(obj)
    tuned["config"] = replace(config, inference_size=best["size"], test_proposals=best["proposals"]).to_dict()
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
        chosen = (row["size"], row["proposals"]) == (report["chosen"], report["chosen_proposals"])
        mark = "  <- chosen" if chosen else ""
        lines.append(f"  {row['size']:5d} px, {row['proposals']:3d} proposals: mask AP50 {_fmt(row['mask_AP50'])}  box AP50 {_fmt(row['box_AP50'])}  "
                     f"mask AP {_fmt(row['mask_AP'])}  {row['ms_per_image']:.0f} ms/image{mark}")
    lines.append(f"  wrote {report['out']} (inference size {report['chosen']} px, "
                 f"{report['chosen_proposals']} proposals)")
    return "\n".join(lines)
