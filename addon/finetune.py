"""Fine-tune on my corrections: export → ``lapose train --init`` → ``lapose run`` → re-import, humans kept.

Everything with a model runs in the installed ``lapose`` command (an add-on preference) in
subprocesses; Blender only exports, watches and re-imports (no torch here)::

    lapose train --init BASE --data WORK/samples [--data WORK/pseudo] [--data REPLAY] --mix 1[:P][:R]
                 --out WORK/train --lr LR --max-steps N --time-budget-min M --samples-per-epoch 160
                 --ema-decay 0.998 --frame-size WxH --precision auto
    lapose run INPUT --ckpt WORK/train/model.pt --out WORK/rerun --camera WORK/camera.json
               (+ the options of the run whose poses were imported: its manifest.json)

WORK is a fresh ``finetune/<n>/`` folder beside the imported poses.  The fine-tuned model is
``WORK/train/model.pt``, written atomically by the trainer at the end of training: an
interrupted fine-tune leaves no model file, and the base checkpoint (e.g. the shipped
``models/lapose_default.pt``) is only ever read.  The defaults (the whole network, learning rate 2e-4,
self-training on, 15 minutes, the weight average with decay 0.998 written as the model; of every 12
samples 1 is a correction, 2 are self-training samples and 9 are replay) are the closed loop's best
measured recipe (docs/closed_loop.md, twenty-second session).  The fine-tuned model
is written without the base's depth calibration: its factors are per confidence bin, the fine-tune
moves the confidences, and the held-out footage did better without them on both measured seeds.
With self-training on (a weight P > 0) the scene is also exported with every instance labelled as it
stands (``WORK/pseudo``: the corrections where made, the model's poses, fused ones included, elsewhere),
so the fine-tune learns the footage nobody reviewed too.  The scene changes only after both commands
finished: the re-run poses are merged into the scene's current poses with :func:`merge_rerun` (an
instance a person verified or corrected is never replaced) and re-imported.
"""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import blender_io as bio
from . import export as exporter
from . import review
from ._lapose.formats import poses as poses_format
from ._lapose.formats.atomic import atomic_write_json
from ._lapose.geometry import box_iou

#: A re-run instance replaces the scene's instance of the same category whose box it overlaps this much.
MIN_MATCH_IOU = 0.5
#: The run's settings that change its poses, as (manifest section, key, option).
RUN_FLAGS = (("inference", "gt_masks", "--gt-masks"),)


class FineTuneError(RuntimeError):
    """A fine-tune cannot start or failed; the message says what to do (the scene is unchanged)."""


def work_folder(poses_path: str) -> Path:
    """A fresh ``finetune/<n>/`` folder name beside the imported poses file (not created)."""
    base = Path(poses_path).resolve().parent / "finetune"
    n = 1
    while (base / f"{n:03d}").exists():
        n += 1
    return base / f"{n:03d}"


def run_manifest(poses_path: str) -> dict:
    """The manifest.json of the ``lapose run`` that wrote ``poses_path`` (its input and options)."""
    path = Path(poses_path).resolve().parent / "manifest.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        raise FineTuneError(f"{path} not found or unreadable: fine-tuning re-runs the model on the footage and "
                            "needs the poses of a `lapose run` (import OUT/poses.jsonl of a run)") from None
    if data.get("format") != "lapose-run-manifest" or "inference" not in data:
        raise FineTuneError(f"{path} is not a lapose run manifest")
    return data


def rerun_options(manifest: dict) -> list[str]:
    """``lapose run`` options that reproduce the original run's detections, scale and fusion settings."""
    inference, post = manifest["inference"], manifest.get("post", {})
    args: list[str] = []
    for section, key, flag in RUN_FLAGS:
        if {"inference": inference, "post": post}[section].get(key):
            args.append(flag)
    if inference.get("detections"):
        args += ["--detections", inference["detections"]["path"]]
    elif inference.get("detector"):
        args += ["--detector", inference["detector"]["path"]]
    if inference.get("scale_model"):
        args += ["--scale-ckpt", inference["scale_model"]["path"]]
    if inference.get("min_score") is not None:
        args += ["--min-score", str(inference["min_score"])]
    for text in post.get("object_sizes", {}).values():
        args += ["--object-size", text]
    for text in post.get("track_sizes", {}).values():
        args += ["--track-size", text]
    if post.get("smooth_sigma"):
        args += ["--smooth", str(post["smooth_sigma"])]
    if post.get("fuse"):
        args += ["--fuse", str(post["fuse"])]
    return args


@dataclass(frozen=True)
class FineTunePlan:
    """The two commands of one fine-tune (see the module docstring).  Paths absolute."""

    lapose: str
    base_checkpoint: str
    samples: str
    work: str
    run_input: str
    camera: str
    run_options: tuple[str, ...] = ()
    replay: str = ""
    #: Replay samples drawn per correction sample (``--mix 1:P:R``).  Nine, with the self-training share
    #: two, keeps replay at three quarters of the samples, as the corrections-only recipe's three to one
    #: did: at half (1:2:3) the test split's 10° mAP fell 3.8 points (docs/closed_loop.md).  With
    #: self-training off, 3 is that measured corrections-only recipe.
    replay_weight: float = 9.0
    #: Self-training samples drawn per correction sample (``--mix 1:P:R``); 0: off.  The samples are
    #: the scene's every instance as it stands (:attr:`pseudo`): the model's poses (fused ones
    #: included) where nobody reviewed.  Two, in the closed loop over twelve sequences, gained +15.7 and
    #: +10.3 points per frame on two sets of footage nobody corrected, against +8.5 and +0.5 without it.
    self_train_weight: float = 2.0
    #: At most this many steps (batches of ``batch_size``).
    steps: int = 5000
    #: Peak learning rate (``lapose train --lr``); the trainer's 1e-3 is for training from scratch.
    lr: float = 2e-4
    #: Wall-clock budget of the training in minutes (``--time-budget-min``: the schedule is fitted so
    #: that it ends within it); 0: no budget, ``steps`` alone decides.
    minutes: float = 15.0
    #: Decay of the weight average written as the model (``lapose train --ema-decay``); 0: the last
    #: weights.  0.998 (about the last 500 steps) beat 0.995 side by side on eight seeds by +3.3 of 288
    #: held-out instances per frame and +7.8 in the fused run, and forgot less on every seed; it was
    #: adopted by a rule written before its confirmation runs (docs/closed_loop.md, seventeenth session).
    ema_decay: float = 0.998
    #: The base checkpoint's model preset (``lapose train --preset``; the shipped model is "small").
    preset: str = "small"
    batch_size: int = 16
    frame_size: tuple[int, int] = (640, 480)
    threads: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise FineTuneError(f"fine-tune steps must be >= 1, got {self.steps}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise FineTuneError(f"fine-tune learning rate must be a finite number > 0, got {self.lr}")
        if not (math.isfinite(self.minutes) and self.minutes >= 0):
            raise FineTuneError(f"fine-tune minutes must be a finite number >= 0 (0: no time budget), got {self.minutes}")
        if not (math.isfinite(self.ema_decay) and 0 <= self.ema_decay < 1):
            raise FineTuneError(f"weight-average decay must be a number >= 0 and < 1 (0: off), got {self.ema_decay}")
        if not (math.isfinite(self.replay_weight) and self.replay_weight > 0):
            raise FineTuneError(f"replay share must be a finite number > 0, got {self.replay_weight}")
        if not (math.isfinite(self.self_train_weight) and self.self_train_weight >= 0):
            raise FineTuneError("self-training share must be a finite number >= 0 (0: off), "
                                f"got {self.self_train_weight}")
        base = Path(self.base_checkpoint)
        if not base.is_file():
            raise FineTuneError(f"base checkpoint {base} not found: set it in the add-on preferences "
                                "(e.g. models/lapose_default.pt of the LaPose Studio install)")
        if self.replay and not Path(self.replay, "train_list.txt").is_file():
            raise FineTuneError(f"replay data {self.replay} has no train_list.txt (expected a NOCS-layout "
                                "training root, e.g. the original training data) — or leave it empty")
        if Path(self.model_path).resolve() == base.resolve():
            raise FineTuneError(f"the fine-tuned model would overwrite the base checkpoint {base}")

    @property
    def train_out(self) -> str:
        return os.path.join(self.work, "train")

    @property
    def model_path(self) -> str:
        return os.path.join(self.train_out, "model.pt")

    @property
    def pseudo(self) -> str:
        """The self-training samples' root (written only when :attr:`self_train_weight` > 0)."""
        return os.path.join(self.work, "pseudo")

    @property
    def rerun_out(self) -> str:
        return os.path.join(self.work, "rerun")

    def train_command(self) -> list[str]:
        cmd = [self.lapose, "train", "--preset", self.preset, "--init", self.base_checkpoint, "--data", self.samples]
        weights = [1.0]
        if self.self_train_weight:
            cmd += ["--data", self.pseudo]
            weights.append(self.self_train_weight)
        if self.replay:
            cmd += ["--data", self.replay]
            weights.append(self.replay_weight)
        if len(weights) > 1:
            cmd += ["--mix", ":".join(f"{w:g}" for w in weights)]
        # Epochs of 10 batches, as in the measured recipe (examples/closed_loop/run.sh): the trainer re-fits
        # its schedule to --time-budget-min after each epoch, and one epoch of all replay instances
        # (750 batches of 16 with the 4,000-image training split) could outlast the budget on a slow machine.
        cmd += ["--out", self.train_out, "--lr", f"{self.lr:g}", "--max-steps", str(self.steps), "--epochs", "100000",
                "--samples-per-epoch", str(10 * self.batch_size), "--batch-size", str(self.batch_size),
                "--frame-size", f"{self.frame_size[0]}x{self.frame_size[1]}",
                "--warmup-steps", str(max(1, min(20, self.steps // 10))), "--workers", "1",
                "--precision", "auto", "--no-progress"]
        if self.minutes:
            cmd += ["--time-budget-min", f"{self.minutes:g}"]
        if self.ema_decay:
            cmd += ["--ema-decay", f"{self.ema_decay:g}"]
        if self.threads:
            cmd += ["--threads", str(self.threads)]
        return cmd

    def run_command(self) -> list[str]:
        cmd = [self.lapose, "run", self.run_input, "--ckpt", self.model_path, "--out", self.rerun_out,
               "--camera", self.camera, "--no-overlays", "--progress", "log", *self.run_options]
        if self.threads:
            cmd += ["--threads", str(self.threads)]
        return cmd


@dataclass
class FineTuneJob:
    """Runs a :class:`FineTunePlan`'s commands one after the other without blocking Blender.

    :meth:`poll` starts the next command when one finished and returns (stage, progress 0..1);
    stage is ``"train"``, ``"run"``, ``"done"`` or ``"failed"`` (then :attr:`error` says why).
    Output of each command goes to ``WORK/<stage>.log``.
    """

    plan: FineTunePlan
    stage: str = "pending"
    error: str = ""
    _proc: subprocess.Popen | None = None
    _log: object = None
    _stages: list[str] = field(default_factory=lambda: ["train", "run"])
    started: float = 0.0

    def start(self) -> None:
        os.makedirs(self.plan.work, exist_ok=True)
        self.started = time.monotonic()
        self._next()

    def _next(self) -> None:
        if not self._stages:
            self.stage = "done"
            return
        self.stage = self._stages.pop(0)
        cmd = self.plan.train_command() if self.stage == "train" else self.plan.run_command()
        self._log = open(os.path.join(self.plan.work, f"{self.stage}.log"), "w", encoding="utf-8")
        self._log.write(" ".join(cmd) + "\n")
        self._log.flush()
        try:
            self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        except FileNotFoundError:
            self._fail(f"the lapose command {self.plan.lapose!r} was not found: set its path in the add-on "
                       "preferences (Edit > Preferences > Add-ons > LaPose Studio)")

    def _fail(self, message: str) -> None:
        self.stage, self.error, self._proc = "failed", message, None
        if self._log is not None:
            self._log.close()

    def _last_error_line(self) -> str:
        try:
            lines = Path(self.plan.work, f"{self.stage}.log").read_text(encoding="utf-8").strip().splitlines()
        except OSError:
            return ""
        errors = [ln for ln in lines if "error" in ln.lower()]
        return (errors or lines or [""])[-1].strip()

    def poll(self) -> tuple[str, float]:
        if self._proc is not None and self._proc.poll() is not None:
            rc = self._proc.returncode
            self._log.close()
            self._proc = None
            ok = rc == 0 or (self.stage == "run" and rc == 1)   # run: 1 = some frames failed, the rest written
            if not ok:
                self._fail(f"lapose {self.stage} exited with {rc}: {self._last_error_line()} "
                           f"(log: {os.path.join(self.plan.work, self.stage + '.log')})")
            elif self.stage == "train" and not os.path.isfile(self.plan.model_path):
                self._fail(f"lapose train wrote no {self.plan.model_path}")
            else:
                self._next()
        return self.stage, self.progress()

    def progress(self) -> float:
        """Share of the whole job done: training counts 0.8 (steps done of ``steps``, or time spent of
        ``minutes``, whichever is further), re-run frames 0.2."""
        if self.stage == "done":
            return 1.0
        if self.stage == "train":
            share = _csv_rows(os.path.join(self.plan.train_out, "log.csv")) / self.plan.steps
            if self.plan.minutes:
                share = max(share, (time.monotonic() - self.started) / (60.0 * self.plan.minutes))
            return 0.8 * min(1.0, share)
        if self.stage == "run":
            return 0.8 + 0.2 * _run_share(os.path.join(self.plan.rerun_out, "manifest.json"))
        return 0.0

    def cancel(self) -> None:
        """Stop the running command (its process group); nothing of the scene has changed."""
        if self._proc is not None and self._proc.poll() is None:
            try:
                os.killpg(self._proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self._proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait()
        self._fail("cancelled")

    def wait(self, on_progress=None, interval_s: float = 0.5) -> str:
        """Poll until done or failed (for scripts and background Blender); returns the final stage."""
        while True:
            stage, share = self.poll()
            if on_progress is not None:
                on_progress(stage, share)
            if stage in ("done", "failed"):
                return stage
            time.sleep(interval_s)


def _csv_rows(path: str) -> int:
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            return max(0, sum(1 for _ in csv.reader(fh)) - 1)
    except OSError:
        return 0


def _run_share(path: str) -> float:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return 0.0
    total = max(1, len(data.get("inputs", [])))
    done = sum(1 for rec in data.get("frames", {}).values() if rec.get("status") == "done")
    return min(1.0, done / total)


# --------------------------------------------------------------------------------------
# Merge: re-run poses into the scene's poses, humans kept
# --------------------------------------------------------------------------------------
def merge_rerun(current: list, rerun: list, min_iou: float = MIN_MATCH_IOU) -> tuple[list, dict]:
    """The scene's frames (``current``, as exported) with each instance nobody verified or corrected
    replaced by the re-run's same-category instance that overlaps its box most (IoU >= ``min_iou``).

    Verified or corrected instances are kept exactly; an instance without a match keeps its
    previous pose; track ids, frame records and image paths stay the scene's.  Returns
    (frames, counts: ``human_kept``, ``updated``, ``unmatched_kept``, ``rerun_unused``).
    """
    by_frame = {f.frame: f for f in rerun}
    counts = {"human_kept": 0, "updated": 0, "unmatched_kept": 0, "rerun_unused": 0}
    merged = []
    for frame in current:
        new = by_frame.get(frame.frame)
        pool = list(new.instances) if new is not None else []
        used: set[int] = set()
        instances = []
        for inst in frame.instances:
            if inst.verified or inst.corrected:
                instances.append(inst)
                counts["human_kept"] += 1
                continue
            scored = [(box_iou(inst.bbox, cand.bbox), k) for k, cand in enumerate(pool)
                      if k not in used and cand.category == inst.category]
            best = max(scored) if scored else (0.0, -1)
            if best[0] < min_iou:
                instances.append(inst)
                counts["unmatched_kept"] += 1
                continue
            used.add(best[1])
            cand = pool[best[1]]
            instances.append(poses_format.PoseInstance(
                track_id=inst.track_id, category=inst.category, R=cand.R, t_norm=cand.t_norm, s_norm=cand.s_norm,
                d=cand.d, score=cand.score, bbox=cand.bbox, uncertainty=cand.uncertainty, source=cand.source,
                model=cand.model, verified=False, corrected=False, handle_visible=cand.handle_visible,
                extra=inst.extra))
            counts["updated"] += 1
        counts["rerun_unused"] += len(pool) - len(used)
        merged.append(poses_format.FramePoses(frame.frame, frame.image, frame.K, frame.width, frame.height, instances,
                                              video_frame=frame.video_frame, extra=frame.extra))
    return merged, counts


def write_camera(path: str, K: np.ndarray, width: int, height: int) -> str:
    """The footage's camera as a ``camera.json`` (K, width, height) for the re-run."""
    atomic_write_json(path, {"K": np.asarray(K, dtype=np.float64).tolist(), "width": int(width),
                             "height": int(height)})
    return path


# --------------------------------------------------------------------------------------
# In the scene: start (export + commands) and finish (merge + re-import)
# --------------------------------------------------------------------------------------
def start_finetune(scene, lapose: str, base_checkpoint: str, replay: str = "", replay_weight: float = 9.0,
                   steps: int = 5000, threads: int = 0, preset: str = "small", lr: float = 2e-4,
                   minutes: float = 15.0, self_train_weight: float = 2.0) -> FineTuneJob:
    """Check the inputs, export the reviewed instances as training samples into a fresh work
    folder and start the commands; the scene is not changed.  ``FineTuneError``/``ValueError``
    before anything is written when there is nothing to learn from or an input is missing."""
    exporter.check_reviewed(scene)          # no reviewed instance / deleted proxies: refused here
    poses = bio.source_path(scene)
    if not poses or not os.path.isfile(poses):
        raise FineTuneError(f"the imported poses file {poses!r} is gone; import it again")
    manifest = run_manifest(poses)
    work = work_folder(poses)
    rec = bio.frame_records(scene)[0]
    plan = FineTunePlan(lapose=lapose.strip() or "lapose", base_checkpoint=os.path.abspath(base_checkpoint),
                        samples=str(work / "samples"), work=str(work), run_input=manifest["inference"]["input"],
                        camera=str(work / "camera.json"), run_options=tuple(rerun_options(manifest)),
                        replay=os.path.abspath(replay) if replay else "", replay_weight=replay_weight, steps=steps,
                        frame_size=(int(rec["width"]), int(rec["height"])), threads=threads, preset=preset,
                        lr=lr, minutes=minutes, self_train_weight=self_train_weight)
    os.makedirs(work)
    exporter.export_training(scene, plan.samples, only_reviewed=True, split="train", partial_frames=True)
    if plan.self_train_weight:
        exporter.export_training(scene, plan.pseudo, only_reviewed=False, split="train")
    write_camera(plan.camera, np.asarray(rec["K"]), rec["width"], rec["height"])
    job = FineTuneJob(plan)
    job.start()
    return job


def finish_finetune(scene, job: FineTuneJob, proxy_shape: str = "MESH") -> dict:
    """Merge the re-run poses into the scene's current poses (:func:`merge_rerun`) and re-import them.

    Writes ``WORK/current_poses.jsonl`` (the scene before) and ``WORK/merged_poses.jsonl`` (what is
    imported); returns the merge counts plus ``merged`` (its path).  In a scene imported with a
    world.json the merged poses come back per frame (each frame's pose, fused ones included).
    """
    if job.stage != "done":
        raise FineTuneError(f"the fine-tune is not finished ({job.stage}{': ' + job.error if job.error else ''})")
    rerun_path = os.path.join(job.plan.rerun_out, "poses.jsonl")
    if not os.path.isfile(rerun_path):
        raise FineTuneError(f"lapose run wrote no {rerun_path}")
    current_path = os.path.join(job.plan.work, "current_poses.jsonl")
    exporter.export_poses(scene, current_path, overwrite=True)
    merged, counts = merge_rerun(poses_format.read_poses(current_path), poses_format.read_poses(rerun_path))
    merged_path = os.path.join(job.plan.work, "merged_poses.jsonl")
    poses_format.write_poses(merged_path, merged, overwrite=True)
    bio.import_poses(scene, merged_path, proxy_shape)
    review.rebuild_items(scene)
    return {**counts, "merged": merged_path, "model": job.plan.model_path}
