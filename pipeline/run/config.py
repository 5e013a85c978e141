"""What ``lapose run`` is asked to do: :class:`RunConfig`, and :meth:`RunConfig.from_options`, which
builds one from the command's options (their long names, ``-`` → ``_``) for the CLI and the API alike."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lapose.device import DEFAULT_DEVICE
from lapose.fusion import FusionConfig
from pipeline.detector.evaluate import DEFAULT_MIN_SCORE

from .scale import KnownSize, parse_object_sizes, parse_track_sizes
from .sfm import SfmConfig
from .tracking import TrackerConfig

#: ``lapose run``'s options after INPUT and --out, under their long names, with their defaults.
#: ``min_score`` None: 0 for a detections file and GT masks, :data:`DEFAULT_MIN_SCORE` for the detector.
RUN_OPTIONS: dict[str, Any] = {
    "ckpt": None, "scale_ckpt": None, "camera": None, "fov": None, "detections": None, "detector": None,
    "gt_masks": False, "min_score": None, "object_size": None, "track_size": None, "smooth": 0.0, "fuse": "auto",
    "no_overlays": False, "no_video": False, "heatmap": False, "fps": None, "bop_scene_id": 0, "blend": False,
    "resume": False, "overwrite": False, "device": DEFAULT_DEVICE, "batch_size": 16, "chunk_frames": 8,
    "progress": "auto",
}


@dataclass(frozen=True)
class RunConfig:
    """Everything ``lapose run`` was asked to do (paths as given by the user).

    ``object_sizes`` / ``track_sizes``: known sizes (see :mod:`.scale`); ``fuse``: sequence
    fusion (camera path by SfM, one world pose per static object; :mod:`.fusion`); ``smooth_sigma``:
    Gaussian smoothing width in frames (0 = off); ``chunk_frames``: frames per batched model
    call and per manifest update; ``min_score``: a track is kept only if one of its detections reaches
    it (detections down to ``tracker.low_score`` may continue such a track; lower ones are dropped).
    """

    input: str
    out: str
    checkpoint: str | None = None
    scale_checkpoint: str | None = None
    detector: str | None = None
    detections: str | None = None
    gt_masks: bool = False
    camera: str | None = None
    fov: float | None = None
    object_sizes: dict[str, KnownSize] = field(default_factory=dict)
    track_sizes: dict[int, KnownSize] = field(default_factory=dict)
    smooth_sigma: float = 0.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    min_score: float = 0.0
    device: str = DEFAULT_DEVICE  # auto | cpu | cuda[:N] (lapose.device.resolve_device)
    batch_size: int = 16
    chunk_frames: int = 8
    overlays: bool = True
    video: bool = True
    heatmap: bool = False
    fps: float | None = None
    bop_scene_id: int = 0
    resume: bool = False
    overwrite: bool = False
    progress: str = "auto"  # auto | bar | log | none
    fuse: str = "auto"  # auto | on | off (see pipeline/run/fusion.py)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    blend: bool = False  # the caller saves OUT/scene.blend afterwards (listed as one of the run's outputs)

    @classmethod
    def from_options(cls, input: str, out: str, **options: Any) -> "RunConfig":
        """The config of ``lapose run INPUT --out OUT`` with ``options`` (see :data:`RUN_OPTIONS`), e.g.
        ``ckpt="model.pt"``, ``gt_masks=True``, ``object_size=["mug.y=0.095"]``, ``no_video=True``.

        ``ValueError`` for an unknown option or a malformed size; everything else is checked by
        :func:`pipeline.run.prepare.validate_options` when the run starts.
        """
        unknown = sorted(set(options) - set(RUN_OPTIONS))
        if unknown:
            raise ValueError(f"unknown option(s) {', '.join(unknown)}; expected some of {', '.join(RUN_OPTIONS)}")
        o = {**RUN_OPTIONS, **options}
        min_score = o["min_score"] if o["min_score"] is not None else (
            0.0 if o["detections"] or o["gt_masks"] else DEFAULT_MIN_SCORE)
        return cls(
            input=input, out=out, checkpoint=o["ckpt"], scale_checkpoint=o["scale_ckpt"], detector=o["detector"],
            detections=o["detections"], gt_masks=bool(o["gt_masks"]), camera=o["camera"], fov=o["fov"],
            object_sizes=parse_object_sizes(o["object_size"]), track_sizes=parse_track_sizes(o["track_size"]),
            smooth_sigma=o["smooth"], min_score=min_score, device=o["device"], batch_size=o["batch_size"],
            chunk_frames=o["chunk_frames"], overlays=not o["no_overlays"], video=not o["no_video"],
            heatmap=o["heatmap"], fps=o["fps"], bop_scene_id=o["bop_scene_id"], resume=o["resume"],
            overwrite=o["overwrite"], progress=o["progress"], fuse=o["fuse"], blend=bool(o["blend"]))
