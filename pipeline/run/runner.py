"""``lapose run`` orchestration: the stages in order, each in its own module.

1. **Prepare** (:mod:`.prepare`): validate everything before any work — frames, camera, detections
   file or detector checkpoint, pose checkpoint (:mod:`.models`), options — and plan the outputs.
   Bad input raises ``ValueError`` / ``FileNotFoundError``.
2. **Infer** (here, :func:`_process_chunk`) in fixed chunks of ``chunk_frames`` frames: decode, detect
   (or read the detections file), then one batched LaPose call over every object of the chunk.  Each
   frame's raw result is cached atomically (:mod:`.cache`) and the manifest records the chunk as
   done.  Chunks are fixed by frame index, so a resumed run batches exactly as an uninterrupted one
   and produces the same numbers.  A frame that cannot be decoded (or whose detections do not fit
   it) is recorded as failed; the run goes on.
3. **Post-process** (:mod:`.post`) from the caches (cheap, always redone): tracking that repairs
   detector noise (:func:`.tracking.track_objects`), re-posing of relabelled objects, one metric
   scale per track, optional smoothing, the SfM camera path and fusion, then ``poses.jsonl``.
4. **Write** (:mod:`.outputs`): the BOP/NOCS exports, overlays, the overlay video and the summary.
"""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from lapose import __version__
from lapose.formats.poses import ModelInfo, write_poses
from lapose.formats.world import WORLD_FILE, write_world

from . import fusion
from .cache import _cache_path, _save_frame_cache
from .camera import check_size
from .config import RunConfig
from .detections import InstanceDetection
from .inputs import FrameReader, FrameReadError, FrameRef, frame_key
from .manifest import RunManifest, atomic_write_json, prepare_output
from .models import Estimator, InstanceDetector, load_detector, load_estimator
from .outputs import write_exports, write_instance_masks, write_overlays
from .post import build_poses, camera_path
from .prepare import PreparedRun, _to_model_detection, candidate_floor, prepare_run
from .tracking import TrackInput, merge_duplicates


LOG = logging.getLogger("lapose.run")


@dataclass
class RunSummary:
    """Counts and timings of a run; ``failed`` maps frame label → error."""

    out: str
    frames: int = 0
    done: int = 0
    objects: int = 0
    tracks: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    processed_objects: int = 0  # objects inferred in this invocation (for objects/s)
    processed_frames: int = 0
    inference_seconds: float = 0.0
    nothing_to_do: bool = False
    fusion: dict = field(default_factory=dict)
    fusion_text: str = ""
    warnings: list[str] = field(default_factory=list)  # problems with the input that did not stop the run

    @property
    def objects_per_second(self) -> float:
        return self.processed_objects / self.inference_seconds if self.inference_seconds > 0 else 0.0

    def text(self) -> str:
        lines = [f"lapose run: {self.done}/{self.frames} frames done, {self.objects} objects in {self.tracks} tracks, "
                 f"{len(self.failed)} failed frame(s)"]
        if self.processed_frames:
            fps = self.processed_frames / self.inference_seconds if self.inference_seconds > 0 else 0.0
            lines.append(f"  this invocation: {self.processed_frames} frames, {self.processed_objects} objects in "
                         f"{self.inference_seconds:.1f} s ({fps:.2f} frames/s, {self.objects_per_second:.2f} objects/s); "
                         f"total {self.seconds:.1f} s")
        if self.stage_seconds:
            lines.append("  stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.stage_seconds.items()))
        for warning in self.warnings:
            lines.append(f"  WARNING {warning}")
        for label, err in list(self.failed.items())[:20]:
            lines.append(f"  FAILED {label}: {err}")
        if len(self.failed) > 20:
            lines.append(f"  ... and {len(self.failed) - 20} more failed frames (see manifest.json)")
        if self.fusion_text:
            lines.append("  " + self.fusion_text)
        lines.append(f"  outputs in {self.out}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["objects_per_second"] = self.objects_per_second
        return d


# ---------------------------------------------------------------------------- progress
class Progress:
    """A tqdm bar on a terminal, periodic log lines otherwise (CI, containers, pipes)."""

    def __init__(self, total: int, mode: str = "auto", desc: str = "frames") -> None:
        self.total, self.count, self.objects = total, 0, 0
        self.start = self._last_log = time.perf_counter()
        use_bar = mode == "bar" or (mode == "auto" and sys.stderr.isatty())
        self.mode = "none" if mode == "none" else ("bar" if use_bar else "log")
        self._bar = None
        if self.mode == "bar":
            self._bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr)

    def update(self, frames: int, objects: int) -> None:
        self.count += frames
        self.objects += objects
        elapsed = time.perf_counter() - self.start
        if self._bar is not None:
            self._bar.update(frames)
            self._bar.set_postfix(objects=self.objects, obj_s=f"{self.objects / max(elapsed, 1e-9):.2f}")
        elif self.mode == "log":
            now = time.perf_counter()
            if now - self._last_log >= 5.0 or self.count >= self.total:
                self._last_log = now
                LOG.info("progress: %d/%d frames, %d objects, %.2f objects/s", self.count, self.total,
                         self.objects, self.objects / max(elapsed, 1e-9))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


@dataclass
class OpenRun:
    """A run between :func:`open_run` (OUT prepared, work listed) and :func:`finish_run` (outputs written).

    ``todo``: (chunk index, frames of the chunk still to infer); ``stage``: seconds per stage so far.
    """

    prep: PreparedRun
    manifest: RunManifest
    out: Path
    summary: RunSummary
    todo: list[tuple[int, list[FrameRef]]]
    resumed: bool
    stage: dict[str, float]
    t_start: float

    @property
    def remaining(self) -> int:
        return sum(len(c) for _, c in self.todo)


def run_pipeline(cfg: RunConfig, estimator: Estimator | None = None,
                 detector: InstanceDetector | None = None,
                 should_stop: Callable[[int], bool] | None = None) -> RunSummary:
    """Run ``lapose run`` end to end; returns the summary (``summary.failed`` non-empty → exit 1).

    ``estimator`` / ``detector`` override the checkpoints (tests, benchmarks, ``lapose batch``
    loading them once for many sequences); ``should_stop(chunk_index)`` lets tests interrupt
    after a chunk.
    """
    t_start = time.perf_counter()
    prep = prepare_run(cfg)
    # Load models before touching OUT, so a wrong checkpoint leaves nothing behind.
    if estimator is None:
        estimator = load_estimator(prep.checkpoint, prep.scale_checkpoint, cfg.device, cfg.batch_size)
    if prep.detections is None and detector is None:
        detector = load_detector(prep.detector_checkpoint, cfg.device, candidate_floor(cfg))
    run = open_run(prep, t_start)
    if run.summary.nothing_to_do:
        return run.summary
    summary, stage, manifest, out = run.summary, run.stage, run.manifest, run.out
    progress = Progress(run.remaining, cfg.progress)
    reader = FrameReader()
    t_infer = time.perf_counter()

    try:
        with logging_redirect_tqdm(loggers=[logging.getLogger("lapose")]):  # warnings do not break the bar
            for k, refs in run.todo:
                if should_stop is not None and should_stop(k):
                    raise KeyboardInterrupt
                n_obj = _process_chunk(prep, refs, reader, estimator, detector, manifest, out, stage)
                summary.processed_objects += n_obj
                summary.processed_frames += len(refs)
                manifest.save()
                progress.update(len(refs), n_obj)
    finally:
        reader.close()
        progress.close()
    summary.inference_seconds = time.perf_counter() - t_infer
    return finish_run(run, model_info_of(estimator, prep), estimator)


def model_info_of(estimator: Estimator, prep: PreparedRun) -> ModelInfo:
    """The ``model`` field written with every instance."""
    return ModelInfo(str(getattr(estimator, "model_id", Path(prep.checkpoint).stem)),
                     str(getattr(estimator, "version", __version__)))


def open_run(prep: PreparedRun, t_start: float | None = None) -> OpenRun:
    """Prepare OUT for ``prep`` (new, resumed or overwritten: :func:`.manifest.prepare_output`) and list
    the chunks still to infer.  ``summary.nothing_to_do`` is set when a resumed run is already complete."""
    cfg = prep.config
    out = Path(cfg.out)
    frame_inputs = [{"index": r.index, "image": r.label, "key": frame_key(r)} for r in prep.frames]
    manifest, resumed = prepare_output(out, prep.inference, prep.post, frame_inputs, __version__,
                                       cfg.resume, cfg.overwrite, outputs=prep.outputs)
    summary = RunSummary(out=str(out), frames=len(prep.frames), warnings=list(prep.warnings))
    stage = {"decode": 0.0, "detect": 0.0, "pose": 0.0, "write": 0.0}

    chunk = cfg.chunk_frames
    chunks = [prep.frames[i:i + chunk] for i in range(0, len(prep.frames), chunk)]
    # A chunk with any frame not done (unfinished, failed, or its file changed) is redone whole: the
    # model sees the same batches as in an uninterrupted run, so the numbers are the same.
    todo = [(k, c) for k, c in enumerate(chunks) if not all(manifest.is_done(r.index) for r in c)]
    run = OpenRun(prep, manifest, out, summary, todo, resumed, stage,
                  time.perf_counter() if t_start is None else t_start)
    if resumed and not todo and manifest.data.get("status", "").startswith("complete") \
            and manifest.data.get("post_done") == prep.post:
        LOG.info("the run in %s is already complete; nothing to do (use --overwrite to redo it)", out)
        summary.nothing_to_do = True
        _fill_counts(summary, manifest, prep)
    elif resumed:
        LOG.info("resuming %s: %d of %d frames left", out, run.remaining, len(prep.frames))
    return run


def finish_run(run: OpenRun, model_info: ModelInfo, estimator: Estimator) -> RunSummary:
    """The post stage from the frame caches: tracking, scale, smoothing, poses.jsonl, exports,
    overlays, summary.json; marks the manifest complete.  Returns the run's summary.
    ``estimator`` poses again the detections whose category the tracking vote changed."""
    prep, manifest, out, summary, stage = run.prep, run.manifest, run.out, run.summary, run.stage
    cfg = prep.config
    t_sfm = time.perf_counter()
    sfm, sfm_reused, skip_reason = camera_path(prep, manifest, out)
    stage["sfm"] = time.perf_counter() - t_sfm
    t_post = time.perf_counter()
    frames_poses, n_tracks, extras, orders, fused = build_poses(prep, manifest, out, model_info, estimator, sfm,
                                                                sfm_reused, skip_reason)
    stage["fusion"] = float(fused.report.get("seconds", 0.0))
    write_poses(out / "poses.jsonl", frames_poses)
    if fused.world is not None:
        write_world(out / WORLD_FILE, fused.world)
    elif (out / WORLD_FILE).exists():  # a resumed run that no longer fuses must not leave a stale world
        (out / WORLD_FILE).unlink()
    manifest.data["fusion"] = fused.report
    summary.fusion, summary.fusion_text = fused.report, fused.text()
    stage["write"] += time.perf_counter() - t_post - stage["fusion"]
    t_exp = time.perf_counter()
    write_exports(prep, manifest, out, frames_poses, extras)
    write_instance_masks(prep, manifest, out, frames_poses, orders)
    stage["export"] = time.perf_counter() - t_exp
    if cfg.overlays:
        t_ov = time.perf_counter()
        write_overlays(prep, manifest, out, frames_poses, orders)
        stage["overlay"] = time.perf_counter() - t_ov

    summary.tracks = n_tracks
    summary.stage_seconds = {k: round(v, 3) for k, v in stage.items()}
    summary.seconds = time.perf_counter() - run.t_start
    _fill_counts(summary, manifest, prep)
    summary.objects = sum(len(fp.instances) for fp in frames_poses)  # written, after tracking
    manifest.data["status"] = "complete_with_failures" if summary.failed else "complete"
    manifest.data["post_done"] = prep.post
    manifest.data["summary"] = {"frames": summary.frames, "done": summary.done, "objects": summary.objects,
                                "tracks": summary.tracks, "failed": summary.failed}
    atomic_write_json(out / "summary.json", summary.to_dict())
    manifest.save()
    return summary


def _fill_counts(summary: RunSummary, manifest: RunManifest, prep: PreparedRun) -> None:
    labels = {r.index: r.label for r in prep.frames}
    summary.failed = {labels[i]: err for i, err in sorted(manifest.failed().items()) if i in labels}
    done = [manifest.frame_record(r.index) for r in prep.frames if manifest.is_done(r.index)]
    summary.done = len(done)
    summary.objects = sum(int(rec.get("objects", 0)) for rec in done)
    if summary.nothing_to_do and manifest.data.get("summary"):
        summary.tracks = int(manifest.data["summary"].get("tracks", 0))
        summary.objects = int(manifest.data["summary"].get("objects", summary.objects))


def _candidates(dets: list[InstanceDetection], cfg: RunConfig) -> list[InstanceDetection]:
    """Detections of one frame worth posing: above :func:`candidate_floor`, duplicates of one object merged
    (the same step as in tracking, done here so that no pose is computed for a duplicate)."""
    dets = [d for d in dets if d.score >= candidate_floor(cfg)]
    keep = merge_duplicates([TrackInput(d.class_id, d.bbox, d.mask, d.score) for d in dets], cfg.tracker.merge_iou,
                            cfg.tracker.merge_containment)
    return [dets[i] for i in keep]


def _process_chunk(prep: PreparedRun, refs: list[FrameRef], reader: FrameReader, estimator: Estimator,
                   detector: InstanceDetector | None, manifest: RunManifest, out: Path,
                   stage: dict[str, float]) -> int:
    """Decode, detect and pose one chunk; cache each frame; record done/failed in the manifest."""
    cfg = prep.config
    ok: list[tuple[FrameRef, np.ndarray, Any, dict]] = []
    for ref in refs:
        t0 = time.perf_counter()
        try:
            rgb = reader.read(ref)
            intr = prep.camera.for_frame(ref.name, ref.index, (rgb.shape[1], rgb.shape[0]))
            check_size(intr, (rgb.shape[1], rgb.shape[0]), prep.camera.source)
        except (FrameReadError, ValueError) as exc:
            manifest.mark_failed(ref.index, str(exc))
            LOG.warning("frame %s failed: %s", ref.label, exc)
            continue
        dt = time.perf_counter() - t0
        stage["decode"] += dt
        ok.append((ref, rgb, intr, {"decode": dt}))

    per_frame_dets: list[list[InstanceDetection]] = []
    t0 = time.perf_counter()
    if prep.detections is not None:
        kept = []
        for item in ok:
            ref, rgb = item[0], item[1]
            dets = _candidates(prep.detections.for_frame(ref), cfg)
            bad = [d for d in dets if d.mask.shape != rgb.shape[:2]]
            if bad:
                msg = (f"detection masks are {bad[0].mask.shape[1]}x{bad[0].mask.shape[0]} but the frame is "
                       f"{rgb.shape[1]}x{rgb.shape[0]}")
                manifest.mark_failed(ref.index, msg)
                LOG.warning("frame %s failed: %s", ref.label, msg)
                continue
            kept.append(item)
            per_frame_dets.append(dets)
        ok = kept
    elif ok:
        per_frame_dets = [_candidates(dets, cfg) for dets in detector.detect([item[1] for item in ok])]
    t_detect = time.perf_counter() - t0
    stage["detect"] += t_detect

    t0 = time.perf_counter()
    batch = [(rgb, intr, [_to_model_detection(d) for d in dets]) for (ref, rgb, intr, _), dets in zip(ok, per_frame_dets)]
    results: list[list[Any] | Exception] = []
    if batch:
        try:
            results = list(estimator.predict(batch))
        except Exception as exc:  # isolate the frame that breaks the batch, keep the others
            LOG.warning("batched pose inference failed (%s); retrying frame by frame", exc)
            results = []
            for item in batch:
                try:
                    results.append(estimator.predict([item])[0])
                except Exception as frame_exc:  # noqa: BLE001 - recorded per frame
                    results.append(frame_exc)
    t_pose = time.perf_counter() - t0
    stage["pose"] += t_pose

    n_objects = 0
    n_total = max(1, sum(len(d) for d in per_frame_dets))
    t0 = time.perf_counter()
    for (ref, rgb, intr, timings), dets, res in zip(ok, per_frame_dets, results):
        if isinstance(res, Exception):
            manifest.mark_failed(ref.index, f"pose inference failed: {res}")
            continue
        # Per-frame share of the batched stages, proportional to its objects.
        share = len(dets) / n_total
        timings.update(detect=t_detect / max(1, len(ok)), pose=t_pose * share)
        _save_frame_cache(_cache_path(out, ref.index), intr, dets, res, timings)
        manifest.mark_done(ref.index, len(dets), sum(timings.values()))
        n_objects += len(dets)
    stage["write"] += time.perf_counter() - t0
    return n_objects
