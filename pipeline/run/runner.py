"""``lapose run`` orchestration: validate, infer per chunk of frames, then build the outputs.

1. **Validate** everything before any work: frames, camera, detections file or detector
   checkpoint, pose checkpoint, options.  Bad input raises ``ValueError`` / ``FileNotFoundError``.
2. **Infer** in fixed chunks of ``chunk_frames`` frames: decode, detect (or read the
   detections file), then one batched LaPose call over every object of the chunk.  Each
   frame's raw result is cached atomically under ``OUT/cache/frames/`` and the manifest
   records the chunk as done.  Chunks are fixed by frame index, so a resumed run batches
   exactly as an uninterrupted one and produces the same numbers.  A frame that cannot be
   decoded (or whose detections do not fit it) is recorded as failed; the run goes on.
3. **Post-process** from the caches (cheap, always redone): tracking that repairs detector
   noise (:func:`.tracking.track_objects`: duplicates merged, one category per track by vote,
   short-lived and never-confident tracks dropped; an object whose detection was relabelled by
   the vote is estimated again with its track's category), one metric scale per track, optional smoothing, then ``poses.jsonl`` (through :mod:`lapose.formats.poses`),
   the BOP/NOCS exports, overlays, the overlay video and the summary.
"""
from __future__ import annotations

import io
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import cv2
import numpy as np
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from lapose import __version__
from lapose.categories import CATEGORIES, category, is_symmetric
from lapose.formats import bop
from lapose.formats.atomic import atomic_write_bytes
from lapose.formats.poses import FramePoses, ModelInfo, PoseFormatError, PoseInstance, check_record, write_poses

from . import exports, fusion, overlays
from .camera import CameraModel, check_size, resolve_camera
from .config import RunConfig
from . import models
from .models import Estimator, InstanceDetector, bundled_scale_checkpoint, load_detector, load_estimator, resolve_checkpoint
from lapose.formats.world import WORLD_FILE, write_world
from lapose.fusion import FusionConfig

from .detections import DetectionSet, InstanceDetection, load_detections, load_gt_detections
from .inputs import (MAX_FRAME_PIXELS, FrameReader, FrameReadError, FrameRef, frame_key, frame_size, list_frames,
                     video_truncation_warning)
from .manifest import RunManifest, atomic_write_json, check_output, file_sha256, prepare_output
from .scale import KnownSize, track_scale
from .sfm import SfmConfig, SfmResult
from .smoothing import smooth_track
from .tracking import TrackerConfig, TrackInput, merge_duplicates, track_objects

LOG = logging.getLogger("lapose.run")

DETECTIONS_HELP = ("give --detections FILE (COCO instance JSON with masks, or a NOCS/DualPoseNet results pkl "
                   "or folder of them), --gt-masks (generated sequences), or --detector CKPT (train one with "
                   "`lapose train-detector --data DIR "
                   "--out DIR`)")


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


# ---------------------------------------------------------------------------- caches
def _cache_path(out: Path, index: int) -> Path:
    return out / "cache" / "frames" / f"{index:06d}.npz"


def _save_frame_cache(path: Path, intr, dets: list[InstanceDetection], poses: list[Any],
                      timings: dict[str, float]) -> None:
    """Per-frame raw result (detections + model outputs), one atomic npz."""
    n = len(dets)
    h, w = int(intr.height), int(intr.width)
    streams = sorted({k for p in poses for k in (p.uncertainty or {})})
    arrays = {
        "K": intr.K, "size_hw": np.array([h, w]),
        "class_ids": np.array([d.class_id for d in dets], np.int64),
        "bboxes": np.array([d.bbox for d in dets], np.int64).reshape(n, 4),
        "scores": np.array([d.score for d in dets], np.float64),
        "masks": np.packbits(np.array([d.mask for d in dets], bool).reshape(n, -1), axis=1) if n
        else np.zeros((0, 0), np.uint8),
        "R": np.array([np.asarray(p.R, np.float64) for p in poses]).reshape(n, 3, 3),
        "t_norm": np.array([np.asarray(p.t_norm, np.float64) for p in poses]).reshape(n, 3),
        "s_norm": np.array([np.asarray(p.s_norm, np.float64) for p in poses]).reshape(n, 3),
        "d": np.array([float(p.d) for p in poses], np.float64),
        "streams": np.array(streams, dtype="U16"),
        "uncertainty": np.array([[float((p.uncertainty or {}).get(s, np.nan)) for s in streams] for p in poses],
                                np.float64).reshape(n, len(streams)),
        "timings": np.array([timings.get(k, 0.0) for k in ("decode", "detect", "pose")]),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


@dataclass
class _Cached:
    index: int
    K: np.ndarray
    hw: tuple[int, int]
    class_ids: np.ndarray
    bboxes: np.ndarray
    scores: np.ndarray
    packed_masks: np.ndarray
    R: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d: np.ndarray
    streams: list[str]
    uncertainty: np.ndarray
    timings: np.ndarray

    def masks(self, step: int = 1) -> list[np.ndarray]:
        h, w = self.hw
        return [np.unpackbits(p, count=h * w).reshape(h, w).astype(bool)[::step, ::step] for p in self.packed_masks]


def _load_frame_cache(path: Path, index: int) -> _Cached:
    with np.load(path) as z:
        h, w = (int(v) for v in z["size_hw"])
        return _Cached(index, z["K"], (h, w), z["class_ids"], z["bboxes"], z["scores"], z["masks"], z["R"],
                       z["t_norm"], z["s_norm"], z["d"], [str(s) for s in z["streams"]], z["uncertainty"],
                       z["timings"])


# ---------------------------------------------------------------------------- setup
def _frame_sizes(frames: list[FrameRef]) -> dict[int, tuple[int, int]]:
    """(width, height) of every frame whose header can be read (images: header only; a video: once).

    A frame whose header cannot be read is left out (it is recorded as failed when decoded);
    when none can be read, or a frame is too large to process, it is an error.
    """
    sizes: dict[int, tuple[int, int]] = {}
    errors = []
    with FrameReader() as reader:
        video_size = None
        for ref in frames:
            if ref.video_frame is not None and video_size is not None:
                sizes[ref.index] = video_size
                continue
            try:
                sizes[ref.index] = frame_size(ref, reader)
            except FrameReadError as exc:
                errors.append(str(exc))
                continue
            if ref.video_frame is not None:
                video_size = sizes[ref.index]
            w, h = sizes[ref.index]
            if w * h > MAX_FRAME_PIXELS:
                raise ValueError(f"frame {ref.label} is {w}x{h} ({w * h / 1e6:.0f} megapixels); frames above "
                                 f"{MAX_FRAME_PIXELS / 1e6:.0f} megapixels are refused (memory): downscale the "
                                 f"footage and its camera file first")
    if not sizes:
        raise ValueError(f"none of the {len(frames)} frames can be read: {errors[0]}")
    return sizes


def validate_options(cfg: RunConfig) -> None:
    """Reject option values that make no sense (NaN, infinities, out of range), naming the option."""
    def finite(value: float | None, option: str) -> None:
        if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ValueError(f"{option} must be a finite number, got {value!r}")

    finite(cfg.smooth_sigma, "--smooth")
    if cfg.smooth_sigma < 0:
        raise ValueError(f"--smooth must be >= 0 frames, got {cfg.smooth_sigma}")
    finite(cfg.fps, "--fps")
    if cfg.fps is not None and not 0 < cfg.fps <= 1000:
        raise ValueError(f"--fps must be in (0, 1000] frames per second, got {cfg.fps}")
    finite(cfg.fov, "--fov")
    if cfg.fov is not None and not 0 < cfg.fov < 180:
        raise ValueError(f"--fov must be a horizontal field of view in (0, 180) degrees, got {cfg.fov}")
    finite(cfg.min_score, "--min-score")
    if not 0.0 <= cfg.min_score <= 1.0:
        raise ValueError(f"--min-score must be in [0, 1], got {cfg.min_score}")
    if cfg.chunk_frames < 1 or cfg.batch_size < 1:
        raise ValueError("--chunk-frames and --batch-size must be at least 1")
    if cfg.bop_scene_id < 0:
        raise ValueError(f"--bop-scene-id must be >= 0, got {cfg.bop_scene_id}")
    if cfg.progress not in ("auto", "bar", "log", "none"):
        raise ValueError(f"--progress must be one of auto, bar, log, none, got {cfg.progress!r}")
    if cfg.resume and cfg.overwrite:
        raise ValueError("give either --resume or --overwrite, not both")
    if cfg.camera is not None and cfg.fov is not None:
        raise ValueError("give either --camera or --fov, not both")
    if sum([cfg.detections is not None, cfg.detector is not None, cfg.gt_masks]) > 1:
        raise ValueError("give only one of --detections, --detector and --gt-masks")
    if not cfg.out:
        raise ValueError("--out is required (the folder that receives every output)")


def planned_outputs(cfg: RunConfig, frames: list[FrameRef]) -> list[str]:
    """Every file (relative to OUT) a run of ``frames`` with ``cfg`` may write: the manifest's ownership list."""
    paths = ["manifest.json", "poses.jsonl", "summary.json", "exports/bop_results.csv",
             "exports/bop_results_bop19.csv"]
    for ref in frames:
        paths.append(_cache_path(Path(), ref.index).as_posix())
        paths.append(f"exports/nocs/results_{ref.name}.pkl")
        if cfg.overlays:
            paths.append(f"overlays/{ref.name}.png")
            if cfg.heatmap:
                paths.append(f"heatmaps/{ref.name}.png")
    if cfg.overlays and cfg.video:
        paths.append("overlay.mp4")
    if cfg.blend:
        paths += ["scene.blend", "scene.blend1"]
    if cfg.fuse != "off":  # sequence fusion: the world and the cached camera path (COLMAP's scratch files go)
        paths += [WORLD_FILE, "cache/sfm/sfm.json"]
    return sorted(set(paths))


def _to_model_detection(det: InstanceDetection):
    from lapose.model.inference import Detection

    return Detection(class_id=int(det.class_id), bbox=np.asarray(det.bbox, np.int64), mask=det.mask,
                     score=float(det.score))


# ---------------------------------------------------------------------------- the run
@dataclass
class PreparedRun:
    """Validated inputs of a run (the result of :func:`prepare_run`)."""

    config: RunConfig
    frames: list[FrameRef]
    frame_size: tuple[int, int]  # of the first readable frame
    camera: CameraModel
    detections: DetectionSet | None
    checkpoint: str
    scale_checkpoint: str | None
    detector_checkpoint: str | None
    inference: dict
    post: dict
    outputs: list[str] = field(default_factory=list)
    frame_sizes: dict[int, tuple[int, int]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _check_frame_cameras(camera: CameraModel, frames: list[FrameRef], sizes: dict[int, tuple[int, int]]) -> None:
    """Every frame has intrinsics for its own size (mixed sizes: a fixed K fits only its size)."""
    for ref in frames:
        if ref.index not in sizes:
            continue
        intr = camera.for_frame(ref.name, ref.index, sizes[ref.index])
        try:
            check_size(intr, sizes[ref.index], camera.source)
        except ValueError as exc:
            raise ValueError(f"frame {ref.label}: {exc}") from None


def prepare_run(cfg: RunConfig) -> PreparedRun:
    """Check every input of ``cfg`` and resolve defaults; raises before any output is written.

    Checked here: options, the output folder (see :func:`.manifest.check_output`), every
    frame's header and camera, the detections or checkpoints.
    """
    validate_options(cfg)
    if cfg.fuse not in fusion.FUSE_MODES:
        raise ValueError(f"--fuse must be one of {', '.join(fusion.FUSE_MODES)}, got {cfg.fuse!r}")
    frames = list_frames(cfg.input)
    outputs = planned_outputs(cfg, frames)
    check_output(cfg.out, outputs, cfg.resume, cfg.overwrite)
    warnings = [w for w in (video_truncation_warning(frames),) if w]
    for warning in warnings:
        LOG.warning("%s", warning)
    sizes = _frame_sizes(frames)
    size = sizes[min(sizes)]
    camera = resolve_camera(cfg.camera, cfg.fov, cfg.input, size)
    _check_frame_cameras(camera, frames, sizes)
    detections = None
    detector_ckpt = None
    if cfg.gt_masks:
        detections = load_gt_detections(frames)
    elif cfg.detections is not None:
        detections = load_detections(cfg.detections, frames)
        if detections.frame_size is not None and detections.frame_size != size:
            raise ValueError(f"detections {cfg.detections!r} have {detections.frame_size[0]}x"
                             f"{detections.frame_size[1]} masks but the frames are {size[0]}x{size[1]}")
        if not detections.loaders:
            raise ValueError(f"detections {cfg.detections!r} hold no instance of the six categories "
                             f"({', '.join(CATEGORIES)}) for any input frame")
    else:
        detector_ckpt = resolve_checkpoint(cfg.detector, models.DEFAULT_DETECTOR_CHECKPOINTS, "detector", DETECTIONS_HELP)
    checkpoint = resolve_checkpoint(cfg.checkpoint, models.DEFAULT_POSE_CHECKPOINTS, "pose",
                                    "give one with --ckpt CKPT (see docs/pipeline.md)")
    scale_checkpoint = cfg.scale_checkpoint
    if scale_checkpoint is not None and not os.path.isfile(scale_checkpoint):
        raise FileNotFoundError(f"scale checkpoint {scale_checkpoint!r} does not exist")
    if scale_checkpoint is None and cfg.checkpoint is None:  # the bundled model: use its bundled scale net
        scale_checkpoint = bundled_scale_checkpoint()
    inference = {
        "input": os.path.abspath(cfg.input) if "*" not in cfg.input else cfg.input,
        "camera": camera.to_dict(),
        "detections": None if cfg.detections is None else {"path": os.path.abspath(cfg.detections),
                                                            "sha256": file_sha256(cfg.detections)},
        "gt_masks": cfg.gt_masks,
        "detector": None if detector_ckpt is None else {"path": os.path.abspath(detector_ckpt),
                                                        "sha256": file_sha256(detector_ckpt)},
        "model": {"path": os.path.abspath(checkpoint), "sha256": file_sha256(checkpoint)},
        "scale_model": None if scale_checkpoint is None else {
            "path": os.path.abspath(scale_checkpoint), "sha256": file_sha256(scale_checkpoint)},
        "min_score": cfg.min_score,
        "candidates": {"low_score": candidate_floor(cfg), "merge_iou": cfg.tracker.merge_iou,
                       "merge_containment": cfg.tracker.merge_containment},
        "chunk_frames": cfg.chunk_frames,
        "batch_size": cfg.batch_size,
    }
    post = {
        "object_sizes": {k: v.to_text() for k, v in sorted(cfg.object_sizes.items())},
        "track_sizes": {str(k): v.to_text() for k, v in sorted(cfg.track_sizes.items())},
        "smooth_sigma": cfg.smooth_sigma, "tracker": asdict(cfg.tracker),
        "overlays": cfg.overlays, "video": cfg.video, "heatmap": cfg.heatmap, "bop_scene_id": cfg.bop_scene_id,
        "fuse": cfg.fuse, "fusion": asdict(cfg.fusion), "sfm": asdict(cfg.sfm),
    }
    return PreparedRun(cfg, frames, size, camera, detections, checkpoint, scale_checkpoint, detector_ckpt,
                       inference, post, outputs, sizes, warnings)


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


def candidate_floor(cfg: RunConfig) -> float:
    """Least detection score that is posed at all: ``--min-score``, or the tracker's lower hysteresis score."""
    return min(cfg.min_score, cfg.tracker.low_score)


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


# ---------------------------------------------------------------------------- post stage
def _rel_image(ref: FrameRef, out: Path) -> str:
    path = os.path.abspath(ref.path)
    try:
        return os.path.relpath(path, os.path.abspath(out))
    except ValueError:  # another drive on Windows
        return path


def camera_path(prep: PreparedRun, manifest: RunManifest, out: Path) -> tuple[SfmResult | None, bool, str]:
    """The SfM of the run's frames when fusion is wanted: (result or None, reused, why not)."""
    cfg = prep.config
    wanted, reason = fusion.decide(cfg.fuse, len(prep.frames))
    if not wanted:
        return None, False, reason
    try:
        Ks = {tuple(np.round(prep.camera.for_frame(r.name, r.index).K, 9).ravel()) for r in prep.frames}
    except ValueError as exc:
        return None, False, f"no intrinsics for every frame ({exc})"
    if len(Ks) != 1:
        return None, False, "the intrinsics change between frames (fusion needs one camera)"
    K = prep.camera.for_frame(prep.frames[0].name, prep.frames[0].index).K
    reader = FrameReader()
    try:
        frames = [(r.index, r.label, (lambda r=r: reader.read(r))) for r in prep.frames]
        result, reused = fusion.run_sfm(frames, K, out / "cache" / "sfm", cfg.sfm)
    finally:
        reader.close()
    return result, reused, ""


def build_poses(prep: PreparedRun, manifest: RunManifest, out: Path, model_info: ModelInfo, estimator: Estimator,
                sfm: SfmResult | None = None, sfm_reused: bool = False, skip_reason: str = "--fuse off",
                ) -> tuple[list[FramePoses], int, dict[int, dict], dict[int, list[int]], fusion.FusionOutcome]:
    """Tracking, per-track scale, smoothing and sequence fusion over the cached frames → one FramePoses per frame.

    Detections whose category the track vote changed are posed again by ``estimator`` with the
    track's category (the pose network is category-aware).  Also returns the NOCS pass-through
    fields per frame, per frame the cache index of each written instance (instances are written
    sorted by track id), and the fusion outcome (world + report; ``sfm`` None: no fusion,
    ``skip_reason`` says why).
    """
    cfg = prep.config
    cached = {}
    for r in prep.frames:
        if manifest.is_done(r.index):
            try:
                cached[r.index] = _load_frame_cache(_cache_path(out, r.index), r.index)
            except (OSError, ValueError, KeyError) as exc:  # cache deleted or damaged by hand
                manifest.mark_failed(r.index, f"cached result unreadable ({exc}); --resume redoes it")
    done = [r for r in prep.frames if r.index in cached]
    step = 4  # masks at 1/4 resolution are plenty for frame-to-frame overlap
    inputs = []
    for r in done:
        c = cached[r.index]
        masks = c.masks(step)
        inputs.append([TrackInput(int(cid), c.bboxes[i], masks[i], float(c.scores[i]))
                       for i, cid in enumerate(c.class_ids)])
    result = track_objects(inputs, [r.index for r in done], cfg.tracker, cfg.min_score)
    ids = result.ids
    if any(result.dropped.values()):
        LOG.info("tracking: %d tracks; dropped detections: %s", result.tracks,
                 ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in result.dropped.items() if v))

    # Gather per-track observations in frame order.
    tracks: dict[int, list[tuple[int, int]]] = {}
    for r, frame_ids in zip(done, ids):
        for i, tid in enumerate(frame_ids):
            if tid is not None:
                tracks.setdefault(tid, []).append((r.index, i))
    relabelled = [(f, i, result.categories[tid]) for tid, obs in tracks.items() for f, i in obs
                  if int(cached[f].class_ids[i]) != result.categories[tid]]
    redone = _repose(prep, estimator, cached, relabelled)
    pose = lambda f, i: redone.get((f, i)) or (cached[f].R[i], cached[f].t_norm[i], cached[f].s_norm[i],  # noqa: E731
                                               float(cached[f].d[i]), _cached_uncertainty(cached[f], i))
    # (R, t_norm, s_norm, d, extra, uncertainty, source) per observation
    poses_by_obs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, float, dict, dict, str]] = {}
    fusion_input: dict[int, tuple[str, list[fusion.Observation]]] = {}
    track_scales: dict[int, tuple[float, str]] = {}
    for tid, obs in tracks.items():
        cat_name = category(result.categories[tid]).name
        d_frames = np.array([pose(f, i)[3] for f, i in obs])
        s_frames = np.array([pose(f, i)[2] for f, i in obs])
        scale = track_scale(tid, cat_name, d_frames, s_frames, cfg.object_sizes, cfg.track_sizes)
        track_scales[tid] = (scale.d, scale.source)
        fusion_input[tid] = (cat_name, [fusion.Observation(f, *pose(f, i)[:3], pose(f, i)[3], _sigma2(pose(f, i)[4]))
                                        for f, i in obs])
        R = np.array([pose(f, i)[0] for f, i in obs])
        t_norm = np.array([pose(f, i)[1] for f, i in obs])
        if cfg.smooth_sigma > 0:
            R, t_norm = smooth_track(np.array([f for f, _ in obs]), R, t_norm, cfg.smooth_sigma,
                                     is_symmetric(cat_name))
        for k, (f, i) in enumerate(obs):
            if not (np.all(np.isfinite(R[k])) and np.all(np.isfinite(t_norm[k]))):
                LOG.warning("frame %d: dropping a %s whose predicted pose is not finite", f, cat_name)
                continue
            d_frame = pose(f, i)[3]
            info = {"d_frame": d_frame if np.isfinite(d_frame) else None, "scale_source": scale.source,
                    "scale_spread": None if not np.isfinite(scale.spread) else round(scale.spread, 6),
                    "track_frames": scale.frames}
            detected = int(cached[f].class_ids[i])
            if detected != result.categories[tid]:
                info["detected_category"] = category(detected).name  # relabelled by the track's vote
            poses_by_obs[(f, i)] = (R[k], t_norm[k], scale.s_norm, scale.d, info, pose(f, i)[4], "model")

    fused = fusion.fuse(cfg.fuse, sfm, sfm_reused, skip_reason, fusion_input, track_scales,
                        [(r.index, _rel_image(r, out), r.video_frame) for r in prep.frames], cfg.fusion)
    _apply_fusion(fused, tracks, poses_by_obs)

    frames_out: list[FramePoses] = []
    extras: dict[int, dict] = {}
    orders: dict[int, list[int]] = {}
    failed = manifest.failed()
    tracks_ids = dict(zip([r.index for r in done], ids))
    for ref in prep.frames:
        image = _rel_image(ref, out)
        if ref.index not in cached:
            try:
                intr = prep.camera.for_frame(ref.name, ref.index, prep.frame_sizes.get(ref.index, prep.frame_size))
                K, w, h = intr.K, intr.width, intr.height
            except ValueError:
                K, (w, h) = np.eye(3), prep.frame_size
            frames_out.append(FramePoses(ref.index, image, K, w, h, [], ref.video_frame,
                                         extra={"status": "failed", "error": failed.get(ref.index, "not processed")}))
            continue
        c = cached[ref.index]
        instances = []
        order = sorted((i for i in range(len(tracks_ids[ref.index])) if (ref.index, i) in poses_by_obs),
                       key=lambda i: tracks_ids[ref.index][i])
        for i in order:
            tid = tracks_ids[ref.index][i]
            R, t_norm, s_norm, d, info, unc, source = poses_by_obs[(ref.index, i)]
            instances.append(PoseInstance(
                track_id=tid, category=category(result.categories[tid]).name, R=R, t_norm=t_norm, s_norm=s_norm,
                d=d, score=float(np.clip(c.scores[i], 0.0, 1.0)), bbox=c.bboxes[i].astype(np.float64),
                uncertainty=unc or None, source=source, model=model_info, extra=info))
        record = FramePoses(ref.index, image, c.K, c.hw[1], c.hw[0], instances, ref.video_frame,
                            extra={"status": "done"})
        try:
            check_record(record.to_json(), where=f"frame {ref.index}")
        except PoseFormatError as exc:  # e.g. a degenerate prediction: keep the run, report the frame
            manifest.mark_failed(ref.index, f"invalid pose output: {exc}")
            LOG.warning("frame %s failed: %s", ref.label, exc)
            frames_out.append(FramePoses(ref.index, image, c.K, c.hw[1], c.hw[0], [], ref.video_frame,
                                         extra={"status": "failed", "error": str(exc)[:500]}))
            continue
        orders[ref.index] = order
        frames_out.append(record)
        if prep.detections is not None:
            extras[ref.index] = prep.detections.extras_for(ref)
    return frames_out, len(tracks), extras, orders, fused


def _sigma2(uncertainty: dict[str, float]) -> float:
    """Mean predicted σ² over an instance's streams (NaN when none), the fusion weight's input."""
    values = [v for v in uncertainty.values() if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def _apply_fusion(fused: fusion.FusionOutcome, tracks: dict[int, list[tuple[int, int]]],
                  poses_by_obs: dict[tuple[int, int], tuple]) -> None:
    """Replace the per-frame poses of fused tracks by the fused one (the per-frame estimate goes
    under ``extra.per_frame``); frames of a fused track without a camera keep their own rotation
    and t_norm but take the fused scale and shape, so the object keeps one size."""
    fused_scale = {tid: (s_norm, d) for (_, tid), (_, _, s_norm, d, _) in fused.poses.items()}
    for tid, obs in tracks.items():
        if tid not in fused_scale:
            continue
        for f, i in obs:
            if (f, i) not in poses_by_obs:
                continue
            R, t_norm, s_norm, d, info, unc, _ = poses_by_obs[(f, i)]
            per_frame = {"R": np.asarray(R).tolist(), "t_norm": np.asarray(t_norm).tolist(),
                         "s_norm": np.asarray(s_norm).tolist(), "d": float(d)}
            if (f, tid) in fused.poses:
                R_f, t_norm_f, s_norm_f, d_f, extra = fused.poses[(f, tid)]
                poses_by_obs[(f, i)] = (R_f, t_norm_f, s_norm_f, d_f,
                                        {**info, **extra, "scale_source": fused.report.get("scale_source"),
                                         "per_frame": per_frame}, unc, "fused")
            else:
                s_norm_f, d_f = fused_scale[tid]
                poses_by_obs[(f, i)] = (R, t_norm, s_norm_f, d_f,
                                        {**info, "fusion": {"note": "frame without camera: per-frame pose, fused size"},
                                         "per_frame": per_frame}, unc, "model")


def _cached_uncertainty(c: _Cached, i: int) -> dict[str, float]:
    return {s: float(c.uncertainty[i, j]) for j, s in enumerate(c.streams) if np.isfinite(c.uncertainty[i, j])}


def _repose(prep: PreparedRun, estimator: Estimator, cached: dict[int, _Cached],
            items: list[tuple[int, int, int]]) -> dict[tuple[int, int], tuple]:
    """Pose again the cached detections ``(frame, index, class_id)`` with a new category.

    Returns ``(frame, index) → (R, t_norm, s_norm, d, uncertainty)``; a frame that can no longer be read,
    or whose new pose inference fails, keeps its cached poses (a warning says so).
    """
    if not items:
        return {}
    refs = {r.index: r for r in prep.frames}
    by_frame: dict[int, list[tuple[int, int]]] = {}
    for f, i, cid in items:
        by_frame.setdefault(f, []).append((i, cid))
    out: dict[tuple[int, int], tuple] = {}
    frames = sorted(by_frame)
    chunk = prep.config.chunk_frames
    with FrameReader() as reader:
        for start in range(0, len(frames), chunk):
            batch, keys = [], []
            for f in frames[start:start + chunk]:
                c = cached[f]
                try:
                    rgb = reader.read(refs[f])
                except FrameReadError as exc:
                    LOG.warning("frame %s: cannot re-read it to pose relabelled objects (%s); cached poses kept",
                                refs[f].label, exc)
                    continue
                intr = prep.camera.for_frame(refs[f].name, refs[f].index)
                masks = c.masks()
                dets = [_to_model_detection(InstanceDetection(cid, c.bboxes[i], masks[i], float(c.scores[i])))
                        for i, cid in by_frame[f]]
                batch.append((rgb, intr, dets))
                keys.append([(f, i) for i, _ in by_frame[f]])
            if not batch:
                continue
            try:
                predicted = estimator.predict(batch)
            except Exception as exc:  # noqa: BLE001 - the cached poses are still a usable answer
                LOG.warning("posing relabelled objects again failed (%s); their cached poses are kept", exc)
                continue
            for frame_keys, poses in zip(keys, predicted):
                for key, p in zip(frame_keys, poses):
                    out[key] = (np.asarray(p.R, np.float64), np.asarray(p.t_norm, np.float64),
                                np.asarray(p.s_norm, np.float64), float(p.d),
                                {k: float(v) for k, v in (p.uncertainty or {}).items() if np.isfinite(v)})
    return out


def write_exports(prep: PreparedRun, manifest: RunManifest, out: Path, frames_poses: list[FramePoses],
                  extras: dict[int, dict]) -> None:
    done = [fp for fp in frames_poses if manifest.is_done(fp.frame)]
    refs = {r.index: r for r in prep.frames}
    im_ids = {fp.frame: int(refs[fp.frame].name) if refs[fp.frame].name.isdigit() else fp.frame for fp in done}
    times = {fp.frame: float((manifest.frame_record(fp.frame) or {}).get("seconds", -1.0)) for fp in done}
    bop.write_bop_csv(out / "exports", done, im_ids, prep.config.bop_scene_id, times)
    exports.write_nocs_results(out / "exports" / "nocs", done, {fp.frame: refs[fp.frame].name for fp in done},
                               extras)


def write_overlays(prep: PreparedRun, manifest: RunManifest, out: Path, frames_poses: list[FramePoses],
                   orders: dict[int, list[int]]) -> None:
    cfg = prep.config
    refs = {r.index: r for r in prep.frames}
    written: list[Path] = []
    heat_range = None
    if cfg.heatmap:
        values = [inst.uncertainty_score() for fp in frames_poses for inst in fp.instances if inst.uncertainty]
        heat_range = (float(np.min(values)), float(np.max(values))) if values else None
    with FrameReader() as reader:
        for fp in frames_poses:
            if not manifest.is_done(fp.frame):
                continue
            ref = refs[fp.frame]
            try:
                rgb = reader.read(ref)
            except FrameReadError:
                continue
            path = out / "overlays" / f"{ref.name}.png"
            overlays.write_png(path, overlays.draw_frame(rgb, fp))
            written.append(path)
            if heat_range is not None:
                cached = _load_frame_cache(_cache_path(out, fp.frame), fp.frame)
                masks = cached.masks()
                overlays.write_png(out / "heatmaps" / f"{ref.name}.png",
                                   overlays.draw_heatmap(rgb, fp, [masks[j] for j in orders[fp.frame]], heat_range))
    if cfg.video and written:
        fps = cfg.fps or _source_fps(prep.frames) or 10.0
        overlays.write_video(out / "overlay.mp4", written, fps)


def _source_fps(frames: list[FrameRef]) -> float | None:
    if frames and frames[0].video_frame is not None:
        cap = cv2.VideoCapture(frames[0].path)
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        return float(fps) if fps and fps > 0 else None
    return None
