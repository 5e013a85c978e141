"""``world.json``: the fused scene of a sequence — camera path and one world pose per static object.

Written by ``lapose run`` when sequence fusion ran (``--fuse``), beside ``poses.jsonl``; read by
the Blender add-on (animated camera + one static proxy per object) and by downstream exporters.
The format is defined once, by ``world_schema.json`` next to this module, and documented in
``docs/pose_format.md``.

Conventions (one world frame per file; see :mod:`lapose.geometry`):

* ``T_world_cam`` (4×4): OpenCV camera (+x right, +y down, +z forward) → world, metres;
  ``None`` for a frame that did not register.
* ``T_world_obj`` (4×4): object (NOCS-canonical, y up, centred on the tight box) → world.
* World: right-handed, **z up**, origin on the plane under the objects, metres — unless
  ``scale_source == "none"`` (no metric size known: arbitrary unit, no objects).
* An object's pose in frame f's camera is ``inv(T_world_cam[f]) @ T_world_obj``
  (:meth:`World.object_in_camera`).

API (numpy only; the add-on ships this module)::

    world = read_world("out/world.json")           # World; raises WorldFormatError / FileNotFoundError
    T = world.camera(12)                            # 4×4 or None
    for obj in world.objects: obj.track_id, obj.category, obj.T_world_obj, obj.size
    R, t = world.object_in_camera(obj.track_id, 12) # per-frame pose (OpenCV camera, metres) or None
    write_world("copy.json", world)                 # checked, atomic
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_write_text
from .schema_check import schema_errors

#: Version written by :func:`write_world`; readers accept any ``1.x.y``.
SCHEMA_VERSION = "1.0.0"
SCHEMA_MAJOR = 1
SCHEMA_PATH = Path(__file__).with_name("world_schema.json")
WORLD_FILE = "world.json"
ROTATION_TOL = 1e-4   # max |RᵀR − I| entry, as in poses.jsonl


class WorldFormatError(ValueError):
    """A world.json breaks the schema; the message names the file and the field."""


@dataclass
class WorldFrame:
    """One input frame: index, image path (as written), camera-to-world (4×4, metres) or None."""

    frame: int
    image: str
    T_world_cam: np.ndarray | None
    video_frame: int | None = None
    status: str | None = None

    def __post_init__(self) -> None:
        self.frame = int(self.frame)
        if self.T_world_cam is not None:
            self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64).reshape(4, 4)

    def to_json(self) -> dict:
        out: dict[str, Any] = {"frame": self.frame, "image": str(self.image)}
        if self.video_frame is not None:
            out["video_frame"] = int(self.video_frame)
        out["T_world_cam"] = None if self.T_world_cam is None else self.T_world_cam.tolist()
        if self.status is not None:
            out["status"] = str(self.status)
        return out

    @classmethod
    def from_json(cls, data: dict) -> "WorldFrame":
        return cls(data["frame"], data["image"], data["T_world_cam"], data.get("video_frame"), data.get("status"))


@dataclass
class WorldObject:
    """A static object: ``T_world_obj`` (4×4 rigid, metres), box ``size`` (x, y, z, metres), scale
    ``d`` (metres; size = d·s_norm in the per-frame records, default ‖size‖)."""

    track_id: int
    category: str
    T_world_obj: np.ndarray
    size: np.ndarray
    d: float | None = None
    frames: list[int] | None = None
    source: str = "fused"
    extra: dict | None = None

    def __post_init__(self) -> None:
        self.track_id = int(self.track_id)
        self.T_world_obj = np.asarray(self.T_world_obj, dtype=np.float64).reshape(4, 4)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(3)
        if self.d is None:
            self.d = float(np.linalg.norm(self.size))
        self.d = float(self.d)

    @property
    def s_norm(self) -> np.ndarray:
        """Scale-free box extents ``size / d``."""
        return self.size / self.d

    def to_json(self) -> dict:
        out: dict[str, Any] = {"track_id": self.track_id, "category": self.category,
                               "T_world_obj": self.T_world_obj.tolist(), "size": self.size.tolist(), "d": self.d}
        if self.frames is not None:
            out["frames"] = [int(f) for f in self.frames]
        out["source"] = self.source
        if self.extra is not None:
            out["extra"] = self.extra
        return out

    @classmethod
    def from_json(cls, data: dict) -> "WorldObject":
        return cls(data["track_id"], data["category"], data["T_world_obj"], data["size"], data.get("d"),
                   data.get("frames"), data.get("source", "fused"), data.get("extra"))


@dataclass
class World:
    """A whole world.json: frames (every input frame), static objects, scale source, SfM statistics."""

    frames: list[WorldFrame]
    objects: list[WorldObject]
    scale_source: str
    sfm: dict
    extra: dict | None = None

    def frame(self, index: int) -> WorldFrame | None:
        return next((f for f in self.frames if f.frame == index), None)

    def camera(self, index: int) -> np.ndarray | None:
        """Camera-to-world (4×4) of frame ``index``; None when it did not register or is unknown."""
        rec = self.frame(index)
        return None if rec is None else rec.T_world_cam

    def object(self, track_id: int) -> WorldObject | None:
        return next((o for o in self.objects if o.track_id == track_id), None)

    def object_in_camera(self, track_id: int, index: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(R object→camera, t metres) of a static object in frame ``index``'s OpenCV camera, or None."""
        obj, T_wc = self.object(track_id), self.camera(index)
        if obj is None or T_wc is None:
            return None
        T = object_in_camera(T_wc, obj.T_world_obj)
        return T[:3, :3], T[:3, 3]

    def to_json(self) -> dict:
        out: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "frames": [f.to_json() for f in self.frames],
                               "objects": [o.to_json() for o in self.objects], "scale_source": self.scale_source,
                               "sfm": self.sfm}
        if self.extra is not None:
            out["extra"] = self.extra
        return out

    @classmethod
    def from_json(cls, data: dict) -> "World":
        return cls([WorldFrame.from_json(f) for f in data["frames"]],
                   [WorldObject.from_json(o) for o in data["objects"]], data["scale_source"], dict(data["sfm"]),
                   data.get("extra"))


def object_in_camera(T_world_cam: np.ndarray, T_world_obj: np.ndarray) -> np.ndarray:
    """Object→camera 4×4 (OpenCV camera frame) from camera→world and object→world (rigid, metres)."""
    T_wc = np.asarray(T_world_cam, dtype=np.float64)
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    T_cw = np.eye(4)
    T_cw[:3, :3] = R.T
    T_cw[:3, 3] = -R.T @ t
    return T_cw @ np.asarray(T_world_obj, dtype=np.float64)


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def load_schema() -> dict:
    """The JSON Schema (dict) of world.json."""
    with open(SCHEMA_PATH, "r", encoding="utf-8") as fh:
        return json.load(fh)


def _rigid_errors(T: Any, where: str) -> list[str]:
    T = np.asarray(T, dtype=np.float64)
    errors = []
    if np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9:
        errors.append(f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    orth = float(np.abs(R.T @ R - np.eye(3)).max())
    if orth > ROTATION_TOL or np.linalg.det(R) <= 0:
        errors.append(f"{where}: rotation block is not a rotation (|RᵀR−I|max={orth:.2e}, det={np.linalg.det(R):.4f})")
    return errors


def world_errors(data: Any) -> list[str]:
    """Every problem of a decoded world.json (empty when it is valid)."""
    schema = load_schema()
    errors = schema_errors(data, schema, schema, "world")
    if errors:
        return errors
    if int(data["schema_version"].split(".")[0]) != SCHEMA_MAJOR:
        return [f"world.schema_version: {data['schema_version']} is not readable (this reader knows {SCHEMA_MAJOR}.x)"]
    seen: set[int] = set()
    for i, rec in enumerate(data["frames"]):
        if rec["frame"] in seen:
            errors.append(f"world.frames[{i}]: frame {rec['frame']} appears twice")
        seen.add(rec["frame"])
        if rec["T_world_cam"] is not None:
            errors += _rigid_errors(rec["T_world_cam"], f"world.frames[{i}].T_world_cam")
    tracks: set[int] = set()
    for i, obj in enumerate(data["objects"]):
        if obj["track_id"] in tracks:
            errors.append(f"world.objects[{i}]: track_id {obj['track_id']} appears twice")
        tracks.add(obj["track_id"])
        errors += _rigid_errors(obj["T_world_obj"], f"world.objects[{i}] (track {obj['track_id']}).T_world_obj")
    if data["scale_source"] == "none" and data["objects"]:
        errors.append("world.objects: a world without metric scale (scale_source 'none') cannot hold objects")
    return errors


def check_world(data: Any, where: str = "") -> None:
    """Raise :class:`WorldFormatError` listing the problems of a decoded world.json."""
    errors = world_errors(data)
    if errors:
        prefix = f"{where}: " if where else ""
        raise WorldFormatError(prefix + "; ".join(errors[:8]) + (f" (+{len(errors) - 8} more)" if len(errors) > 8 else ""))


def validate_with_jsonschema(data: dict) -> None:
    """Full JSON Schema validation with the ``jsonschema`` package (tests, CI; not in Blender)."""
    import jsonschema  # deferred: not available inside Blender

    jsonschema.Draft202012Validator(load_schema()).validate(data)


# --------------------------------------------------------------------------------------
# Reading and writing
# --------------------------------------------------------------------------------------
def read_world(path: str | os.PathLike) -> World:
    """Read and check a world.json file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"world file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise WorldFormatError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    check_world(data, str(path))
    return World.from_json(data)


def write_world(path: str | os.PathLike, world: World | dict, overwrite: bool = True) -> Path:
    """Write ``world`` to ``path`` atomically, checked first (nothing is written if it is invalid).

    With ``overwrite=False`` an existing file is an error (``FileExistsError``).
    """
    path = Path(path)
    if not overwrite and path.exists():
        raise FileExistsError(f"refusing to overwrite existing world file {path}")
    data = world.to_json() if isinstance(world, World) else world
    check_world(data, str(path))
    atomic_write_text(path, json.dumps(data, indent=1, allow_nan=False) + "\n")
    return path


__all__ = ["SCHEMA_VERSION", "SCHEMA_PATH", "WORLD_FILE", "WorldFormatError", "WorldFrame", "WorldObject", "World",
           "object_in_camera", "load_schema", "world_errors", "check_world", "validate_with_jsonschema",
           "read_world", "write_world"]
