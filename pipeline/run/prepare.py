"""Stage 1 of ``lapose run``: validate everything before any work (frames, camera, detections or detector,
checkpoints, options, output folder) and plan the run (:class:`PreparedRun`).  Bad input raises
``ValueError`` / ``FileNotFoundError`` naming the file and the field."""
from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lapose.categories import CATEGORIES
from lapose.formats import instance_masks
from lapose.formats.world import WORLD_FILE

from . import fusion
from . import models
from .cache import _cache_path
from .camera import CameraModel, check_size, resolve_camera
from .config import RunConfig
from .detections import DetectionSet, InstanceDetection, load_detections, load_gt_detections
from .inputs import (MAX_FRAME_PIXELS, FrameReader, FrameReadError, FrameRef, frame_size, list_frames,
                     video_truncation_warning)
from .manifest import check_output, file_sha256
from .models import bundled_scale_checkpoint, resolve_checkpoint

LOG = logging.getLogger("lapose.run")


DETECTIONS_HELP = ("give --detections FILE (COCO instance JSON with masks, or a NOCS/DualPoseNet results pkl "
                   "or folder of them), --gt-masks (generated sequences), or --detector CKPT (train one with "
                   "`lapose train-detector --data DIR "
                   "--out DIR`)")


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
        paths.append(instance_masks.mask_path(Path(), ref.index).as_posix())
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


def candidate_floor(cfg: RunConfig) -> float:
    """Least detection score that is posed at all: ``--min-score``, or the tracker's lower hysteresis score."""
    return min(cfg.min_score, cfg.tracker.low_score)
