"""``poses.jsonl``: per-frame 9DoF poses written by the pipeline and read/written by the add-on.

One JSON object per line, one line per frame, ``schema_version`` on every line so each
line is self-describing.  The format is defined once, by ``poses_schema.json`` next to this
module, and documented in ``docs/pose_format.md``.

Conventions (see :mod:`lapose.geometry`):

* ``R`` (3×3) and ``t`` (metres) map object coordinates to the **OpenCV camera frame**
  (+x right, +y down, +z forward): ``X_cam = R @ X_obj + t``.  Object coordinates are the
  category-canonical NOCS frame (y up), metric, centred on the object's tight box.
* ``size`` is the box extent (x, y, z) in metres; ``d`` is the metric scale (metres);
  ``t = d·t_norm`` and ``size = d·s_norm`` always hold (checked on read and on write).
* ``K`` is in pixels with OpenCV's pixel-centre convention.

Pure Python + numpy: the Blender add-on ships this module (and the schema) and uses
:func:`check_record` — a validator driven by the same schema file, so the rules are not
written twice — because ``jsonschema`` is not available inside Blender.  Tests also
validate with ``jsonschema`` (:func:`validate_with_jsonschema`).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..categories import CATEGORIES
from .atomic import atomic_write_text
from .schema_check import schema_errors as _schema_errors

#: Version written by :func:`write_poses`; readers accept any ``1.x.y``.
SCHEMA_VERSION = "1.1.0"  # 1.1: source "fused"
SCHEMA_MAJOR = 1
SCHEMA_PATH = Path(__file__).with_name("poses_schema.json")

SOURCES: tuple[str, ...] = ("model", "fused", "human", "gt")
#: Known uncertainty streams (the schema also allows further named streams).
UNCERTAINTY_STREAMS: tuple[str, ...] = ("conv", "dino")

#: Tolerances of the invariants the schema cannot express.  Loose enough for float32
#: producers, tight enough to catch a wrong frame or a forgotten scale.
ROTATION_TOL = 1e-4          # max |RᵀR − I| entry
SCALE_RELATIVE_TOL = 1e-5    # |t − d·t_norm| ≤ tol·(|t| + 1e-3 m), same for size


class PoseFormatError(ValueError):
    """A poses.jsonl line breaks the schema; the message names the line and the field."""


# --------------------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelInfo:
    """Provenance of a model prediction: model/checkpoint ``id`` and ``version`` strings."""

    id: str
    version: str


@dataclass
class PoseInstance:
    """One object in one frame.

    ``R`` object→camera (OpenCV frame), ``t_norm``/``s_norm`` scale-free, ``d`` metres;
    the metric translation and size are the derived :attr:`t` and :attr:`size`, so
    ``t = d·t_norm`` and ``size = d·s_norm`` can never drift apart.
    ``bbox`` is ``[y1, x1, y2, x2]`` in pixels (project convention, x2/y2 exclusive).  ``uncertainty`` maps a stream
    name ('conv', 'dino') to its mean σ² over the mask, or is None.
    """

    track_id: int
    category: str
    R: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d: float
    score: float = 1.0
    bbox: np.ndarray = field(default_factory=lambda: np.zeros(4))
    uncertainty: dict[str, float] | None = None
    source: str = "model"
    model: ModelInfo | None = None
    verified: bool = False
    corrected: bool = False
    handle_visible: bool | None = None
    extra: dict | None = None

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t_norm = np.asarray(self.t_norm, dtype=np.float64).reshape(3)
        self.s_norm = np.asarray(self.s_norm, dtype=np.float64).reshape(3)
        self.bbox = np.asarray(self.bbox, dtype=np.float64).reshape(4)
        self.d = float(self.d)
        self.track_id = int(self.track_id)
        self.score = float(self.score)
        if isinstance(self.model, dict):
            self.model = ModelInfo(str(self.model["id"]), str(self.model["version"]))

    @property
    def t(self) -> np.ndarray:
        """Translation in metres, OpenCV camera frame (``d·t_norm``)."""
        return self.d * self.t_norm

    @property
    def size(self) -> np.ndarray:
        """Box extents (x, y, z) in metres (``d·s_norm``)."""
        return self.d * self.s_norm

    @property
    def T(self) -> np.ndarray:
        """4×4 rigid object→camera transform (rotation R, translation t in metres)."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @classmethod
    def from_metric(cls, track_id: int, category: str, R, t, size, d: float | None = None,
                    **kwargs) -> "PoseInstance":
        """Build from a metric pose: ``t`` and ``size`` in metres.

        ``d`` defaults to the box diagonal ``‖size‖`` (the NOCS normalisation), which
        makes ``s_norm`` unit-norm — the right choice for ground truth.
        """
        t = np.asarray(t, dtype=np.float64).reshape(3)
        size = np.asarray(size, dtype=np.float64).reshape(3)
        d = float(np.linalg.norm(size)) if d is None else float(d)
        if not d > 0:
            raise ValueError(f"metric scale d must be positive, got {d}")
        return cls(track_id, category, R, t / d, size / d, d, **kwargs)

    def with_scale(self, d: float) -> "PoseInstance":
        """Same pose with metric scale ``d`` (metres): t and size rescale together."""
        if not d > 0:
            raise ValueError(f"metric scale d must be positive, got {d}")
        return replace(self, d=float(d))

    def uncertainty_score(self) -> float:
        """One number to rank instances for review: the mean of the per-stream σ².

        Instances without uncertainty rank last (``-inf``) in "most uncertain first".
        """
        if not self.uncertainty:
            return float("-inf")
        return float(np.mean([float(v) for v in self.uncertainty.values()]))

    def to_json(self) -> dict:
        """The schema's instance object (plain Python types, full float precision)."""
        out: dict[str, Any] = {
            "track_id": int(self.track_id),
            "category": self.category,
            "score": float(self.score),
            "bbox": [float(v) for v in self.bbox],
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "size": self.size.tolist(),
            "t_norm": self.t_norm.tolist(),
            "s_norm": self.s_norm.tolist(),
            "d": float(self.d),
            "uncertainty": None if self.uncertainty is None
            else {str(k): float(v) for k, v in self.uncertainty.items()},
            "source": self.source,
            "model": None if self.model is None else {"id": self.model.id, "version": self.model.version},
            "verified": bool(self.verified),
            "corrected": bool(self.corrected),
        }
        if self.handle_visible is not None:
            out["handle_visible"] = bool(self.handle_visible)
        if self.extra is not None:
            out["extra"] = self.extra
        return out

    @classmethod
    def from_json(cls, data: dict) -> "PoseInstance":
        """Inverse of :meth:`to_json` (expects a checked instance object)."""
        return cls(
            track_id=data["track_id"], category=data["category"], R=data["R"],
            t_norm=data["t_norm"], s_norm=data["s_norm"], d=data["d"], score=data["score"],
            bbox=data["bbox"], uncertainty=None if data["uncertainty"] is None else dict(data["uncertainty"]),
            source=data["source"],
            model=None if data["model"] is None else ModelInfo(data["model"]["id"], data["model"]["version"]),
            verified=data["verified"], corrected=data["corrected"],
            handle_visible=data.get("handle_visible"), extra=data.get("extra"))


@dataclass
class FramePoses:
    """One line of poses.jsonl: a frame (index, image path, intrinsics) and its instances.

    ``image`` is stored as written (relative paths are relative to the poses.jsonl folder;
    see :meth:`image_path`).  ``K`` is 3×3 in pixels, ``width``/``height`` in pixels.
    """

    frame: int
    image: str
    K: np.ndarray
    width: int
    height: int
    instances: list[PoseInstance] = field(default_factory=list)
    video_frame: int | None = None
    extra: dict | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.frame, self.width, self.height = int(self.frame), int(self.width), int(self.height)

    def image_path(self, poses_file: str | os.PathLike) -> Path:
        """Absolute path of the frame image, resolving a relative ``image`` against ``poses_file``'s folder."""
        path = Path(self.image)
        return path if path.is_absolute() else Path(os.path.normpath(Path(poses_file).resolve().parent / path))

    def instance(self, track_id: int) -> PoseInstance | None:
        """The instance of ``track_id`` in this frame, or None."""
        for inst in self.instances:
            if inst.track_id == track_id:
                return inst
        return None

    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "schema_version": SCHEMA_VERSION,
            "frame": int(self.frame),
            "image": str(self.image),
        }
        if self.video_frame is not None:
            out["video_frame"] = int(self.video_frame)
        out.update({
            "K": self.K.tolist(),
            "width": int(self.width),
            "height": int(self.height),
            "instances": [inst.to_json() for inst in self.instances],
        })
        if self.extra is not None:
            out["extra"] = self.extra
        return out

    @classmethod
    def from_json(cls, data: dict) -> "FramePoses":
        return cls(frame=data["frame"], image=data["image"], K=data["K"], width=data["width"],
                   height=data["height"], instances=[PoseInstance.from_json(i) for i in data["instances"]],
                   video_frame=data.get("video_frame"), extra=data.get("extra"))


# --------------------------------------------------------------------------------------
# Validation: a small interpreter of the schema subset we use (no jsonschema needed)
# --------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def load_schema() -> dict:
    """The JSON Schema (dict) of one poses.jsonl line."""
    with open(SCHEMA_PATH, "r", encoding="utf-8") as fh:
        return json.load(fh)


def _invariant_errors(record: dict) -> list[str]:
    """Rules JSON Schema cannot express: rotations, t = d·t_norm, size = d·s_norm, K shape, unique ids."""
    errors: list[str] = []
    K = np.asarray(record["K"], dtype=np.float64)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or np.abs(K[2] - (0, 0, 1)).max() > 1e-9:
        errors.append(f"K: must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
    seen: set[int] = set()
    for i, inst in enumerate(record["instances"]):
        where = f"instances[{i}] (track {inst['track_id']})"
        if inst["track_id"] in seen:
            errors.append(f"{where}: track_id {inst['track_id']} appears twice in frame {record['frame']}")
        seen.add(inst["track_id"])
        R = np.asarray(inst["R"], dtype=np.float64)
        orth = float(np.abs(R.T @ R - np.eye(3)).max())
        if orth > ROTATION_TOL or np.linalg.det(R) <= 0:
            errors.append(f"{where}.R: not a rotation (|RᵀR−I|max={orth:.2e}, det={np.linalg.det(R):.4f})")
        d = float(inst["d"])
        for metric, norm in (("t", "t_norm"), ("size", "s_norm")):
            a = np.asarray(inst[metric], dtype=np.float64)
            b = d * np.asarray(inst[norm], dtype=np.float64)
            if np.abs(a - b).max() > SCALE_RELATIVE_TOL * (np.abs(a).max() + 1e-3):
                errors.append(f"{where}: {metric}={a.tolist()} differs from d·{norm}={b.tolist()}")
    return errors


def record_errors(record: Any) -> list[str]:
    """All problems of one decoded poses.jsonl line (empty list when it is valid)."""
    errors = _schema_errors(record, load_schema(), load_schema(), "record")
    if errors:
        return errors
    major = int(record["schema_version"].split(".")[0])
    if major != SCHEMA_MAJOR:
        return [f"record.schema_version: {record['schema_version']} is not readable (this reader knows {SCHEMA_MAJOR}.x)"]
    return _invariant_errors(record)


def check_record(record: Any, where: str = "") -> None:
    """Raise :class:`PoseFormatError` listing every problem of one decoded line."""
    errors = record_errors(record)
    if errors:
        prefix = f"{where}: " if where else ""
        raise PoseFormatError(prefix + "; ".join(errors[:8]) + (f" (+{len(errors) - 8} more)" if len(errors) > 8 else ""))


def validate_with_jsonschema(record: dict) -> None:
    """Full JSON Schema validation with the ``jsonschema`` package (tests, CI; not in Blender)."""
    import jsonschema  # deferred: not available inside Blender

    jsonschema.Draft202012Validator(load_schema()).validate(record)


# --------------------------------------------------------------------------------------
# Reading and writing
# --------------------------------------------------------------------------------------
def dumps_record(frame: FramePoses | dict) -> str:
    """One poses.jsonl line (no newline), checked before it is returned."""
    record = frame.to_json() if isinstance(frame, FramePoses) else frame
    check_record(record, where=f"frame {record.get('frame', '?')}")
    # repr-precision floats: a read → write round trip is exact.
    return json.dumps(record, separators=(",", ":"), allow_nan=False)


def loads_record(line: str, where: str = "") -> FramePoses:
    """Parse and check one poses.jsonl line."""
    try:
        record = json.loads(line)
    except json.JSONDecodeError as exc:
        raise PoseFormatError(f"{where}: not valid JSON ({exc.msg} at column {exc.colno})") from None
    check_record(record, where)
    return FramePoses.from_json(record)


def iter_poses(path: str | os.PathLike) -> Iterator[FramePoses]:
    """Yield the frames of a poses.jsonl file in file order (blank lines are skipped)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file not found: {path}")
    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise PoseFormatError(f"{path}:{lineno}: not UTF-8 text (a binary file?); expected poses.jsonl, "
                                      f"one JSON object per line") from None
            if line.strip():
                yield loads_record(line, where=f"{path}:{lineno}")


def read_poses(path: str | os.PathLike) -> list[FramePoses]:
    """All frames of a poses.jsonl file, sorted by frame index; duplicate frames are an error."""
    frames = list(iter_poses(path))
    seen: dict[int, int] = {}
    for i, frame in enumerate(frames):
        if frame.frame in seen:
            raise PoseFormatError(f"{path}: frame {frame.frame} appears twice (records {seen[frame.frame] + 1} and {i + 1})")
        seen[frame.frame] = i
    return sorted(frames, key=lambda f: f.frame)


def write_poses(path: str | os.PathLike, frames: Iterable[FramePoses | dict], overwrite: bool = True) -> Path:
    """Write frames (sorted by index) to ``path`` atomically; every line is checked first.

    With ``overwrite=False`` an existing file is an error (``FileExistsError``), so an
    input file is never replaced by accident.  Nothing is written if any frame is invalid.
    """
    path = Path(path)
    if not overwrite and path.exists():
        raise FileExistsError(f"refusing to overwrite existing poses file {path}")
    items = [f.to_json() if isinstance(f, FramePoses) else f for f in frames]
    items.sort(key=lambda r: r.get("frame", -1))
    indices = [r.get("frame") for r in items]
    if len(set(indices)) != len(indices):
        raise PoseFormatError(f"{path}: duplicate frame indices in {indices}")
    text = "".join(dumps_record(r) + "\n" for r in items)
    atomic_write_text(path, text)
    return path


__all__ = [
    "SCHEMA_VERSION", "SCHEMA_PATH", "SOURCES", "UNCERTAINTY_STREAMS", "CATEGORIES", "PoseFormatError",
    "ModelInfo", "PoseInstance", "FramePoses", "load_schema", "record_errors", "check_record",
    "validate_with_jsonschema", "dumps_record", "loads_record", "iter_poses", "read_poses",
    "write_poses",
]
