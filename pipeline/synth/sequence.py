"""Image sequences: one static scene seen along a smooth camera path (orbit or hand-held).

Output folder (docs/data_generator.md)::

    camera.json              {"K", "width", "height"} (the pipeline's input format)
    frames/000000.png ...    colour frames, six-digit frame index (``.jpg`` with ``frame_format="jpg"``)
    nocs/000000_{coord,mask,depth}.png, _meta.txt, _label.pkl
    nocs/000000_color.png    relative symlink to ../frames/000000.png (a copy where symlinks fail);
                             ``_color.jpg`` → ../frames/000000.jpg for JPEG frames
    test_list.txt            NOCS list file (``nocs/000000`` ...), so the folder is a NOCS dataset root
    poses_gt.jsonl           per-frame ground-truth 9DoF poses (lapose.formats.poses, source "gt")
    sequence.json            the static scene: world poses of objects, camera-to-world per frame
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from lapose.categories import category
from lapose.formats import nocs_dataset as nd
from lapose.formats.poses import FramePoses, PoseInstance, write_poses

from .appearance import check_appearance
from .generate import (PROGRESS_DIR, STAGING_DIR, GeneratorError, RunLock, ShapeLibrary, _append_record, _progress,
                       _remove_empty, appearance_settings, check_blender, check_output_folder, read_records,
                       remove_stale_temporaries, run_workers)
from .render import RenderConfig
from .scene import SceneConfig, SceneSpec, boxes_in_view, camera_pose, frame_distance, sample_scene

RECORD_NAME = "sequence"
#: Frame formats of ``--frame-format`` and their file extensions.
FRAME_FORMATS = {"png": ".png", "jpg": ".jpg"}
#: Sequence views come from a little higher and closer than single images, so that the whole camera
#: path frames every object (SceneConfig fields of ``lapose data sequence`` and the API).
SEQUENCE_VIEW = {"elevation_deg": (28.0, 55.0), "distance_factor": (1.0, 1.08)}


@dataclass(frozen=True)
class SequenceConfig:
    """A sequence render.  ``sweep_deg``: azimuth covered by the camera over the sequence."""

    out: str
    frames: int
    seed: int = 0
    path: str = "handheld"
    sweep_deg: float = 70.0
    objects: int = 4
    split: str = "test"
    workers: int = 2
    threads_per_worker: int = 0
    render: RenderConfig = field(default_factory=RenderConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    pool_size: int = 0
    library_seed: int = 0
    symlink_color: bool = True
    #: Colour frame files: "png" (lossless) or "jpg" (about a third of the size; the bundled sample).
    frame_format: str = "png"
    #: JPEG quality (1..100) of ``frame_format="jpg"``.
    jpeg_quality: int = 95
    #: Pin each worker process to its own cores when workers × threads fits (``generate.worker_core_sets``).
    pin_workers: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {self.frames}")
        if self.path not in ("orbit", "handheld"):
            raise ValueError(f"--path must be orbit or handheld, got {self.path!r}")
        if self.objects < 1:
            raise ValueError(f"--objects must be >= 1, got {self.objects}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.pool_size < 0:
            raise ValueError(f"--pool-size must be >= 0 (0: the whole pool), got {self.pool_size}")
        if not 0.0 <= self.sweep_deg <= 360.0:
            raise ValueError(f"--sweep must be in [0, 360] degrees, got {self.sweep_deg}")
        if self.frame_format not in FRAME_FORMATS:
            raise ValueError(f"--frame-format must be png or jpg, got {self.frame_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality must be in 1..100, got {self.jpeg_quality}")

    @property
    def frame_extension(self) -> str:
        return FRAME_FORMATS[self.frame_format]


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, amplitude: float, waves: int = 3) -> np.ndarray:
    """Sum of a few low-frequency sinusoids over s in [0, 1] (hand-held drift), peak ≈ amplitude."""
    total = np.zeros_like(s)
    for _ in range(waves):
        freq, phase = rng.uniform(0.3, 1.6), rng.uniform(0, 2 * np.pi)
        total += np.sin(2 * np.pi * freq * s + phase)
    return amplitude * total / waves


def camera_path(rng: np.random.Generator, spec: SceneSpec, config: SequenceConfig) -> list[np.ndarray]:
    """OpenCV camera-to-world transforms, one per frame, all framing every object."""
    n = config.frames
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    cam = spec.extra["camera"]
    target0 = np.asarray(cam["target"])
    elevation0, azimuth0 = cam["elevation_deg"], cam["azimuth_deg"]
    azimuth = azimuth0 + config.sweep_deg * (s - 0.5)
    if config.path == "orbit":
        elevation = np.full(n, elevation0)
        distance_gain = np.ones(n)
        roll = np.zeros(n)
        targets = np.repeat(target0[None], n, axis=0)
    else:
        azimuth = azimuth + _smooth_noise(rng, s, 6.0) + rng.normal(0, 0.15, n)
        elevation = np.clip(elevation0 + _smooth_noise(rng, s, 7.0) + rng.normal(0, 0.15, n), 10.0, 80.0)
        distance_gain = 1.0 + _smooth_noise(rng, s, 0.08)
        roll = _smooth_noise(rng, s, 4.0) + rng.normal(0, 0.1, n)
        targets = target0 + np.stack([_smooth_noise(rng, s, 0.015), _smooth_noise(rng, s, 0.015),
                                      _smooth_noise(rng, s, 0.005)], axis=1)
    base = frame_distance(spec.objects, target0, elevation0, azimuth0, 0.0, spec.intrinsics, 4.0) or cam["distance"]
    base = max(base, cam["distance"])
    for _ in range(60):  # back off until every frame sees every object
        poses = [camera_pose(targets[k], base * distance_gain[k], elevation[k], azimuth[k], roll[k]) for k in range(n)]
        if all(boxes_in_view(spec.objects, T, spec.intrinsics, 2.0) for T in poses):
            return poses
        base *= 1.04
    raise RuntimeError("could not find a camera path that keeps every object in view")


def build_scene(config: SequenceConfig) -> tuple[SceneSpec, list[np.ndarray]]:
    """The static scene and the camera path of ``config`` (deterministic in the seed)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 7919]))
    library = ShapeLibrary(config.split, config.pool_size or 25, config.library_seed)
    cats = list(config.scene.categories)
    # Different categories first (as many as there are objects), in a seeded order.
    order = [cats[i] for i in rng.permutation(len(cats))]
    chosen = [order[k % len(order)] for k in range(config.objects)]
    spec = sample_scene(rng, config.scene, library, categories=chosen)
    return spec, camera_path(rng, spec, config)


def frame_name(frame: int) -> str:
    return f"{frame:06d}"


def _worker_render(config: SequenceConfig, frames: list[int]) -> list[dict]:
    from .render import Renderer  # noqa: PLC0415 - imports bpy

    spec, path = build_scene(config)
    renderer = Renderer(config.render, os.path.join(config.out, STAGING_DIR))
    renderer.build(spec)
    records = []
    for frame in frames:
        start = time.perf_counter()
        name = frame_name(frame)
        prefix = os.path.join(config.out, "nocs", name)
        frame_file = name + config.frame_extension
        frame_path = os.path.join(config.out, "frames", frame_file)
        png_frame = config.frame_format == "png"
        record = renderer.render_to_prefix(prefix, path[frame], extra_files={"frame": frame_path} if png_frame
                                           else None, cycles_seed=frame)
        color = nd.image_files(prefix)["color"]
        if not png_frame:
            _write_jpeg_frame(color, frame_path, config.jpeg_quality)
            os.unlink(color)  # the NOCS colour becomes <prefix>_color.jpg, the same pixels as the frame
            color = prefix + "_color.jpg"
        _link_colour(frame_path, color, config.symlink_color)
        record.update({"index": frame, "prefix": f"nocs/{name}", "frame": f"frames/{frame_file}",
                       "seconds": {**record["seconds"], "total": round(time.perf_counter() - start, 4)}})
        _append_record(config.out, RECORD_NAME, record)
        records.append(record)
    return records


def _link_colour(frame_path: str, colour_path: str, symlink: bool) -> None:
    """Make ``colour_path`` (the NOCS-layout colour image) a relative symlink to the frame file.

    Falls back to a copy where symlinks fail or are not wanted; a copy already in place is kept.
    """
    if symlink:
        try:
            tmp = colour_path + ".lnk"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(os.path.relpath(frame_path, os.path.dirname(colour_path)), tmp)
            os.replace(tmp, colour_path)
            return
        except OSError:
            pass
    if not os.path.exists(colour_path):
        with open(frame_path, "rb") as src:
            nd.atomic_write_bytes(colour_path, src.read())


def _write_jpeg_frame(png_path: str, jpeg_path: str, quality: int) -> None:
    """Re-encode the rendered colour PNG as a JPEG frame (atomically)."""
    bgr = cv2.imread(png_path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError(f"the renderer wrote no readable colour image to {png_path}")
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {jpeg_path}")
    os.makedirs(os.path.dirname(jpeg_path), exist_ok=True)
    nd.atomic_write_bytes(jpeg_path, data.tobytes())


def render_sequence(config: SequenceConfig) -> dict:
    """Render the missing frames of the sequence, then write camera.json, poses, list and scene files."""
    check_blender()
    check_appearance(config.scene.appearance)
    check_output_folder(config.out)
    os.makedirs(os.path.join(config.out, PROGRESS_DIR), exist_ok=True)
    try:  # fails early, before any worker starts, if no scene or path can be framed
        spec, path = build_scene(config)
    except RuntimeError as exc:
        raise GeneratorError(f"{exc}; try another --seed, fewer --objects or a smaller --sweep") from exc
    settings = {"seed": config.seed, "frames": config.frames, "path": config.path, "sweep_deg": config.sweep_deg,
                "objects": config.objects, "split": config.split, "intrinsics": config.scene.intrinsics.to_dict(),
                "categories": list(config.scene.categories),
                "render": {k: v for k, v in dataclasses.asdict(config.render).items() if k != "threads"}}
    settings.update(appearance_settings(config.scene.appearance))  # none for "plain" (earlier records)
    settings.update({k: getattr(config.scene, k) for k in ("focal_jitter", "principal_jitter")
                     if getattr(config.scene, k)})
    if config.scene.object_looks != "scene":  # earlier sequences keep their settings record
        settings["object_looks"] = config.scene.object_looks
    if config.pool_size:  # the whole pool keeps the settings record of earlier versions
        settings["pool_size"] = config.pool_size
    if config.frame_format != "png":  # PNG sequences keep the settings record of earlier versions
        settings.update(frame_format=config.frame_format, jpeg_quality=config.jpeg_quality)
    settings_path = os.path.join(config.out, PROGRESS_DIR, f"{RECORD_NAME}.config.json")
    if os.path.exists(settings_path):
        with open(settings_path, encoding="utf-8") as handle:
            previous = json.load(handle)
        current = json.loads(json.dumps(settings))
        if previous != current:
            changed = sorted(k for k in set(previous) | set(current) if previous.get(k) != current.get(k))
            raise ValueError(f"{config.out} holds a sequence made with other settings ({', '.join(changed)} "
                             f"differ); resume with the same arguments or use a new folder")
    else:
        nd.atomic_write_text(settings_path, json.dumps(settings, indent=2, sort_keys=True) + "\n")
    nd.write_camera(config.out, spec.intrinsics)  # the scene's K (drawn once when intrinsics vary)

    with RunLock(config.out, RECORD_NAME):
        remove_stale_temporaries([os.path.join(config.out, d) for d in ("frames", "nocs", STAGING_DIR)])
        return _render_locked(config, spec, path)


def _render_locked(config: SequenceConfig, spec: SceneSpec, path: list[np.ndarray]) -> dict:
    done = read_records(config.out, RECORD_NAME)
    todo = [f for f in range(config.frames) if f not in done]
    threads = config.threads_per_worker or max(1, (os.cpu_count() or 1) // config.workers)
    worker_config = dataclasses.replace(config, render=dataclasses.replace(config.render, threads=threads))
    workers = min(config.workers, max(1, len(todo)))
    start = time.perf_counter()
    bar = _progress(len(todo), config.progress, "frames")
    try:
        if todo:
            # Contiguous chunks: each worker builds the scene once and moves the camera.
            chunks = [list(c) for c in np.array_split(np.asarray(todo), workers) if len(c)]
            run_workers(_worker_render, worker_config, [[int(f) for f in c] for c in chunks], workers,
                        config.out, RECORD_NAME, bar)
    finally:
        bar(None)
        _remove_empty(os.path.join(config.out, STAGING_DIR))
    seconds = time.perf_counter() - start
    return finalise_sequence(config, spec, path, seconds, len(todo))


def finalise_sequence(config: SequenceConfig, spec: SceneSpec, path: list[np.ndarray], seconds: float,
                      rendered: int) -> dict:
    done = read_records(config.out, RECORD_NAME)
    frames = sorted(f for f in done if f < config.frames)
    nd.write_list(nd.list_file(config.out, "test"), [f"nocs/{frame_name(f)}" for f in frames])
    K = spec.intrinsics.K
    pose_frames = []
    for f in frames:
        label = nd.read_label(nd.image_files(os.path.join(config.out, "nocs", frame_name(f)))["label"])
        instances = []
        for k, cls_id in enumerate(label["class_ids"]):
            d = float(label["scales"][k])
            instances.append(PoseInstance.from_metric(
                int(label["instance_ids"][k]), category(int(cls_id)).name, label["rotations"][k].astype(np.float64),
                label["translations"][k].astype(np.float64), d * label["size"][k].astype(np.float64), d,
                source="gt", bbox=label["bboxes"][k].astype(np.float64),
                handle_visible=bool(label["handle_visibility"][k]) if cls_id == 6 else None,
                extra={"model": label["model_list"][k]}))
        pose_frames.append(FramePoses(f, f"frames/{frame_name(f)}{config.frame_extension}", K, spec.intrinsics.width,
                                      spec.intrinsics.height, instances))
    write_poses(os.path.join(config.out, "poses_gt.jsonl"), pose_frames)
    scene = {
        "generator": "lapose data sequence",
        "seed": config.seed, "path": config.path, "frames": config.frames,
        "camera": spec.intrinsics.to_dict(),
        "world": "z up, table plane z = 0, metres; T_world_cam are OpenCV camera-to-world",
        "objects": [{"inst_id": o.inst_id, "cls_id": o.cls_id, "category": o.shape.category,
                     "model": o.model_name, "scale": o.scale, "size": o.shape.size.tolist(),
                     "T_world_obj": o.T_world_obj.tolist()} for o in spec.objects],
        "T_world_cam": [T.tolist() for T in path],
    }
    nd.atomic_write_text(os.path.join(config.out, "sequence.json"), json.dumps(scene, indent=1) + "\n")
    return {"out": config.out, "frames_completed": len(frames), "frames_requested": config.frames,
            "rendered_now": rendered, "seconds": round(seconds, 2),
            "objects": [f"{o.shape.category}:{o.model_name}" for o in spec.objects]}


__all__ = ["SequenceConfig", "build_scene", "camera_path", "render_sequence"]
