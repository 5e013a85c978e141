"""``lapose train-detector``: train the Mask R-CNN on generated data and measure it on held-out images.

Training is plain SGD with momentum, linear warm-up and cosine decay.  A fixed fraction of
the images (chosen by seed) is held out; the report gives COCO box and mask AP on them
(:mod:`.evaluate`, pycocotools), plus precision/recall at the pipeline's default --min-score.  The checkpoint
(``OUT/detector.pt``, float16 weights) and ``OUT/eval.json`` are written atomically;
``OUT/train_log.jsonl`` gets one line per logged step.

After every finished epoch the full training state (weights, optimizer, step, the torch RNG, the
shuffling generator, the augmentation RNG and the log so far) goes to ``OUT/last.pt``;
``resume=True`` (``--resume``) continues from it.  A run bounded by ``epochs`` resumes with results
identical to an uninterrupted one; with ``max_minutes`` the wall time already spent is carried over,
so the budget and the learning-rate schedule (which follows elapsed time) span the interruption, but
the exact step at which it ends depends on the machine's speed.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lapose.device import DEFAULT_DEVICE, resolve_device
from lapose.formats.atomic import atomic_write, atomic_write_bytes, atomic_write_json
from lapose.training.trainer import read_training_state

from .augment import DetectorAugConfig
from .data import DetectionDataset, collate, find_prefixes, split_prefixes
from .evaluate import evaluate_detector, format_report
from .inference import Detector, load_detector_checkpoint, save_detector_checkpoint
from .model import DetectorConfig, build_maskrcnn

LOG = logging.getLogger("lapose.detector")


@dataclass(frozen=True)
class DetectorTrainConfig:
    """What ``lapose train-detector`` is asked to do (``data``: NOCS-layout root; ``out``: output folder)."""

    data: str
    out: str
    epochs: int = 10
    batch_size: int = 4
    lr: float = 0.01
    image_size: int = 320
    val_fraction: float = 0.15
    max_minutes: float | None = None
    seed: int = 0
    device: str = DEFAULT_DEVICE
    workers: int = 0
    model: DetectorConfig = field(default_factory=DetectorConfig)
    init: str | None = None  # start from this detector checkpoint (its architecture wins over ``model``)
    #: 'domain': domain-randomised augmentation (:mod:`.augment`); 'none': horizontal flips only.
    augment: str = "domain"
    #: Continue the run in ``out`` from its ``last.pt`` (written after every finished epoch).
    resume: bool = False


@dataclass
class TrainReport:
    checkpoint: str
    train_images: int
    val_images: int
    steps: int
    seconds: float
    metrics: dict

    def text(self) -> str:
        lines = [f"detector: {self.steps} steps on {self.train_images} images in {self.seconds / 60:.1f} min -> "
                 f"{self.checkpoint}"]
        if self.metrics:
            lines.append(f"  held-out ({self.val_images} images): " + format_report(self.metrics))
        return "\n".join(lines)


def _seed_worker(_worker_id: int) -> None:
    """Each DataLoader worker (and epoch) draws its own flips and augmentations (torch seeds it afresh)."""
    import torch

    info = torch.utils.data.get_worker_info()
    info.dataset.rng = np.random.default_rng(torch.initial_seed() % 2 ** 32)


#: Keys every ``last.pt`` of a detector run holds (see :func:`_training_state`).
_STATE_KEYS = {"kind", "model", "optimizer", "epoch_done", "step", "seconds", "torch_rng", "shuffle_rng",
               "augment_rng", "log_lines"}


def _check_config(cfg: DetectorTrainConfig) -> dict | None:
    """Refuse bad options before any work; the checked ``last.pt`` state with ``resume``, else None."""
    if cfg.epochs < 1 or cfg.batch_size < 1 or not 0.0 <= cfg.val_fraction < 1.0:
        raise ValueError("--epochs and --batch-size must be >= 1 and --val-fraction in [0, 1)")
    if cfg.augment not in ("domain", "none"):
        raise ValueError(f"--augment must be 'domain' or 'none', got {cfg.augment!r}")
    last = Path(cfg.out) / "last.pt"
    if cfg.resume:
        return read_training_state(last, "detector", _STATE_KEYS)   # a missing or foreign run is refused here
    if last.exists():
        raise FileExistsError(f"{cfg.out} already holds a detector run (last.pt); use --resume to continue it "
                              "or choose another --out")
    return None


def _build_model(cfg: DetectorTrainConfig, device: str):
    """(model, its DetectorConfig): a fresh Mask R-CNN, or the ``init`` checkpoint's (its architecture wins)."""
    model_cfg = DetectorConfig(**{**asdict(cfg.model), "min_size": cfg.image_size, "inference_size": None,
                                  "max_size": max(cfg.model.max_size, 2 * cfg.image_size)})
    if cfg.init is None:
        return build_maskrcnn(model_cfg).to(device), model_cfg
    model, init_cfg, _ = load_detector_checkpoint(cfg.init, device)
    default_proposals = DetectorConfig.test_proposals
    if init_cfg.inference_size is not None or init_cfg.test_proposals != default_proposals:
        LOG.warning("the --init checkpoint's tuned inference size (%s px, %d proposals) is dropped: run `lapose "
                    "tune-detector` on the new checkpoint", init_cfg.inference_size, init_cfg.test_proposals)
    out_cfg = DetectorConfig(**{**asdict(init_cfg), "min_size": cfg.image_size, "inference_size": None,
                                "test_proposals": default_proposals})
    model.transform.min_size, model.transform.max_size = (cfg.image_size,), out_cfg.max_size
    return model, out_cfg


def _training_state(model, opt, shuffle, dataset, epoch_done: int, step: int, seconds: float,
                    log_lines: list[str]) -> dict:
    """Everything :func:`train_detector` needs to continue after ``epoch_done`` epochs (``seconds``: wall time so far)."""
    import torch

    return {"kind": "detector", "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(), "epoch_done": epoch_done, "step": step, "seconds": seconds,
            "torch_rng": torch.get_rng_state(), "shuffle_rng": shuffle.get_state(),
            "augment_rng": json.dumps(dataset.rng.bit_generator.state), "log_lines": list(log_lines)}


def _restore(state: dict, model, opt, shuffle, dataset) -> None:
    import torch

    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    shuffle.set_state(state["shuffle_rng"])
    dataset.rng.bit_generator.state = json.loads(state["augment_rng"])


class _Schedule:
    """Learning rate of each step: linear warm-up, then cosine decay over the run — measured in steps
    or, with ``max_minutes``, in wall time, whichever is further along (so a time-capped run still
    ends cool).  ``start``: ``time.perf_counter()`` at the run's start (moved back by the time a
    resumed run had already spent)."""

    def __init__(self, cfg: DetectorTrainConfig, total_steps: int, start: float) -> None:
        self.cfg, self.total, self.start = cfg, total_steps, start
        self.warmup = min(100, total_steps // 10 + 1)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def out_of_time(self) -> bool:
        return self.cfg.max_minutes is not None and self.elapsed() > 60 * self.cfg.max_minutes

    def lr(self, step: int) -> float:
        if step < self.warmup:
            return self.cfg.lr * (step + 1) / self.warmup
        frac = (step - self.warmup) / max(1, self.total - self.warmup)
        if self.cfg.max_minutes is not None:
            frac = max(frac, self.elapsed() / (60.0 * self.cfg.max_minutes))
        return self.cfg.lr * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))


def _train_step(model, opt, params, images, targets, lr: float, step: int) -> dict:
    """One SGD step on a batch; returns the loss terms (floats) and their sum as 'loss'."""
    import torch

    for group in opt.param_groups:
        group["lr"] = lr
    losses = model(images, targets)
    loss = sum(losses.values())
    if not torch.isfinite(loss):
        raise RuntimeError(f"detector training diverged at step {step} (loss {float(loss)}); lower --lr")
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 10.0)
    opt.step()
    return {"loss": float(loss.detach()), **{k: round(float(v.detach()), 4) for k, v in losses.items()}}


def _write_outputs(cfg: DetectorTrainConfig, model, model_cfg: DetectorConfig, device: str, train: list[str],
                   val: list[str], step: int, seconds: float, log_lines: list[str]) -> TrainReport:
    """Evaluate on the held-out images; write ``detector.pt``, ``eval.json`` and ``train_log.jsonl``."""
    out = Path(cfg.out)
    model.eval()
    ckpt = out / "detector.pt"
    metrics = evaluate_detector(Detector(model, model_cfg, device), val) if val else {}
    extra = {"train_images": len(train), "val_images": len(val), "steps": step, "seconds": seconds,
             "data": str(Path(cfg.data).resolve()), "seed": cfg.seed, "init": cfg.init, "lr": cfg.lr,
             "epochs": cfg.epochs, "batch_size": cfg.batch_size, "image_size": cfg.image_size, "augment": cfg.augment}
    save_detector_checkpoint(ckpt, model, model_cfg, metrics, extra)
    atomic_write_json(out / "eval.json", {"metrics": metrics, **extra}, indent=1, sort_keys=True)
    atomic_write_bytes(out / "train_log.jsonl", ("\n".join(log_lines) + "\n").encode())
    return TrainReport(str(ckpt), len(train), len(val), step, seconds, metrics)


def train_detector(cfg: DetectorTrainConfig) -> TrainReport:
    """Train, evaluate on the held-out images, write ``detector.pt``, ``eval.json`` and ``train_log.jsonl``
    (and ``last.pt`` after every finished epoch; see the module docstring)."""
    import torch
    from torch.utils.data import DataLoader

    state = _check_config(cfg)
    device = str(resolve_device(cfg.device))
    train, val = split_prefixes(find_prefixes(cfg.data), cfg.val_fraction, cfg.seed)
    last = Path(cfg.out) / "last.pt"
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model, model_cfg = _build_model(cfg, device)
    dataset = DetectionDataset(train, train=True, seed=cfg.seed,
                               augment=DetectorAugConfig() if cfg.augment == "domain" else None)
    shuffle = torch.Generator().manual_seed(cfg.seed)
    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, collate_fn=collate,
                        num_workers=cfg.workers, worker_init_fn=_seed_worker, generator=shuffle)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=1e-4)
    step, start_epoch, log_lines, spent = 0, 0, [], 0.0
    if state is not None:
        _restore(state, model, opt, shuffle, dataset)
        step, start_epoch, spent = int(state["step"]), int(state["epoch_done"]), float(state["seconds"])
        log_lines = list(state["log_lines"])
        LOG.info("resuming %s after epoch %d (step %d)", cfg.out, start_epoch, step)
    schedule = _Schedule(cfg, cfg.epochs * max(1, len(loader)), time.perf_counter() - spent)
    stop = schedule.out_of_time()
    for epoch in range(start_epoch, cfg.epochs):
        if stop:
            break
        model.train()
        for images, targets in loader:
            images = [im.to(device) for im in images]
            targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
            terms = _train_step(model, opt, params, images, targets, schedule.lr(step), step)
            step += 1
            if step % 20 == 0 or step == 1:
                log_lines.append(json.dumps({"step": step, "epoch": epoch, "loss": terms.pop("loss"),
                                             "lr": opt.param_groups[0]["lr"], **terms,
                                             "minutes": schedule.elapsed() / 60}))
                LOG.info("step %d epoch %d loss %.3f", step, epoch, json.loads(log_lines[-1])["loss"])
            stop = schedule.out_of_time()
            if stop:
                break
        if not stop:  # a finished epoch: the state to resume from
            snapshot = _training_state(model, opt, shuffle, dataset, epoch + 1, step, schedule.elapsed(), log_lines)
            atomic_write(last, lambda handle: torch.save(snapshot, handle))
    return _write_outputs(cfg, model, model_cfg, device, train, val, step, schedule.elapsed(), log_lines)
