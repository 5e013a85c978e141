"""The public scripting facade of LaPose Studio: the few calls a user script needs (docs/api.md).

>>> from pipeline import api
>>> frames = api.read_poses("out/run/poses.jsonl")                      # doctest: +SKIP
>>> summary = api.run_sequence("examples/sample_sequence", "out/run", gt_masks=True)  # doctest: +SKIP

Every function is a thin wrapper over the module that owns the work (named in its docstring);
no logic lives here.  ``import pipeline.api`` is light: torch, bpy, cv2 and the generator are
imported inside the functions that need them.  Units and frames are the project's
(docs/conventions.md): metres, OpenCV camera frame (x right, y down, z forward), pixel
centres at integers.
"""
from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # for annotations only; never imported at run time here
    import numpy as np

    from lapose.formats.poses import FramePoses
    from lapose.geometry.camera import Intrinsics
    from lapose.model.inference import Detection, PoseEstimator, PoseResult
    from pipeline.batch import BatchReport
    from pipeline.run.config import RunConfig
    from pipeline.run.runner import RunSummary

__all__ = ["load_estimator", "estimate_poses", "run_sequence", "run_batch", "read_poses", "write_poses", "read_camera",
           "evaluate_results", "generate_dataset", "render_sequence", "build_addon", "preview_scene"]


# ------------------------------------------------------------------------------ model
def load_estimator(ckpt: str | os.PathLike | None = None, scale_ckpt: str | os.PathLike | None = None,
                   device: str = "auto", batch_size: int = 16) -> "PoseEstimator":
    """Load a :class:`lapose.model.inference.PoseEstimator`.

    ``ckpt`` None means the bundled model (``models/lapose_default.pt`` …, the same files
    ``lapose run`` looks for, together with its bundled scale net); without one a ``ValueError``
    says so.  ``device``: ``"auto"`` (a visible CUDA GPU, else the CPU), ``"cpu"`` or ``"cuda[:N]"``.  Delegates to
    :func:`pipeline.run.models.resolve_checkpoint` and :func:`pipeline.run.models.load_estimator`.
    """
    from pipeline.run import models

    bundled = ckpt is None
    path = models.resolve_checkpoint(None if bundled else os.fspath(ckpt), models.DEFAULT_POSE_CHECKPOINTS,
                                     "pose", "pass ckpt= (a checkpoint from `lapose train`)")
    scale = None if scale_ckpt is None else os.fspath(scale_ckpt)
    if scale is not None and not os.path.isfile(scale):
        raise FileNotFoundError(f"scale checkpoint {scale!r} does not exist")
    if scale is None and bundled:  # the bundled pose model goes with its bundled scale net, as in `lapose run`
        scale = models.bundled_scale_checkpoint()
    return models.load_estimator(path, scale, device, batch_size)


def estimate_poses(image_rgb: "np.ndarray", intrinsics: "Intrinsics | np.ndarray",
                   detections: Sequence["Detection | Mapping[str, Any]"],
                   estimator: "PoseEstimator") -> list["PoseResult"]:
    """9DoF poses of the detected objects in one RGB frame (``PoseEstimator.predict`` on one frame).

    ``image_rgb``: (H, W, 3) uint8 RGB.  ``intrinsics``: an :class:`~lapose.geometry.camera.Intrinsics`
    or a 3x3 K (the image size is then taken from ``image_rgb``).  ``detections``:
    :class:`lapose.model.inference.Detection` objects or mappings with the same keys
    (``class_id`` 1..6, ``bbox`` [y1, x1, y2, x2], ``mask`` (H, W) bool, ``score``).
    Returns one :class:`~lapose.model.inference.PoseResult` per detection, in order
    (R object→camera, t and size in metres, OpenCV camera frame).
    """
    import numpy as np

    from lapose.geometry.camera import Intrinsics
    from lapose.model.inference import Detection

    if not isinstance(intrinsics, Intrinsics):
        K = np.asarray(intrinsics, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics must be an Intrinsics or a 3x3 K matrix, got shape {K.shape}")
        height, width = np.asarray(image_rgb).shape[:2]
        intrinsics = Intrinsics.from_K(K, width, height)
    dets = [d if isinstance(d, Detection) else Detection(**dict(d)) for d in detections]
    return estimator.predict([(image_rgb, intrinsics, dets)])[0]


# ------------------------------------------------------------------------------ pipeline
def _refuse_threads(options: Mapping[str, Any], caller: str) -> None:
    if "threads" in options:
        raise ValueError(f"{caller}: set torch threads in your script (torch.set_num_threads), not threads=")


def run_sequence(input: "str | os.PathLike | RunConfig", out: str | os.PathLike | None = None,
                 **options: Any) -> "RunSummary":
    """``lapose run INPUT --out OUT`` from Python; returns the :class:`pipeline.run.runner.RunSummary`.

    ``input`` is the frames (folder, video, glob) with ``out`` and ``options``, or a ready
    :class:`pipeline.run.config.RunConfig`.  ``options`` are ``lapose run``'s options under their long
    names (``-`` → ``_``): e.g. ``gt_masks=True``, ``ckpt="model.pt"``, ``detections="dets.json"``,
    ``camera="camera.json"``, ``object_size=["mug.y=0.095"]``, ``smooth=2.0``, ``no_video=True``,
    ``overwrite=True``, ``progress="none"``, ``blend=True`` (also saves ``OUT/scene.blend``); unset ones keep
    the command's defaults (:meth:`~pipeline.run.config.RunConfig.from_options`).  The config is validated
    before any work (:func:`pipeline.run.runner.run_pipeline`).  ``summary.failed`` lists frames that
    could not be processed.
    """
    from pipeline.extension import write_run_blend
    from pipeline.run.config import RunConfig
    from pipeline.run.runner import run_pipeline

    _refuse_threads(options, "run_sequence")
    if isinstance(input, RunConfig):
        if out is not None or options:
            raise ValueError("run_sequence: give a RunConfig alone, or INPUT, OUT and options")
        config = input
    else:
        if out is None:
            raise ValueError("run_sequence: out= is required (the folder that receives every output)")
        config = RunConfig.from_options(os.fspath(input), os.fspath(out), **options)
    summary = run_pipeline(config)
    if config.blend and summary.done:
        write_run_blend(config.out)
    return summary


def run_batch(sequences: Iterable[str | os.PathLike | tuple[str, str | os.PathLike]], out: str | os.PathLike,
              **options: Any) -> "BatchReport":
    """``lapose batch SEQUENCES --out OUT`` from Python; returns the :class:`pipeline.batch.BatchReport`.

    ``sequences``: paths (named after their folder) or ``(name, path)`` pairs.  ``options``: ``lapose
    batch``'s options under their long names, e.g. ``engine="ray"``, ``workers=2``,
    ``address="head:6379"``, ``gt_masks=True``, ``ckpt="model.pt"``, ``progress="none"``.
    ``report.ok`` is False when a sequence failed; ``report.table()`` is the printed summary.
    Delegates to :meth:`pipeline.batch.BatchConfig.from_options` and :func:`pipeline.batch.run_batch`.
    """
    from pipeline.batch import BatchConfig
    from pipeline.batch import run_batch as run

    _refuse_threads(options, "run_batch")
    config = BatchConfig.from_options(list(sequences), os.fspath(out), **options)
    return run(config, progress=config.run.progress)


# ------------------------------------------------------------------------------ files
def read_poses(path: str | os.PathLike) -> list["FramePoses"]:
    """Every record of a ``poses.jsonl`` (validated), as :class:`lapose.formats.poses.FramePoses`.

    Delegates to :func:`lapose.formats.poses.read_poses` (format: docs/pose_format.md).
    """
    from lapose.formats import poses

    return poses.read_poses(path)


def write_poses(path: str | os.PathLike, frames: Iterable["FramePoses | Mapping"], overwrite: bool = True):
    """Write ``frames`` as a ``poses.jsonl`` atomically (validated first); returns the path.

    Delegates to :func:`lapose.formats.poses.write_poses`; ``overwrite=False`` refuses an existing file.
    """
    from lapose.formats import poses

    return poses.write_poses(path, frames, overwrite=overwrite)


def read_camera(path: str | os.PathLike) -> "Intrinsics":
    """The :class:`~lapose.geometry.camera.Intrinsics` of a ``camera.json`` (``K``, ``width``,
    ``height``; a file or a folder holding one).  Delegates to :func:`lapose.formats.nocs_dataset.read_camera`."""
    from lapose.formats import nocs_dataset

    return nocs_dataset.read_camera(path)


# ------------------------------------------------------------------------------ metrics
def evaluate_results(records: Iterable[Mapping] | str | os.PathLike, out: str | os.PathLike | None = None,
                     legacy: bool = True, plots: bool = False) -> dict:
    """LaPose's corrected NOCS metrics (APs in percent) of NOCS-format results records.

    ``records``: result dicts (``lapose.formats.nocs_results.make_record``), or a ``.pkl`` file /
    folder of ``results_*.pkl``.  Returns the ``metrics.json`` dict (docs/metrics.md).  With
    ``out``, also writes ``out/metrics.json`` and ``curves.json`` (and PNG curves with ``plots``),
    exactly as ``lapose metrics``.  Delegates to :mod:`lapose.evaluation.metrics`.
    """
    from lapose.evaluation import metrics

    if out is None:
        if plots:
            raise ValueError("evaluate_results: plots=True needs out= (the folder for the PNG curves)")
        return metrics.evaluate_results(records, legacy=legacy)
    return metrics.evaluate_and_write(records, out, legacy=legacy, plots=plots)


# ------------------------------------------------------------------------------ synthetic data
def _scene_config(intrinsics, categories, **fields):
    from lapose.categories import CATEGORIES, category
    from lapose.formats.nocs_dataset import parse_intrinsics
    from pipeline.synth.scene import SceneConfig

    if isinstance(intrinsics, str):
        intrinsics = parse_intrinsics(intrinsics)
    cats = tuple(category(c).name for c in categories) if categories else CATEGORIES
    return SceneConfig(intrinsics=intrinsics, categories=cats, **fields)


def generate_config(out: str | os.PathLike, images: int, seed: int = 0, split: str = "train", *,
                    quality: str = "fast", objects: tuple[int, int] = (1, 5), distractors: int = 2,
                    categories: Sequence[str] | None = None, intrinsics: "str | Intrinsics" = "real275",
                    meshes: str | None = None, workers: int = 2, limit: int | None = None, progress: bool = True):
    """The :class:`pipeline.synth.generate.GenerateConfig` that ``lapose data generate`` builds for
    the same options (``quality``: fast | balanced | high; ``objects``: (min, max) per image;
    ``intrinsics``: real275 | camera25 | 'fx,fy,cx,cy,w,h' | camera.json | an Intrinsics)."""
    from pipeline.synth.generate import GenerateConfig
    from pipeline.synth.render import render_preset

    scene = _scene_config(intrinsics, categories, min_objects=objects[0], max_objects=objects[1],
                          max_distractors=distractors)
    return GenerateConfig(out=os.fspath(out), images=images, seed=seed, split=split, workers=workers,
                          render=render_preset(quality), scene=scene, meshes=meshes, limit=limit,
                          progress=progress)


def generate_dataset(out: str | os.PathLike, images: int, seed: int = 0, split: str = "train",
                     **options: Any) -> dict:
    """Render a NOCS-layout synthetic dataset with Blender (``lapose data generate``); returns its manifest.

    Resumes when ``out`` already holds part of this split.  ``options``: see :func:`generate_config`.
    Delegates to :func:`pipeline.synth.generate.generate` (docs/data_generator.md).
    """
    from pipeline.synth.generate import generate

    return generate(generate_config(out, images, seed, split, **options))


def sequence_config(out: str | os.PathLike, frames: int, seed: int = 0, *, path: str = "handheld",
                    objects: int = 4, sweep_deg: float = 70.0, split: str = "test", quality: str = "balanced",
                    categories: Sequence[str] | None = None, intrinsics: "str | Intrinsics" = "real275",
                    workers: int = 2, progress: bool = True):
    """The :class:`pipeline.synth.sequence.SequenceConfig` that ``lapose data sequence`` builds for
    the same options (``path``: handheld | orbit; ``sweep_deg``: azimuth covered, degrees)."""
    from pipeline.synth.render import render_preset
    from pipeline.synth.sequence import SEQUENCE_VIEW, SequenceConfig

    scene = _scene_config(intrinsics, categories, min_objects=objects, max_objects=objects, max_distractors=0,
                          **SEQUENCE_VIEW)
    return SequenceConfig(out=os.fspath(out), frames=frames, seed=seed, path=path, sweep_deg=sweep_deg,
                          objects=objects, split=split, workers=workers, render=render_preset(quality),
                          scene=scene, progress=progress)


def render_sequence(out: str | os.PathLike, frames: int, seed: int = 0, **options: Any) -> dict:
    """Render a static scene along a smooth camera path (``lapose data sequence``): frames/, NOCS
    layout, camera.json and ``poses_gt.jsonl``; returns the summary.  ``options``: see
    :func:`sequence_config`.  Delegates to :func:`pipeline.synth.sequence.render_sequence`."""
    from pipeline.synth.sequence import render_sequence as render

    return render(sequence_config(out, frames, seed, **options))


# ------------------------------------------------------------------------------ Blender
def build_addon(out: str | os.PathLike, validate: bool = True):
    """Build (and validate) the Blender extension zip in ``out`` (``lapose addon build``); returns
    the build result (``.zip_path``, ``.staging``).  Delegates to :func:`pipeline.extension.build_extension`."""
    from pipeline.extension import build_extension

    return build_extension(out, validate=validate)


def preview_scene(poses: str | os.PathLike, blend: str | os.PathLike, proxy: str = "BOX",
                  preview_dir: str | os.PathLike | None = None, video: str | os.PathLike | None = None,
                  samples: int = 16) -> dict:
    """Save the AR-preview ``.blend`` of a ``poses.jsonl`` headless (``lapose addon scene``), optionally
    rendering PNGs / an MP4.  ``proxy``: BOX | MESH.  Delegates to :func:`pipeline.extension.write_preview_scene`."""
    from pipeline.extension import write_preview_scene

    return write_preview_scene(poses, blend, proxy, preview_dir, video, samples)
