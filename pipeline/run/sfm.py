"""The camera's path from the frames: structure from motion with pycolmap and the known K.

Frames are decoded with the pipeline's reader (so video, EXR and 16-bit input work like
everywhere else) and written as 8-bit PNGs under a work folder, named by frame index.
Exact repeats of the previous distinct frame (a video that stutters, a held shot) are
not given to COLMAP — a zero baseline breaks its two-view geometry — and take the pose of
the frame they repeat.  Then: SIFT on the CPU, exhaustive matching for short sequences and
sequential matching (plus quadratic overlap) for long ones, incremental mapping with the
intrinsics held fixed.  The largest reconstruction wins.

What can go wrong is reported per frame and in ``SfmResult.messages``: frames with few
features (a blank wall), frames that did not register, a sequence without an initial pair,
and a path that barely moves (pure rotation: camera displacement below ``min_motion`` of
the scene depth), for which the reconstruction is not trusted.  The caller falls back to
per-frame poses for whatever has no camera.

Camera poses are OpenCV camera-to-world 4×4 in the reconstruction's arbitrary unit.
COLMAP's pixel centres are at +0.5 from OpenCV's, so cx, cy are shifted by half a pixel.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from lapose.formats.atomic import atomic_write_json
from lapose.fusion import camera_motion

#: Result file under the work folder; its ``key`` must match for a resume to reuse it.
RESULT_NAME = "sfm.json"
#: 3D points kept for the support-plane fit of the fusion.
MAX_POINTS = 4000


@dataclass(frozen=True)
class SfmConfig:
    """SfM settings.  ``threads``: CPU threads (-1 = all); ``max_features``: SIFT features per
    image; ``first_octave`` 0 keeps SIFT at the image resolution (-1, COLMAP's default, doubles
    it: ~3× slower, no gain on 640×480 frames in our measurements); ``exhaustive_up_to``: frames
    matched all-against-all, longer sequences are matched sequentially with ``overlap``;
    ``min_features``: fewer keypoints mark a frame as featureless; ``min_motion``: camera
    displacement / scene depth below which the path counts as pure rotation;
    ``max_seconds``: stop mapping after this long."""

    threads: int = -1
    max_features: int = 2048
    max_image_size: int = 1600
    first_octave: int = 0
    exhaustive_up_to: int = 40
    overlap: int = 10
    min_features: int = 64
    min_motion: float = 0.02
    max_seconds: float = 900.0
    seed: int = 0


@dataclass
class SfmResult:
    """Cameras per frame index (camera-to-world 4×4, reconstruction units), a status per frame,
    statistics and messages.  ``ok`` is False when no usable camera path came out."""

    ok: bool
    cameras: dict[int, np.ndarray] = field(default_factory=dict)
    frame_status: dict[int, str] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)
    key: str = ""
    #: A random subset (at most :data:`MAX_POINTS`) of the reconstruction's 3D points, (N, 3), same unit.
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def to_json(self) -> dict:
        return {"ok": self.ok, "key": self.key, "cameras": {str(k): v.tolist() for k, v in sorted(self.cameras.items())},
                "frame_status": {str(k): v for k, v in sorted(self.frame_status.items())}, "stats": self.stats,
                "messages": self.messages, "points": self.points.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> "SfmResult":
        return cls(bool(data["ok"]), {int(k): np.asarray(v, dtype=np.float64) for k, v in data["cameras"].items()},
                   {int(k): str(v) for k, v in data["frame_status"].items()}, dict(data["stats"]),
                   list(data["messages"]), str(data.get("key", "")),
                   np.asarray(data.get("points", []), dtype=np.float64).reshape(-1, 3))


def load_cached(work_dir: Path, key: str) -> SfmResult | None:
    """The finished SfM of an earlier (killed or resumed) run with the same key, or None."""
    path = Path(work_dir) / RESULT_NAME
    try:
        result = SfmResult.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return result if result.key == key else None


def _is_repeat(small: np.ndarray, previous: np.ndarray | None) -> bool:
    """True when a frame (subsampled, float) is the same picture as the previous distinct one
    (mean absolute difference below half a grey level: a repeated or held video frame)."""
    return previous is not None and small.shape == previous.shape and float(np.abs(small - previous).mean()) < 0.5


def solve_camera_path(frames: list[tuple[int, Callable[[], np.ndarray]]], K: np.ndarray, work_dir: str | os.PathLike,
                      config: SfmConfig = SfmConfig(), key: str = "") -> SfmResult:
    """Run SfM on ``frames`` — (frame index, function returning the RGB uint8 image) — with intrinsics K.

    Writes its files under ``work_dir`` (images, database, ``sfm.json``), replacing an earlier
    attempt; the result is saved with ``key`` so :func:`load_cached` can reuse it.  Never
    raises for bad footage: failures come back as ``ok=False`` with messages.
    """
    import pycolmap

    start = time.perf_counter()
    work = Path(work_dir)
    _remove_scratch(work)   # an earlier attempt's COLMAP inputs; anything else in the folder stays
    (work / RESULT_NAME).unlink(missing_ok=True)
    image_dir = work / "images"
    image_dir.mkdir(parents=True)
    result = SfmResult(ok=False, key=key)
    kept, repeats, names = _write_distinct_frames(frames, image_dir, result)
    result.stats = {"frames": len(frames), "distinct_frames": len(kept), "registered": 0}
    if repeats:
        result.messages.append(f"{len(repeats)} frame(s) repeat the frame before them; they take its camera")
    if len(kept) < 2:
        result.messages.append(f"only {len(kept)} distinct frame(s): structure from motion needs at least 2")
        return _finish(result, repeats, work, start)

    db_path = work / "database.db"
    previous_level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2  # COLMAP logs every step at INFO; keep warnings out too, we report
    try:
        keypoints = _extract_features(db_path, image_dir, [names[i] for i in kept], K, config)
        keypoints = {i: keypoints.get(names[i], 0) for i in kept}
        t_extract = time.perf_counter()
        _flag_few_features(result, keypoints, config)
        match_mode = _match_features(db_path, len(kept), config)
        t_match = time.perf_counter()
        reconstructions = _incremental_mapping(db_path, image_dir, work, config)
        t_map = time.perf_counter()
    except Exception as exc:  # noqa: BLE001 - COLMAP errors on bad footage are reported, not raised
        result.messages.append(f"structure from motion failed: {type(exc).__name__}: {str(exc)[:300]}")
        return _finish(result, repeats, work, start)
    finally:
        pycolmap.logging.minloglevel = previous_level
    result.stats.update(matching=match_mode, seconds_features=round(t_extract - start, 2),
                        seconds_matching=round(t_match - t_extract, 2), seconds_mapping=round(t_map - t_match, 2),
                        median_features=int(np.median(list(keypoints.values()))))
    if not reconstructions:
        result.messages.append("no reconstruction: COLMAP found no initial image pair (frames too alike — the "
                               "camera may only rotate — or too few shared features)")
        return _finish(result, repeats, work, start)
    _read_reconstruction(result, reconstructions, names, kept, config)
    return _finish(result, repeats, work, start)


def _write_distinct_frames(frames: list[tuple[int, Callable[[], np.ndarray]]], image_dir: Path,
                           result: SfmResult) -> tuple[list[int], dict[int, int], dict[int, str]]:
    """Decode each frame and write it as PNG under ``image_dir``, skipping repeats of the frame before.

    Returns (indices written, {repeated index: the index it repeats}, {index: file name}); frames that
    fail to decode get a ``result.frame_status`` entry.  One frame is in memory at a time (long videos).
    """
    kept, repeats, names = [], {}, {}
    previous, previous_index = None, None
    for index, read in frames:
        try:
            rgb = read()
        except Exception as exc:  # noqa: BLE001 - an unreadable frame just has no camera
            result.frame_status[index] = f"not decoded ({str(exc)[:120]})"
            continue
        small = rgb[::8, ::8].astype(np.float32)
        if _is_repeat(small, previous):
            repeats[index] = previous_index
            continue
        kept.append(index)
        previous, previous_index = small, index
        names[index] = f"{index:06d}.png"
        cv2.imwrite(str(image_dir / names[index]), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return kept, repeats, names


def _extract_features(db_path: Path, image_dir: Path, image_names: list[str], K: np.ndarray,
                      config: SfmConfig) -> dict[str, int]:
    """SIFT features of ``image_names`` into the COLMAP database (one PINHOLE camera from K, pixel
    centres at +0.5 as COLMAP counts them); returns {image name: number of keypoints}."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = config.threads
    extraction.use_gpu = False
    extraction.max_image_size = config.max_image_size
    extraction.sift.max_num_features = config.max_features
    extraction.sift.first_octave = config.first_octave
    pycolmap.extract_features(db_path, image_dir, image_names=image_names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        return {im.name: int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images()}
    finally:
        db.close()


def _flag_few_features(result: SfmResult, keypoints: dict[int, int], config: SfmConfig) -> None:
    """Report frames with fewer than ``config.min_features`` keypoints (blank or blurred)."""
    few = [i for i in keypoints if keypoints[i] < config.min_features]
    if few:
        result.messages.append(f"{len(few)} frame(s) have fewer than {config.min_features} features "
                               f"(blank or blurred): {_frame_list(few)}")
    for i in few:
        result.frame_status[i] = f"few features ({keypoints[i]})"


def _match_features(db_path: Path, n_images: int, config: SfmConfig) -> str:
    """Exhaustive matching for short sequences, sequential (quadratic overlap) for long ones; returns the mode."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.threads
    matching.use_gpu = False
    if n_images <= config.exhaustive_up_to:
        pycolmap.match_exhaustive(db_path, matching_options=matching, device=pycolmap.Device.cpu)
        return "exhaustive"
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = config.overlap
    pairing.quadratic_overlap = True
    pairing.loop_detection = False
    pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                              device=pycolmap.Device.cpu)
    return f"sequential (overlap {config.overlap}, quadratic)"


def _incremental_mapping(db_path: Path, image_dir: Path, work: Path, config: SfmConfig) -> dict:
    """COLMAP's incremental mapper with the intrinsics held fixed (they are known); {id: Reconstruction}."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.threads
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.multiple_models = True
    options.max_runtime_seconds = int(config.max_seconds)
    options.random_seed = config.seed
    return pycolmap.incremental_mapping(db_path, image_dir, work / "sparse", options=options)


def _read_reconstruction(result: SfmResult, reconstructions: dict, names: dict[int, str], kept: list[int],
                         config: SfmConfig) -> None:
    """Fill ``result`` from the largest reconstruction: camera-to-world of every registered frame
    (OpenCV camera frame, COLMAP's world), stats, sparse points, and the verdict ``ok`` (at least
    2 frames registered and the camera moves at least ``config.min_motion`` of the scene depth)."""
    rec = max(reconstructions.values(), key=lambda r: r.num_reg_images())
    by_name = {v: k for k, v in names.items()}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        index = by_name.get(image.name)
        if index is None:
            continue
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = image.cam_from_world().matrix()
        result.cameras[index] = np.linalg.inv(cam_from_world)
    for i in kept:
        if i not in result.cameras and i not in result.frame_status:
            result.frame_status[i] = "not registered"
    points = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    order = sorted(result.cameras)
    T = np.stack([result.cameras[i] for i in order])
    first = np.linalg.inv(T[0])
    depths = points @ first[:3, :3].T + first[:3, 3] if len(points) else np.zeros((0, 3))
    depth = float(np.median(depths[:, 2])) if len(depths) else 0.0
    motion = camera_motion(T, depth)
    result.stats.update(registered_by_colmap=len(result.cameras), reconstructions=len(reconstructions),
                        points3d=int(rec.num_points3D()),
                        mean_reprojection_error_px=round(float(rec.compute_mean_reprojection_error()), 4),
                        camera_motion=round(motion, 4))
    unregistered = [i for i in kept if i not in result.cameras]
    if unregistered:
        result.messages.append(f"{len(unregistered)} frame(s) did not register: {_frame_list(unregistered)}")
    if len(result.cameras) < 2:
        result.messages.append("fewer than 2 frames registered")
    elif motion < config.min_motion:
        result.messages.append(f"the camera barely moves (displacement {motion:.3f} of the scene depth < "
                               f"{config.min_motion}): pure rotation, the reconstruction is not used")
    else:
        result.ok = True
    if not result.ok:
        result.cameras = {}
    elif len(points):
        keep = np.random.default_rng(config.seed).permutation(len(points))[:MAX_POINTS]
        result.points = np.round(points[np.sort(keep)], 6)   # as cached: a resumed run fuses the same numbers


def _finish(result: SfmResult, repeats: dict[int, int], work: Path, start: float) -> SfmResult:
    for repeat, original in repeats.items():
        if original in result.cameras:
            result.cameras[repeat] = result.cameras[original].copy()
        result.frame_status[repeat] = f"repeat of frame {original}"
    for index in result.cameras:
        result.frame_status.setdefault(index, "registered")
    result.stats["registered"] = len(result.cameras) if result.ok else 0
    result.stats["seconds"] = round(time.perf_counter() - start, 2)
    result.stats["messages"] = list(result.messages)
    atomic_write_json(work / RESULT_NAME, result.to_json(), indent=1, sort_keys=True)
    _remove_scratch(work)   # the images and database are only inputs of COLMAP: keep OUT small
    return result


#: What the SfM itself writes into its work folder besides ``sfm.json`` (removed after each solve).
SCRATCH_NAMES = ("images", "sparse", "database.db")


def _remove_scratch(work: Path) -> None:
    """Remove the SfM's own scratch entries from ``work`` — never the folder or other files in it."""
    for name in SCRATCH_NAMES:
        target = work / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()


def _frame_list(indices: list[int], limit: int = 12) -> str:
    text = ", ".join(str(i) for i in indices[:limit])
    return text + (f" … (+{len(indices) - limit})" if len(indices) > limit else "")


__all__ = ["SfmConfig", "SfmResult", "solve_camera_path", "load_cached", "RESULT_NAME"]
