"""Stage 4 of ``lapose run``: the exports (BOP CSV, NOCS results), the instance masks and the overlays /
overlay video."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lapose.formats import bop, instance_masks
from lapose.formats.poses import FramePoses

from . import exports, overlays
from .cache import _cache_path, _load_frame_cache
from .inputs import FrameReader, FrameReadError, FrameRef
from .manifest import RunManifest
from .prepare import PreparedRun


def write_exports(prep: PreparedRun, manifest: RunManifest, out: Path, frames_poses: list[FramePoses],
                  extras: dict[int, dict]) -> None:
    done = [fp for fp in frames_poses if manifest.is_done(fp.frame)]
    refs = {r.index: r for r in prep.frames}
    im_ids = {fp.frame: int(refs[fp.frame].name) if refs[fp.frame].name.isdigit() else fp.frame for fp in done}
    times = {fp.frame: float((manifest.frame_record(fp.frame) or {}).get("seconds", -1.0)) for fp in done}
    bop.write_bop_csv(out / "exports", done, im_ids, prep.config.bop_scene_id, times)
    exports.write_nocs_results(out / "exports" / "nocs", done, {fp.frame: refs[fp.frame].name for fp in done},
                               extras)


def write_instance_masks(prep: PreparedRun, manifest: RunManifest, out: Path, frames_poses: list[FramePoses],
                         orders: dict[int, list[int]]) -> None:
    """``OUT/masks/NNNNNN.png`` for every done frame (:mod:`lapose.formats.instance_masks`): each written
    instance's detection mask under its track id; the mask files of the run's other frames are removed."""
    done = set()
    for fp in frames_poses:
        if not manifest.is_done(fp.frame) or fp.frame not in orders:
            continue
        cached = _load_frame_cache(_cache_path(out, fp.frame), fp.frame)
        masks = cached.masks()
        by_track = {inst.track_id: masks[j] for inst, j in zip(fp.instances, orders[fp.frame])}
        scores = {inst.track_id: float(cached.scores[j]) for inst, j in zip(fp.instances, orders[fp.frame])}
        instance_masks.write_frame_masks(out, fp.frame, by_track, scores, size_hw=tuple(cached.hw))
        done.add(fp.frame)
    instance_masks.remove_frame_masks(out, [r.index for r in prep.frames if r.index not in done])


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
