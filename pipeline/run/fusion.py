"""``lapose run --fuse``: camera path (``sfm.py``) + sequence fusion (``lapose.fusion``) → world.json.

Decides whether to fuse (``auto``: at least :data:`AUTO_MIN_FRAMES` frames and a camera
that moves; ``on``; ``off``), runs or reuses the SfM (``OUT/cache/sfm/sfm.json``, keyed by
the frames, the camera and the SfM settings, so ``--resume`` after a kill does not redo it),
fuses every track and returns what the runner needs: the world (for ``world.json``) and,
per observation, the pose it writes instead of the per-frame one (``source: "fused"``).
Nothing here raises for bad footage: an SfM that fails, a blank or single frame, repeated
frames — each ends in a message, and the run keeps its per-frame poses.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from lapose.formats.world import World, WorldFrame, WorldObject
from lapose.fusion import FusionConfig, SceneFusion, TrackViews, fuse_scene

from .manifest import config_hash
from .sfm import SfmConfig, SfmResult, load_cached, solve_camera_path

LOG = logging.getLogger("lapose.run")

FUSE_MODES = ("auto", "on", "off")
#: ``--fuse auto`` fuses sequences of at least this many frames (and a moving camera).
AUTO_MIN_FRAMES = 8


@dataclass
class Observation:
    """One per-frame estimate of a track, as the runner has it (raw model output + track scale)."""

    frame: int
    R: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d_frame: float
    sigma2: float


@dataclass
class FusionOutcome:
    """What fusion produced: ``world`` (None when it did not run), per (frame, track) the fused
    pose ``(R, t_norm, s_norm, d, extra)``, and a JSON-able report for the manifest/summary."""

    world: World | None = None
    poses: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, float, dict]] = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    def text(self) -> str:
        r = self.report
        if not r.get("used"):
            return f"fusion: off ({r.get('reason', 'not requested')})"
        sfm = r.get("sfm", {})
        return (f"fusion: {sfm.get('registered', 0)}/{sfm.get('frames', 0)} frames registered, "
                f"{len(r.get('objects', []))} static object(s) fused, {len(r.get('per_frame_tracks', {}))} track(s) "
                f"left per-frame; scale from {r.get('scale_source')}; SfM {sfm.get('seconds', 0):.1f} s"
                + (f" (reused)" if r.get("sfm_reused") else "")
                + "".join(f"\n  fusion note: {m}" for m in r.get("messages", [])))


#: Version of the cached SfM result (``cache/sfm/sfm.json``); a new one redoes older caches.
SFM_CACHE_VERSION = 2


def sfm_key(frame_labels: list[str], K: np.ndarray, config: SfmConfig) -> str:
    """The key of a finished SfM: same frames, same K, same settings → reusable."""
    return config_hash({"frames": frame_labels, "K": np.round(K, 9).tolist(), "sfm": asdict(config),
                        "version": SFM_CACHE_VERSION})


def decide(mode: str, n_frames: int) -> tuple[bool, str]:
    """Whether to attempt SfM at all (before the motion test), and why not."""
    if mode == "off":
        return False, "--fuse off"
    if mode == "auto" and n_frames < AUTO_MIN_FRAMES:
        return False, f"--fuse auto: {n_frames} frame(s) < {AUTO_MIN_FRAMES}"
    if n_frames < 2:
        return False, f"{n_frames} frame: fusion needs a sequence"
    return True, ""


def run_sfm(frames: list[tuple[int, str, Callable[[], np.ndarray]]], K: np.ndarray, work_dir: Path,
            config: SfmConfig) -> tuple[SfmResult, bool]:
    """The SfM of ``frames`` ((index, label, reader)), reused from ``work_dir`` when its key matches."""
    key = sfm_key([label for _, label, _ in frames], K, config)
    cached = load_cached(work_dir, key)
    if cached is not None:
        LOG.info("reusing the finished structure from motion in %s", work_dir)
        return cached, True
    LOG.info("structure from motion on %d frames (pycolmap, CPU)", len(frames))
    return solve_camera_path([(i, read) for i, _, read in frames], K, work_dir, config, key), False


def fuse(mode: str, sfm: SfmResult | None, sfm_reused: bool, skip_reason: str,
         tracks: dict[int, tuple[str, list[Observation]]], track_scales: dict[int, tuple[float, str]],
         frame_images: list[tuple[int, str, int | None]], config: FusionConfig = FusionConfig()) -> FusionOutcome:
    """Fuse the tracks over the SfM cameras.

    ``tracks``: track id → (category, observations); ``track_scales``: track id → (d metres,
    source) from the per-track scale (known sizes already applied); ``frame_images``: every
    input frame as (index, image path relative to OUT, video frame).
    """
    outcome = FusionOutcome(report={"mode": mode, "used": False})
    if sfm is None:
        outcome.report["reason"] = skip_reason
        return outcome
    report = outcome.report
    report.update(sfm=sfm.stats, sfm_reused=sfm_reused, messages=list(sfm.messages),
                  frame_status={str(k): v for k, v in sorted(sfm.frame_status.items()) if v != "registered"})
    if not sfm.ok:
        report["reason"] = "structure from motion gave no usable camera path: " + "; ".join(sfm.messages[-2:])
        (LOG.warning if mode == "on" else LOG.info)("fusion skipped, per-frame poses kept: %s", report["reason"])
        return outcome
    views = []
    for tid, (cat, obs) in sorted(tracks.items()):
        obs = [o for o in obs if o.frame in sfm.cameras and np.all(np.isfinite(o.R)) and np.all(np.isfinite(o.t_norm))]
        if not obs:
            continue
        views.append(TrackViews(tid, cat, np.array([o.frame for o in obs]), np.stack([sfm.cameras[o.frame] for o in obs]),
                                np.stack([o.R for o in obs]), np.stack([o.t_norm for o in obs]),
                                np.stack([o.s_norm for o in obs]), np.array([o.d_frame for o in obs]),
                                np.array([o.sigma2 for o in obs])))
    start = time.perf_counter()
    scene = fuse_scene(sfm.cameras, views, track_scales, config, sfm.points)
    report["used"] = True
    report["scale_source"] = scene.scale.source if scene.scale else "none"
    if scene.scale is not None:
        report["metres_per_sfm_unit"] = scene.scale.metres_per_unit
        report["scale_spread"] = round(scene.scale.spread, 4)
    if scene.message:
        report["messages"].append(scene.message)
    report["support_plane"] = None if scene.plane is None else {
        "inlier_share": round(scene.plane.share, 4), "points": scene.plane.inliers}
    report["objects"] = [o.track.track_id for o in scene.objects]
    report["per_frame_tracks"] = {str(t.track_id): t.reason for t in scene.tracks if not t.static}
    report["tracks"] = {str(t.track_id): t.summary() for t in scene.tracks}
    for t in scene.tracks:
        if not t.static:
            LOG.info("track %d (%s) keeps per-frame poses: %s", t.track_id, t.category, t.reason)
    outcome.world = _world(scene, sfm, frame_images)
    outcome.poses = _fused_poses(scene, tracks)
    report["seconds"] = round(time.perf_counter() - start, 4)
    return outcome


def _world(scene: SceneFusion, sfm: SfmResult, frame_images: list[tuple[int, str, int | None]]) -> World:
    frames = []
    for index, image, video_frame in frame_images:
        T = scene.cameras.get(index)
        frames.append(WorldFrame(index, image, T, video_frame,
                                 sfm.frame_status.get(index, "not registered" if T is None else "registered")))
    objects = []
    for obj in scene.objects:
        t = obj.track
        objects.append(WorldObject(t.track_id, t.category, obj.T_world_obj, obj.size, obj.d,
                                   [int(f) for f in t.frames], "fused", {"fusion": t.summary()}))
    return World(frames, objects, scene.scale.source if scene.scale else "none", dict(sfm.stats),
                 {"metres_per_sfm_unit": None if scene.scale is None else scene.scale.metres_per_unit})


def _fused_poses(scene: SceneFusion, tracks: dict[int, tuple[str, list[Observation]]]) -> dict:
    """Per (frame, track id): the fused world pose seen from that frame's camera."""
    out = {}
    for obj in scene.objects:
        t = obj.track
        residual = dict(zip(t.frames.tolist(), zip(t.centre_residual.tolist(), t.rotation_residual_deg.tolist(),
                                                   t.weights.tolist())))
        for o in tracks[t.track_id][1]:
            T_wc = scene.cameras.get(o.frame)
            if T_wc is None:
                continue
            R_wc, c = T_wc[:3, :3], T_wc[:3, 3]
            R = R_wc.T @ obj.T_world_obj[:3, :3]
            t_cam = R_wc.T @ (obj.T_world_obj[:3, 3] - c)
            info = {"fusion": {"views": int(len(t.frames))}}
            if o.frame in residual:
                e, rot, w = residual[o.frame]
                info["fusion"].update(centre_residual=round(e, 5), rotation_residual_deg=round(rot, 3),
                                      weight=round(w, 4))
            out[(o.frame, t.track_id)] = (R, t_cam / obj.d, t.s_norm, obj.d, info)
    return out
