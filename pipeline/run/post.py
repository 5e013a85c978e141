"""Stage 3 of ``lapose run``: from the caches, the final poses — tracking, re-posing of relabelled
objects, one metric scale per track, smoothing, the SfM camera path and sequence fusion."""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from lapose.categories import category, is_symmetric
from lapose.formats.poses import FramePoses, ModelInfo, PoseFormatError, PoseInstance, check_record

from . import fusion
from .cache import _Cached, _cache_path, _cached_uncertainty, _load_frame_cache
from .detections import InstanceDetection
from .inputs import FrameReader, FrameReadError, FrameRef
from .manifest import RunManifest
from .models import Estimator
from .prepare import PreparedRun, _to_model_detection
from .scale import track_scale
from .sfm import SfmResult
from .smoothing import smooth_track
from .tracking import TrackInput, track_objects

LOG = logging.getLogger("lapose.run")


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


def _load_cached_frames(prep: PreparedRun, manifest: RunManifest, out: Path) -> dict:
    """The per-frame caches of the frames the manifest marks done; an unreadable cache marks its frame failed."""
    cached = {}
    for r in prep.frames:
        if manifest.is_done(r.index):
            try:
                cached[r.index] = _load_frame_cache(_cache_path(out, r.index), r.index)
            except (OSError, ValueError, KeyError) as exc:  # cache deleted or damaged by hand
                manifest.mark_failed(r.index, f"cached result unreadable ({exc}); --resume redoes it")
    return cached


def _track_frames(done: list, cached: dict, cfg):
    """Track the cached detections over ``done`` frames: the tracking result and, per track id, its
    ``(frame index, detection index)`` observations in frame order."""
    step = 4  # masks at 1/4 resolution are plenty for frame-to-frame overlap
    inputs = []
    for r in done:
        c = cached[r.index]
        masks = c.masks(step)
        inputs.append([TrackInput(int(cid), c.bboxes[i], masks[i], float(c.scores[i]))
                       for i, cid in enumerate(c.class_ids)])
    result = track_objects(inputs, [r.index for r in done], cfg.tracker, cfg.min_score)
    if any(result.dropped.values()):
        LOG.info("tracking: %d tracks; dropped detections: %s", result.tracks,
                 ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in result.dropped.items() if v))
    tracks: dict[int, list[tuple[int, int]]] = {}
    for r, frame_ids in zip(done, result.ids):
        for i, tid in enumerate(frame_ids):
            if tid is not None:
                tracks.setdefault(tid, []).append((r.index, i))
    return result, tracks


def _track_poses(tid: int, obs: list[tuple[int, int]], category_id: int, pose, cached: dict, cfg,
                 poses_by_obs: dict, fusion_input: dict, track_scales: dict) -> None:
    """One track: its metric scale, its fusion observations and its smoothed per-frame poses
    (``pose(f, i)`` gives (R, t_norm, s_norm, d, uncertainty) of one observation)."""
    cat_name = category(category_id).name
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
        if detected != category_id:
            info["detected_category"] = category(detected).name  # relabelled by the track's vote
        poses_by_obs[(f, i)] = (R[k], t_norm[k], scale.s_norm, scale.d, info, pose(f, i)[4], "model")


def _failed_frame(prep: PreparedRun, ref, image: str, error: str) -> FramePoses:
    """The record of a frame without a cached result (intrinsics where the camera can give them)."""
    try:
        intr = prep.camera.for_frame(ref.name, ref.index, prep.frame_sizes.get(ref.index, prep.frame_size))
        K, w, h = intr.K, intr.width, intr.height
    except ValueError:
        K, (w, h) = np.eye(3), prep.frame_size
    return FramePoses(ref.index, image, K, w, h, [], ref.video_frame, extra={"status": "failed", "error": error})


def _frame_records(prep: PreparedRun, manifest: RunManifest, out: Path, model_info: ModelInfo, cached: dict,
                   categories: dict, tracks_ids: dict, poses_by_obs: dict):
    """One checked FramePoses per frame (instances sorted by track id), the NOCS pass-through fields and the
    cache index order of the written instances per frame; a frame whose record fails the check is marked failed."""
    frames_out: list[FramePoses] = []
    extras: dict[int, dict] = {}
    orders: dict[int, list[int]] = {}
    failed = manifest.failed()
    for ref in prep.frames:
        image = _rel_image(ref, out)
        if ref.index not in cached:
            frames_out.append(_failed_frame(prep, ref, image, failed.get(ref.index, "not processed")))
            continue
        c = cached[ref.index]
        instances = []
        order = sorted((i for i in range(len(tracks_ids[ref.index])) if (ref.index, i) in poses_by_obs),
                       key=lambda i: tracks_ids[ref.index][i])
        for i in order:
            tid = tracks_ids[ref.index][i]
            R, t_norm, s_norm, d, info, unc, source = poses_by_obs[(ref.index, i)]
            instances.append(PoseInstance(
                track_id=tid, category=category(categories[tid]).name, R=R, t_norm=t_norm, s_norm=s_norm,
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
    return frames_out, extras, orders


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
    cached = _load_cached_frames(prep, manifest, out)
    done = [r for r in prep.frames if r.index in cached]
    result, tracks = _track_frames(done, cached, cfg)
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
        _track_poses(tid, obs, result.categories[tid], pose, cached, cfg, poses_by_obs, fusion_input, track_scales)

    fused = fusion.fuse(cfg.fuse, sfm, sfm_reused, skip_reason, fusion_input, track_scales,
                        [(r.index, _rel_image(r, out), r.video_frame) for r in prep.frames], cfg.fusion)
    _apply_fusion(fused, tracks, poses_by_obs)
    tracks_ids = dict(zip([r.index for r in done], result.ids))
    frames_out, extras, orders = _frame_records(prep, manifest, out, model_info, cached, result.categories,
                                                tracks_ids, poses_by_obs)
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
