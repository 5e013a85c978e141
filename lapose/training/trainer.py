"""Training of the LaPose pose network and of the scale net (``lapose train`` / ``lapose train-scale``).

Optimisation follows the official code (docs/training.md):

* Ranger-style: timm ``RAdam`` (β = (0.95, 0.999), ε = 1e−5, no weight decay) inside timm
  ``Lookahead`` (k = 6, α = 0.5), with gradient centralisation of every gradient of a tensor with
  more than one dimension (mean over all dimensions but the first removed) before the step;
* lr 1e−3, linear warm-up over the first 100 steps from 0.001·lr, flat, then cosine to 0 from
  72 % of the steps (stepped every iteration);
* gradient-norm clipping at 5.

A run folder holds ``train_config.json``, ``log.csv`` (one row per step, every loss term),
``last.pt`` (the full training state after each finished epoch: ``--resume`` continues from it
after a kill) and, at the end, ``model.pt`` (a :mod:`lapose.model.checkpoint` pose checkpoint
that ``lapose eval`` and ``lapose run`` load) or ``scale.pt`` for the scale net; with ``ema_decay``
they hold the weight average, not the last weights.
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from timm.optim import Lookahead, RAdam
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torch.utils.data import DataLoader
from tqdm import tqdm

from lapose.categories import CATEGORIES
from lapose.data.dataset import (EpochTaggedSampler, MixedSampler, NocsInstanceDataset, SampleConfig, SourceSpec,
                                 collate)
from lapose.device import resolve_device
from lapose.formats.atomic import atomic_write, atomic_write_json
from lapose.losses import LossWeights, PoseTargets, lapose_loss
from lapose.model.calibration import DepthCalibration
from lapose.model.checkpoint import (checkpoint_config, load_into, load_scale_checkpoint, read_checkpoint_extra,
                                     read_depth_calibration, save_checkpoint, save_scale_checkpoint)
from lapose.model.config import SIZE_HEAD_FEATURES, ScaleNetConfig, ablation_config, preset
from lapose.model.network import build_model
from lapose.model.precision import forward_context, outputs_to_fp32, resolve_precision
from lapose.model.scale_net import ScaleNet

logger = logging.getLogger("lapose.training")

LOSS_TERMS = ("total", "rotation", "translation", "size", "point_matching", "coord_conv", "coord_dino")


# ------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OptimConfig:
    """Ranger-style optimiser and the flat-then-cosine schedule (official values as defaults)."""
    lr: float = 1e-3
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-5
    lookahead_k: int = 6
    lookahead_alpha: float = 0.5
    gradient_centralisation: bool = True
    warmup_steps: int = 100
    warmup_factor: float = 0.001
    anneal_start: float = 0.72
    grad_clip: float = 5.0


@dataclass(frozen=True)
class TrainConfig:
    """One training run.  ``sources`` are mixed at their ``weight``s; an epoch has
    ``samples_per_epoch`` instances (default: the number of instances of all sources)."""

    out: str
    sources: tuple[SourceSpec, ...]
    preset: str = "small"
    ablation: str | None = None
    epochs: int = 10
    batch_size: int = 16
    samples_per_epoch: int | None = None
    #: Relative sampling weight per category, e.g. ``(("camera", 2.0), ("mug", 2.0))``; categories
    #: not named keep 1.  Empty: every instance equally likely (the sources' mix still applies).
    category_weights: tuple[tuple[str, float], ...] = ()
    workers: int = 2
    seed: int = 0
    device: str = "auto"
    init: str | None = None
    #: With ``init``: load only the tensors whose name and shape match (an architecture change,
    #: e.g. a new size head); the rest keep their fresh initialisation and are logged.
    init_partial: bool = False
    #: With ``init``: write ``init``'s depth calibration (:mod:`lapose.model.calibration`) into this
    #: run's checkpoints.  Off by default: the factors are per confidence bin and any training moves
    #: the confidences (even a 15-minute fine-tune: docs/closed_loop.md), so they are dropped (with a
    #: warning) and fitted again afterwards.
    keep_depth_calibration: bool = False
    #: Override of the preset's (or the init checkpoint's) ``size_head_features``.
    size_head: str | None = None
    #: Every this many epochs, also write a loadable checkpoint ``OUT/snapshots/step_NNNNNNN.pt``
    #: (learning curves); None writes none.
    snapshot_every: int | None = None
    #: Train only these top-level modules of the network (e.g. ``("size_head",)``); the others
    #: are frozen.  Empty: train everything.
    train_only: tuple[str, ...] = ()
    #: With ``init``: weight λ of an L2-SP penalty λ·Σ(θ − θ_init)² over the trained parameters
    #: (Li et al., ICML 2018), added to the total loss: it keeps a fine-tune near the model it starts
    #: from, a common guard against forgetting (in the closed loop it did not help: docs/closed_loop.md).
    #: 0: off.
    anchor_weight: float = 0.0
    #: Decay β of an exponential moving average of the weights, θ̄ ← β·θ̄ + (1 − β)·θ after every step
    #: (Polyak averaging, :mod:`torch.optim.swa_utils`; BatchNorm statistics are averaged too).  The
    #: average, not the last weights, is written as ``model.pt`` and as the snapshots.  β in (0, 1): the
    #: average spans roughly the last 1 / (1 − β) steps (0.995: 200).  None: off.
    ema_decay: float | None = None
    resume: bool = False
    dino_weights: str | None = None
    conv_weights: str | None = None
    augment: bool = True
    #: Forward-pass precision: ``fp32``, ``bf16`` autocast (losses and pose decoding stay fp32;
    #: :mod:`lapose.model.precision`) or ``auto`` (bf16 where the device runs it natively).
    precision: str = "fp32"
    #: Keep the DataLoader worker processes alive across epochs (no re-spawn per epoch).
    persistent_workers: bool = True
    #: Dynamic zoom-in of the crop (off: the deterministic test crop, e.g. to overfit a few samples).
    dzi: bool = True
    #: Re-read every source's list file at the start of each epoch (train while a generator adds images).
    refresh_sources: bool = False
    max_steps: int | None = None
    #: Wall-clock budget in seconds of this process's training loop, a hard cap: the step count is
    #: re-fitted to it after every epoch (lengthened only while the schedule is still flat, shortened
    #: whenever the run falls behind, e.g. on a machine that slows down during the anneal), so the
    #: cosine anneal ends inside it; a run still short of its steps stops after the step that spends it.
    time_budget_s: float | None = None
    progress: bool = True
    optim: OptimConfig = field(default_factory=OptimConfig)
    #: Weights of the loss terms.  None: with ``init``, the weights ``init`` was trained with (its
    #: recorded ``train_config``; a fine-tune continues the objective the model learnt), else the
    #: paper's (λ_3D = 0.1 on each NOCS term).  Resolved by :func:`with_loss_weights`.
    loss: LossWeights | None = None

    def __post_init__(self) -> None:
        if self.loss is not None and not (math.isfinite(self.loss.coord) and self.loss.coord >= 0):
            raise ValueError(f"loss.coord (--coord-weight) must be a finite number >= 0, got {self.loss.coord!r}")
        if self.init_partial and not self.init:
            raise ValueError("init_partial (--init-partial) needs init (--init): a checkpoint to load from")
        if self.keep_depth_calibration and not self.init:
            raise ValueError("keep_depth_calibration (--keep-depth-calibration) needs init (--init): a calibrated "
                             "checkpoint to take the calibration from")
        if not (isinstance(self.anchor_weight, (int, float)) and math.isfinite(self.anchor_weight)
                and self.anchor_weight >= 0):
            raise ValueError(f"anchor_weight (--anchor-weight) must be a finite number >= 0, got {self.anchor_weight!r}")
        if self.anchor_weight > 0 and not self.init:
            raise ValueError("anchor_weight (--anchor-weight) needs init (--init): the weights to stay near")
        if self.ema_decay is not None and not (isinstance(self.ema_decay, (int, float))
                                               and math.isfinite(self.ema_decay) and 0 < self.ema_decay < 1):
            raise ValueError(f"ema_decay (--ema-decay) must be a number between 0 and 1 (exclusive, e.g. 0.995), "
                             f"got {self.ema_decay!r}")
        if self.time_budget_s is not None and not (isinstance(self.time_budget_s, (int, float))
                                                   and math.isfinite(self.time_budget_s) and self.time_budget_s > 0):
            given = (f"{self.time_budget_s / 60:g} min" if isinstance(self.time_budget_s, (int, float))
                     else repr(self.time_budget_s))
            raise ValueError(f"time_budget_s (--time-budget-min) must be a finite time > 0 (e.g. 15 minutes), got "
                             f"{given}")
        if self.snapshot_every is not None and self.snapshot_every < 1:
            raise ValueError(f"snapshot_every (--snapshot-every) must be >= 1 epoch, got {self.snapshot_every}")
        seen = set()
        for name, weight in self.category_weights:
            if name not in CATEGORIES:
                raise ValueError(f"category_weights (--category-weights): unknown category {name!r}; expected "
                                 f"one of {', '.join(CATEGORIES)}")
            if name in seen:
                raise ValueError(f"category_weights (--category-weights): {name!r} is given twice")
            seen.add(name)
            if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
                raise ValueError(f"category_weights (--category-weights): the weight of {name!r} must be a finite "
                                 f"number > 0, got {weight!r}")
        if self.size_head is not None and self.size_head not in SIZE_HEAD_FEATURES:
            raise ValueError(f"size_head (--size-head) must be one of {', '.join(SIZE_HEAD_FEATURES)}, got "
                             f"{self.size_head!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------------
# Optimiser and schedule
# ------------------------------------------------------------------------------------------
def build_optimizer(params, config: OptimConfig) -> torch.optim.Optimizer:
    """timm RAdam wrapped in timm Lookahead (the Ranger 2020 recipe without its own weight decay)."""
    base = RAdam(params, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=0.0)
    return Lookahead(base, alpha=config.lookahead_alpha, k=config.lookahead_k)


@torch.no_grad()
def centralise_gradients(params) -> None:
    """Gradient centralisation: subtract, for every tensor with ndim > 1, its gradient's mean over
    all dimensions but the first (conv and linear weights)."""
    for p in params:
        if p.grad is not None and p.grad.ndim > 1:
            p.grad.sub_(p.grad.mean(dim=tuple(range(1, p.grad.ndim)), keepdim=True))


def lr_factor(step: int, total_steps: int, config: OptimConfig) -> float:
    """Learning-rate multiplier at (0-based) ``step``: linear warm-up, flat, cosine from ``anneal_start``."""
    total = max(int(total_steps), 1)
    if step < config.warmup_steps:
        alpha = step / max(config.warmup_steps, 1)
        warm = config.warmup_factor * (1 - alpha) + alpha
    else:
        warm = 1.0
    start = config.anneal_start * total
    if step < start:
        return warm
    progress = min((step - start) / max(total - start, 1e-9), 1.0)
    return warm * 0.5 * (1 + math.cos(math.pi * progress))


# ------------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------------
def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` through :func:`lapose.formats.atomic.atomic_write` (temp sibling, then ``os.replace``)."""
    atomic_write(path, lambda handle: torch.save(obj, handle))


def read_training_state(path: Path, kind: str, keys: set[str]) -> dict:
    """The ``last.pt`` training state of a ``kind`` run ('pose', 'scale', 'detector', ...), for ``--resume``.

    Loaded with weights only (a crafted file cannot run code) and checked to be a dict holding
    ``keys`` and ``kind``; a missing, unreadable or foreign file raises ``FileNotFoundError`` /
    ``ValueError`` with a message that names it.
    """
    if not path.exists():
        raise FileNotFoundError(f"--resume: {path} does not exist (no finished epoch to resume from)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle/zip errors of a foreign or damaged file
        raise ValueError(f"--resume: {path} is not a readable training checkpoint "
                         f"({type(exc).__name__}: {str(exc)[:200]})") from exc
    if not isinstance(state, dict) or not keys <= set(state):
        missing = sorted(keys - set(state)) if isinstance(state, dict) else sorted(keys)
        raise ValueError(f"--resume: {path} is not a lapose training checkpoint (missing {', '.join(missing)})")
    if state.get("kind") != kind:
        raise ValueError(f"--resume: {path} is a {state.get('kind')!r} run, not {kind!r}")
    return state


class CsvLog:
    """``log.csv`` with a fixed header; on resume, rows after the resumed step are dropped."""
    def __init__(self, path: Path, fields: list[str], keep_until_step: int | None) -> None:
        self.path, self.fields = path, fields
        rows = []
        if keep_until_step is not None and path.exists():
            with open(path, newline="") as handle:
                rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= keep_until_step]
        with open(path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        self._handle = open(path, "a", newline="")
        self._writer = csv.DictWriter(self._handle, fieldnames=fields, extrasaction="ignore")

    def write(self, row: dict) -> None:
        self._writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def read_log(path: str | os.PathLike) -> list[dict]:
    """Rows of a ``log.csv`` as dicts of floats (empty fields → NaN)."""
    with open(path, newline="") as handle:
        return [{k: (float(v) if v not in ("", None) else float("nan")) for k, v in row.items()}
                for row in csv.DictReader(handle)]


# ------------------------------------------------------------------------------------------
# Batches → losses
# ------------------------------------------------------------------------------------------
def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def batch_outputs(model, batch: dict, precision: str = "fp32") -> dict[str, torch.Tensor]:
    """The network's outputs for a collated batch (:func:`lapose.data.dataset.collate`), cast to fp32.

    ``precision`` applies to the forward only (:mod:`lapose.model.precision`); gradients flow
    unless the caller disables them."""
    with forward_context(batch["coord2d"].device, precision):
        out = model(rgb_conv=batch.get("rgb_conv"), rgb_dino=batch.get("rgb_dino"), coord2d=batch["coord2d"],
                    mask=batch["mask"], cat_index=batch["cat_index"])
    return outputs_to_fp32(out)


def pose_losses(model, batch: dict, precision: str = "fp32",
                weights: LossWeights = LossWeights()) -> dict[str, torch.Tensor]:
    """All LaPose loss terms of a collated batch (:func:`lapose.data.dataset.collate`).

    ``precision`` applies to the network forward only; the outputs are cast to fp32 before the
    losses (:mod:`lapose.model.precision`).  ``weights`` are the terms' weights in ``"total"``."""

    cfg = model.config
    out = batch_outputs(model, batch, precision)
    targets = PoseTargets(nocs=batch["nocs"], mask=batch["mask_gt"], R=batch["R"], t=batch["t"], size=batch["size"],
                          symmetric=batch["symmetric"], crop_center=batch["crop_center"],
                          crop_size=batch["crop_size"], box_wh=batch["box_wh"], K=batch["K"],
                          points=batch["points"])
    return lapose_loss(out, targets, cfg, weights)


@torch.no_grad()
def evaluate_loss(model, batch: dict) -> dict[str, float]:
    """Loss terms of ``batch`` in eval mode (no dropout, running BatchNorm statistics)."""
    was = model.training
    model.eval()
    try:
        terms = pose_losses(model, batch)
    finally:
        model.train(was)
    return {k: float(v) for k, v in terms.items() if k in LOSS_TERMS}


def scale_losses(net, batch: dict, precision: str = "fp32") -> dict[str, torch.Tensor]:
    """L1 between the predicted diagonal and d·‖size/d‖ (metres); the L1 is taken in fp32."""
    with forward_context(batch["cat_index"].device, precision):
        pred = net(batch["scale_crop"], batch["scale_full"], batch["cat_index"], batch["box_wh"])
    pred = pred.float()
    target = batch["d"] * batch["size_norm"].norm(dim=1)
    err = (pred - target).abs()
    return {"total": err.mean(), "abs_err_m": err.detach().mean(),
            "rel_err": (err / target).detach().mean()}


# ------------------------------------------------------------------------------------------
# The loop
# ------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What a finished (or stopped) run reports."""
    out: str
    steps: int
    epochs_done: int
    seconds: float
    samples_per_second: float
    final: str | None
    first_losses: dict = field(default_factory=dict)
    last_losses: dict = field(default_factory=dict)
    #: With ``init``: the loss terms of the loaded model on the first batch (eval mode, before any step).
    init_losses: dict = field(default_factory=dict)


class _Run:
    """The shared epoch/step loop of both trainers."""
    def __init__(self, config: TrainConfig, net: torch.nn.Module, sample: SampleConfig,
                 loss_fn: Callable[[torch.nn.Module, dict, str], dict], terms: tuple[str, ...], kind: str) -> None:
        self.config, self.net, self.loss_fn, self.kind = config, net, loss_fn, kind
        self.terms = (*terms, "anchor") if config.anchor_weight > 0 else tuple(terms)
        if config.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 (BatchNorm in the size head), got {config.batch_size}")
        if config.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {config.epochs}")

        #: The precision the steps run at (``auto`` resolved for this run's device).
        self.precision = resolve_precision(config.precision, resolve_device(config.device))
        logger.info("training precision: %s", self.precision)
        self.out = Path(config.out)
        self.device = resolve_device(config.device)
        self.sample_config = sample
        self.dataset = NocsInstanceDataset(config.sources, sample, seed=config.seed)
        spe = config.samples_per_epoch or len(self.dataset)
        self.sampler = self._sampler(spe)
        self.instances_seen_by_epoch: list[int] = []
        self.steps_per_epoch = max(spe // config.batch_size, 1)
        self.total_steps = self.steps_per_epoch * config.epochs
        if config.max_steps is not None:
            self.total_steps = min(self.total_steps, int(config.max_steps))
        #: Writes a loadable model checkpoint to a path (set by the trainer; None: no snapshots).
        self.save_snapshot: Callable[[Path], None] | None = None
        self.params = [p for p in net.parameters() if p.requires_grad]
        #: L2-SP anchor: the trained parameters as loaded from ``init``.  Taken here, before a
        #: ``--resume`` restores later weights in :meth:`run`, so a resumed run keeps the same anchor.
        self.anchor = [p.detach().clone() for p in self.params] if config.anchor_weight > 0 else None
        self.optimizer = build_optimizer(self.params, config.optim)
        #: The weight average (``ema_decay``), or None.  Its first update copies the weights after step 1.
        self.ema = (AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
                    if config.ema_decay is not None else None)
        self._loader = None

    def averaged(self) -> torch.nn.Module:
        """The network to write: the weight average with ``ema_decay``, else the trained network itself."""
        return self.ema.module if self.ema is not None else self.net

    def _sampler(self, samples_per_epoch: int) -> MixedSampler:
        """The epoch sampler of the current dataset: the sources' mix, and the category weights if any."""
        instance_weights = None
        if self.config.category_weights:
            per_class = np.ones(len(CATEGORIES) + 1)
            for name, weight in self.config.category_weights:
                per_class[CATEGORIES.index(name) + 1] = weight
            instance_weights = per_class[self.dataset.class_ids()]
        return MixedSampler(self.dataset.source_lengths, [s.weight for s in self.config.sources], samples_per_epoch,
                            seed=self.config.seed, instance_weights=instance_weights)

    def loader(self, epoch: int):
        """The DataLoader of ``epoch``.  One loader serves every epoch (its workers stay alive; the
        epoch travels with each index) unless the sources are re-read every epoch."""

        if self.config.refresh_sources and epoch > 0:
            self.dataset = NocsInstanceDataset(self.config.sources, self.sample_config, seed=self.config.seed)
            self.sampler = self._sampler(self.sampler.samples_per_epoch)
            self._loader = None
        self.instances_seen_by_epoch.append(len(self.dataset))
        self.dataset.set_epoch(epoch)
        self.sampler.set_epoch(epoch)
        if self._loader is None:
            persistent = self.config.persistent_workers and self.config.workers > 0
            # The loader draws its workers' base seed from its own generator, not from torch's
            # global RNG: kept or re-spawned workers, and a resumed run, then leave the global
            # stream (dropout, drop-path) exactly where an uninterrupted run leaves it.
            seeds = torch.Generator().manual_seed(self.config.seed)
            self._loader = DataLoader(self.dataset, batch_size=self.config.batch_size, generator=seeds,
                                      sampler=EpochTaggedSampler(self.sampler), num_workers=self.config.workers,
                                      collate_fn=collate, drop_last=True, persistent_workers=persistent,
                                      prefetch_factor=4 if self.config.workers > 0 else None,
                                      pin_memory=self.device.type == "cuda")
        return self._loader

    def state(self, epoch_done: int, step: int) -> dict:
        state = {"kind": self.kind, "epoch_done": epoch_done, "step": step,
                 "model": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
                 "optimizer": self.optimizer.state_dict(), "train_config": json.dumps(self.config.to_dict()),
                 "torch_rng": torch.get_rng_state()}
        if self.ema is not None:
            state["ema"] = {k: v.detach().cpu() for k, v in self.ema.state_dict().items()}
        return state

    def _resume_or_start(self, last: Path) -> tuple[int, int]:
        """(first epoch, first step): restored from ``last`` with ``--resume``, else (0, 0) from the seed.

        Refuses a missing, unreadable or foreign ``last.pt`` on resume, and an existing one without.
        """
        cfg = self.config
        if not cfg.resume:
            torch.manual_seed(cfg.seed)
            if last.exists():
                raise FileExistsError(f"{self.out} already holds a run (last.pt); use --resume to continue it or "
                                      "choose another --out")
            return 0, 0
        state = read_training_state(last, self.kind, {"model", "optimizer", "torch_rng", "epoch_done", "step"})
        recorded = json.loads(state.get("train_config") or "{}").get("ema_decay")
        if recorded != cfg.ema_decay or (self.ema is not None and "ema" not in state):
            def said(decay):
                return "without --ema-decay" if decay is None else f"with --ema-decay {decay}"
            raise ValueError(f"--resume: {last} was written {said(recorded)}; this run asks {said(cfg.ema_decay)}: "
                             "resume it with the setting it started with, or choose another --out")
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        torch.set_rng_state(state["torch_rng"])
        logger.info("resuming %s after epoch %d (step %d)", self.out, int(state["epoch_done"]), int(state["step"]))
        return int(state["epoch_done"]), int(state["step"])

    def run(self, save_final: Callable[[], str]) -> TrainResult:
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        last = self.out / "last.pt"
        start_epoch, step = self._resume_or_start(last)
        atomic_write_json(self.out / "train_config.json", cfg.to_dict())
        fields = ["step", "epoch", "lr", *self.terms, "samples_per_s"]
        log = CsvLog(self.out / "log.csv", fields, keep_until_step=step if cfg.resume else None)
        self.net.to(self.device).train()
        if self.ema is not None:
            self.ema.to(self.device)
        first, latest, init_losses = {}, {}, {}
        t0, seen = time.perf_counter(), 0
        epoch, start_step = start_epoch, step
        out_of_time = False
        try:
            for epoch in range(start_epoch, cfg.epochs):
                if step >= self.total_steps or out_of_time:
                    break
                bar = self._bar(epoch)
                tick = time.perf_counter()
                for batch in self.loader(epoch):
                    if step >= self.total_steps:
                        break
                    batch = to_device(batch, self.device)
                    if step == start_step == 0 and cfg.init:
                        # The loaded model's loss on the very first batch, before any update.
                        init_losses = self._eval_losses(batch)
                    factor = lr_factor(step, self.total_steps, cfg.optim)
                    for group in self.optimizer.param_groups:
                        group["lr"] = cfg.optim.lr * factor
                    terms = self.loss_fn(self.net, batch, self.precision)
                    if self.anchor is not None:
                        terms = self._with_anchor(terms)
                    loss = terms["total"]
                    if not torch.isfinite(loss):
                        raise FloatingPointError(f"non-finite loss at step {step}: {float(loss)}")
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(self.params, cfg.optim.grad_clip)
                    if cfg.optim.gradient_centralisation:
                        centralise_gradients(self.params)
                    self.optimizer.step()
                    if self.ema is not None:
                        self.ema.update_parameters(self.net)
                    now = time.perf_counter()
                    n = int(batch["cat_index"].shape[0])
                    seen += n
                    values = {k: float(v.detach()) for k, v in terms.items() if k in self.terms}
                    if not first:
                        first = dict(values)
                    latest = values
                    log.write({"step": step, "epoch": epoch, "lr": cfg.optim.lr * factor, **values,
                               "samples_per_s": n / max(now - tick, 1e-9)})
                    tick = now
                    step += 1
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix({k: f"{v:.3f}" for k, v in values.items()}, refresh=False)
                    if cfg.time_budget_s is not None and now - t0 >= cfg.time_budget_s and step < self.total_steps:
                        out_of_time = True
                        logger.info("time budget: %.0f s spent at step %d of %d (learning-rate factor %.3g); "
                                    "stopping", now - t0, step, self.total_steps,
                                    lr_factor(step, self.total_steps, cfg.optim))
                        self.total_steps = step      # what the checkpoints record as the run's steps
                        break
                if bar is not None:
                    bar.close()
                atomic_torch_save(self.state(epoch + 1, step), last)
                if self.save_snapshot is not None and cfg.snapshot_every and (epoch + 1) % cfg.snapshot_every == 0:
                    self.save_snapshot(self.out / "snapshots" / f"step_{step:07d}.pt")
                if not out_of_time:
                    self._fit_budget(step, time.perf_counter() - t0, start_step)
        finally:
            log.close()
        seconds = time.perf_counter() - t0
        final = save_final()
        return TrainResult(str(self.out), step, epoch + 1, seconds, seen / max(seconds, 1e-9), final, first, latest,
                           init_losses)

    def _with_anchor(self, terms: dict) -> dict:
        """``terms`` with the L2-SP penalty λ·Σ(θ − θ_init)² as ``anchor`` and added to ``total``."""
        drift = sum(((p - p0) ** 2).sum() for p, p0 in zip(self.params, self.anchor))
        anchor = self.config.anchor_weight * drift
        return {**terms, "anchor": anchor, "total": terms["total"] + anchor}

    @torch.no_grad()
    def _eval_losses(self, batch: dict) -> dict:
        self.net.eval()
        try:
            return {k: float(v) for k, v in self.loss_fn(self.net, batch, self.precision).items()
                    if k in self.terms}
        finally:
            self.net.train()

    def _fit_budget(self, step: int, elapsed: float, start_step: int) -> None:
        """Re-fit ``total_steps`` to the time budget at this run's mean pace so far: up or down while the
        learning rate is still flat, only down once it anneals (the anneal is then compressed to end inside
        the budget instead of being cut by the hard stop; a run on time keeps its schedule)."""
        budget = self.config.time_budget_s
        if budget is None or step <= start_step:
            return
        per_step = elapsed / (step - start_step)
        fitted = step + int(max(budget - elapsed, 0.0) / per_step)
        if step >= self.config.optim.anneal_start * self.total_steps and fitted >= self.total_steps:
            return
        cap = self.steps_per_epoch * self.config.epochs
        if self.config.max_steps is not None:
            cap = min(cap, int(self.config.max_steps))
        new_total = max(min(fitted, cap), step + 1)
        if new_total != self.total_steps:
            logger.info("time budget: %.0f s used, %.1f s/step -> %d total steps", elapsed, per_step, new_total)
            self.total_steps = new_total

    def _bar(self, epoch: int):
        if not self.config.progress:
            return None

        return tqdm(total=min(self.steps_per_epoch, self.total_steps), desc=f"{self.kind} epoch {epoch + 1}/"
                    f"{self.config.epochs}", unit="step", dynamic_ncols=True, leave=True)


def build_training_model(config: TrainConfig):
    """The network of ``config.preset`` (and ablation row), with local stream weights and ``--init``."""
    model_cfg = ablation_config(config.ablation, config.preset) if config.ablation else preset(config.preset)
    if config.init and not config.ablation:
        # Fine-tuning keeps the checkpoint's architecture (it may differ from today's preset
        # defaults, e.g. its size head); the preset name must still match.
        init_cfg = checkpoint_config(config.init)
        if init_cfg.preset == config.preset:
            model_cfg = init_cfg
    if config.size_head is not None:
        model_cfg = dataclasses.replace(model_cfg, size_head_features=config.size_head)
    torch.manual_seed(config.seed)
    # With --init every weight comes from the checkpoint, so "starts from random weights" would mislead.
    model = build_model(model_cfg, dino_weights=config.dino_weights, conv_weights=config.conv_weights,
                        announce=not config.init)
    if config.train_only:
        modules = dict(model.named_children())
        unknown = [m for m in config.train_only if m not in modules]
        if unknown:
            raise ValueError(f"train_only (--train-only): no module {', '.join(map(repr, unknown))} in preset "
                             f"{model_cfg.preset!r}; expected some of {', '.join(sorted(modules))}")
        for name, module in modules.items():
            if name not in config.train_only:
                module.requires_grad_(False)
    if config.init:
        fresh = load_into(model, config.init, partial=config.init_partial)
        if fresh:
            logger.warning("--init-partial: %d tensors of %s start from their fresh initialisation: %s",
                           len(fresh), config.init, ", ".join(sorted({k.split(".")[0] for k in fresh})))
        logger.info("fine-tuning from %s", config.init)
    return model


def carried_depth_calibration(config: TrainConfig) -> DepthCalibration | None:
    """The depth calibration this run writes into its checkpoints: ``init``'s with
    ``keep_depth_calibration``, else none (a calibrated ``init`` is then named in a warning)."""
    if not config.init:
        return None
    calibration = read_depth_calibration(config.init)
    if calibration is None:
        if config.keep_depth_calibration:
            logger.info("--keep-depth-calibration: %s has no depth calibration; nothing to keep", config.init)
        return None
    if not config.keep_depth_calibration:
        logger.warning("%s is depth-calibrated; its factors are not written into this run's checkpoints (they "
                       "belong to those weights): fit them again with lapose calibrate-depth, or pass "
                       "--keep-depth-calibration to carry them over", config.init)
        return None
    return calibration


def with_loss_weights(config: TrainConfig) -> TrainConfig:
    """``config`` with ``loss`` filled in when it is None: the loss weights ``init`` was trained with (its
    recorded ``train_config``), else the paper's defaults.  A fine-tune under other weights than the
    base's drifts away from what the base learnt (docs/closed_loop.md)."""
    if config.loss is not None:
        return config
    recorded = None
    if config.init:
        recorded = (read_checkpoint_extra(config.init).get("train_config") or {}).get("loss")
    if isinstance(recorded, dict):
        known = {k: v for k, v in recorded.items() if k in LossWeights.__dataclass_fields__}
        weights = LossWeights(**known)
        logger.info("loss weights of %s's own training (NOCS weight %g); --coord-weight overrides them",
                    config.init, weights.coord)
    else:
        weights = LossWeights()
    return dataclasses.replace(config, loss=weights)


def train(config: TrainConfig) -> TrainResult:
    """Train the pose network; writes ``OUT/model.pt`` (see the module docstring)."""
    config = with_loss_weights(config)
    model = build_training_model(config)
    calibration = carried_depth_calibration(config)
    sample = SampleConfig.for_model(model.config, train=config.dzi, augment=config.augment)
    run = _Run(config, model, sample, functools.partial(pose_losses, weights=config.loss), LOSS_TERMS, "pose")

    def snapshot(path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        # save_checkpoint copies the weights to the CPU itself; the model stays on its device.
        save_checkpoint(path, run.averaged(), extra=_provenance(config, run), depth_calibration=calibration)

    run.save_snapshot = snapshot

    def final() -> str:
        path = str(Path(config.out) / "model.pt")
        save_checkpoint(path, run.averaged().cpu(), extra=_provenance(config, run), depth_calibration=calibration)
        return path

    result = run.run(final)
    _write_summary(config.out, result)
    return result


def train_scale(config: TrainConfig, image_size: int | None = None) -> TrainResult:
    """Train the scale net of ``config.preset``; writes ``OUT/scale.pt`` (a scale-net checkpoint)."""
    base = preset(config.preset).scale_net
    net_cfg = base if image_size is None else dataclasses.replace(base, img_size=int(image_size))
    torch.manual_seed(config.seed)
    net = ScaleNet(ScaleNetConfig(**dataclasses.asdict(net_cfg)))
    if config.init:
        net.load_state_dict(load_scale_checkpoint(config.init).state_dict())
    sample = SampleConfig(conv_size=None, dino_size=None, out_res=16, scale_size=net_cfg.img_size, train=config.dzi,
                          augment=config.augment, n_points=8, scale_agnostic=True)
    run = _Run(config, net, sample, scale_losses, ("total", "abs_err_m", "rel_err"), "scale")

    def final() -> str:
        path = str(Path(config.out) / "scale.pt")
        save_scale_checkpoint(path, run.averaged().cpu(), extra=_provenance(config, run))
        return path

    result = run.run(final)
    _write_summary(config.out, result)
    return result


def _provenance(config: TrainConfig, run: _Run) -> dict:
    return {"train_config": config.to_dict(), "precision": run.precision, "steps": run.total_steps, "instances": len(run.dataset),
            "source_instances": run.dataset.source_lengths, "instances_by_epoch": run.instances_seen_by_epoch}


def _write_summary(out: str, result: TrainResult) -> None:

    atomic_write_json(Path(out) / "summary.json", dataclasses.asdict(result))
