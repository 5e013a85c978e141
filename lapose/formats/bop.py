"""BOP files (https://bop.felk.cvut.cz/): camera intrinsics and the BOP'19 results CSV.

Camera files, read by :func:`read_camera_file` (with the project's own ``camera.json``, which
``lapose run`` takes in the same place):

* ``camera.json`` of the generator: ``{"K": 3x3, "width": W, "height": H}``;
* a BOP ``camera*.json``: ``{"fx", "fy", "cx", "cy", "width", "height", ...}``;
* a BOP ``scene_camera.json``: ``{"<im_id>": {"cam_K": [9 numbers], ...}, ...}``, one K per image
  (BOP stores no image size there, so the caller gives it).

Every value is checked when the file is read, naming the file and the field: numbers must be
finite (focal lengths > 0), sizes positive integers, and the principal point must lie inside the image.

Results CSV (:func:`write_bop_csv`, :func:`read_bop_csv`): the BOP'19 columns
``scene_id,im_id,obj_id,score,R,t,time`` (R row-major, t in **millimetres**, as the BOP toolkit
expects; obj_id = NOCS class id 1..6) plus the extension columns ``size`` (box extents x y z in
mm) and ``track_id`` in ``bop_results.csv``.  The BOP toolkit's ``load_bop_results`` rejects lines
with more than 7 fields, so ``bop_results_bop19.csv`` holds the same rows with the 7 standard columns only.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from lapose.categories import category
from lapose.geometry import Intrinsics

from .atomic import atomic_write_bytes
from .poses import FramePoses

BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
BOP_EXT_HEADER = BOP_HEADER + ",size,track_id"


# ---------------------------------------------------------------------------- camera files
def _read_json(path: str) -> object:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise ValueError(f"camera file {path!r} is not valid JSON: {exc}") from exc


def _number(value: object, path: str, field_name: str) -> float:
    """A finite real number from a camera file (not a string, bool or null), else an error naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"camera file {path!r}: field {field_name!r} must be a number, got {json.dumps(value)}")
    if not math.isfinite(value):
        raise ValueError(f"camera file {path!r}: field {field_name!r} must be finite, got {value}")
    return float(value)


def _pixels(value: object, path: str, field_name: str) -> int:
    """A positive whole number of pixels (``640`` or ``640.0``), else an error naming the field."""
    number = _number(value, path, field_name)
    if number <= 0 or number != int(number):
        raise ValueError(f"camera file {path!r}: field {field_name!r} must be a positive whole number of pixels, "
                         f"got {json.dumps(value)}")
    return int(number)


def _matrix(value: object, path: str, field_name: str) -> np.ndarray:
    """A 3x3 (or 9 numbers) K of finite numbers, else an error naming the field and the expected form."""
    form = "a 3x3 list of numbers [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]" if field_name == "K" else "9 numbers"
    flat = value if isinstance(value, list) else None
    if flat is not None and all(isinstance(row, list) for row in flat):
        flat = [v for row in flat for v in row] if all(len(row) == 3 for row in flat) and len(flat) == 3 else None
    if flat is None or len(flat) != 9:
        raise ValueError(f"camera file {path!r}: field {field_name!r} must be {form}, got {json.dumps(value)[:80]}")
    numbers = [_number(v, path, f"{field_name}[{i // 3}][{i % 3}]") for i, v in enumerate(flat)]
    return np.array(numbers, dtype=np.float64).reshape(3, 3)


def _intrinsics(K: np.ndarray, width: int, height: int, path: str, field_name: str) -> Intrinsics:
    try:
        intr = Intrinsics.from_K(K, width, height)
    except ValueError as exc:
        raise ValueError(f"camera file {path!r}: field {field_name!r}: {exc}") from None
    check_principal_point(intr, path, field_name)
    return intr


def check_principal_point(intr: Intrinsics, path: str, field_name: str) -> None:
    """``ValueError`` naming ``path`` and ``field_name`` when (cx, cy) lies outside the image."""
    if not (0.0 <= intr.cx <= intr.width and 0.0 <= intr.cy <= intr.height):
        raise ValueError(f"camera file {path!r}: principal point ({intr.cx:g}, {intr.cy:g}) in {field_name!r} lies "
                         f"outside the {intr.width}x{intr.height} image; expected 0 <= cx <= width and "
                         f"0 <= cy <= height (wrong camera file?)")


def read_camera_file(path: str, image_size: tuple[int, int]) -> tuple[Intrinsics | None, dict[int, Intrinsics]]:
    """(shared intrinsics or None, intrinsics per BOP image id) of a camera file (see the module doc).

    ``image_size`` = (width, height) is the size given to a ``scene_camera.json``'s Ks.  Raises
    ``FileNotFoundError`` for a missing file and ``ValueError`` naming the field for a bad one.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"camera file {path!r} does not exist")
    data = _read_json(path)
    width, height = image_size
    if isinstance(data, dict) and "K" in data:
        for key in ("width", "height"):
            if key not in data:
                raise ValueError(f"camera file {path!r} lacks {key!r}: expected keys K, width, height")
        return _intrinsics(_matrix(data["K"], path, "K"), _pixels(data["width"], path, "width"),
                           _pixels(data["height"], path, "height"), path, "K"), {}
    if isinstance(data, dict) and {"fx", "fy", "cx", "cy"} <= set(data):
        if "width" not in data or "height" not in data:
            raise ValueError(f"camera file {path!r} lacks 'width'/'height'")
        fx, fy, cx, cy = (_number(data[k], path, k) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return _intrinsics(K, _pixels(data["width"], path, "width"), _pixels(data["height"], path, "height"),
                           path, "fx, fy, cx, cy"), {}
    if isinstance(data, dict) and data and all(isinstance(v, dict) and "cam_K" in v for v in data.values()):
        per_image = {}
        for key, entry in data.items():
            if not str(key).isdigit():
                raise ValueError(f"scene_camera file {path!r}: image id {key!r} is not an integer")
            K = _matrix(entry["cam_K"], path, f"{key}.cam_K")
            per_image[int(key)] = _intrinsics(K, width, height, path, f"{key}.cam_K")
        return None, per_image
    raise ValueError(f"camera file {path!r} is neither camera.json (K, width, height), a BOP camera file "
                     f"(fx, fy, cx, cy, width, height) nor a BOP scene_camera.json (cam_K per image)")


# ---------------------------------------------------------------------------- results CSV
def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def bop_rows(frames: list[FramePoses], im_ids: dict[int, int], scene_id: int = 0,
             times: dict[int, float] | None = None) -> list[tuple[str, str]]:
    """(standard line, extended line) per instance; ``im_ids`` maps frame index → BOP im_id."""
    rows = []
    for fp in frames:
        time = -1.0 if times is None else float(times.get(fp.frame, -1.0))
        for inst in fp.instances:
            base = (f"{scene_id},{im_ids[fp.frame]},{category(inst.category).class_id},{float(inst.score)!r},"
                    f"{_fmt(inst.R)},{_fmt(inst.t * 1000.0)},{time!r}")
            rows.append((base, f"{base},{_fmt(inst.size * 1000.0)},{inst.track_id}"))
    return rows


def write_bop_csv(out_dir: str | os.PathLike, frames: list[FramePoses], im_ids: dict[int, int],
                  scene_id: int = 0, times: dict[int, float] | None = None) -> list[Path]:
    """Write the extended and the standard BOP CSV (atomically) into ``out_dir``."""
    out_dir = Path(out_dir)
    rows = bop_rows(frames, im_ids, scene_id, times)
    ext = out_dir / "bop_results.csv"
    std = out_dir / "bop_results_bop19.csv"
    atomic_write_bytes(ext, ("\n".join([BOP_EXT_HEADER] + [r[1] for r in rows]) + "\n").encode())
    atomic_write_bytes(std, ("\n".join([BOP_HEADER] + [r[0] for r in rows]) + "\n").encode())
    return [ext, std]


def read_bop_csv(path: str | os.PathLike) -> list[dict]:
    """Read a BOP results CSV (standard or with our extension columns): R (3, 3), t and size in mm."""
    lines = Path(path).read_text().strip().splitlines()
    header = lines[0].split(",")
    out = []
    for line in lines[1:]:
        cells = dict(zip(header, line.split(",")))
        row = {"scene_id": int(cells["scene_id"]), "im_id": int(cells["im_id"]), "obj_id": int(cells["obj_id"]),
               "score": float(cells["score"]), "R": np.array(cells["R"].split(), float).reshape(3, 3),
               "t": np.array(cells["t"].split(), float), "time": float(cells["time"])}
        if "size" in cells:
            row["size"] = np.array(cells["size"].split(), float)
        if "track_id" in cells:
            row["track_id"] = int(cells["track_id"])
        out.append(row)
    return out
