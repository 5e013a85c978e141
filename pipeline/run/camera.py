"""Camera intrinsics for a run: ``camera.json``, BOP camera files, or a field of view.

Accepted files:

* ``camera.json`` written by the generator: ``{"K": 3x3, "width": W, "height": H}``;
* a BOP ``camera*.json``: ``{"fx", "fy", "cx", "cy", "width", "height", ...}``;
* a BOP ``scene_camera.json``: ``{"<im_id>": {"cam_K": [9 numbers], ...}, ...}``, one K per
  image (BOP stores no image size there, so the size is taken from the frames).

A K whose image size differs from the frames is an error: rescaling intrinsics silently
would hide a wrong calibration file.  Every value is checked when the file is read, naming the
file and the field: numbers must be finite (focal lengths > 0), sizes positive integers, and
the principal point must lie inside the image.  With ``--fov`` (or a BOP ``scene_camera.json``,
which stores no size) each frame gets the intrinsics of its own size, so frames of mixed sizes
work; a ``camera.json`` is for one size only.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace

import numpy as np

from lapose.geometry import Intrinsics

#: File names looked for inside the input folder when no camera is given.
AUTO_CAMERA_FILES: tuple[str, ...] = ("camera.json", "scene_camera.json")

CAMERA_HELP = ("give the intrinsics with --camera FILE (camera.json with K, width, height, or a BOP "
               "scene_camera.json) or --fov DEGREES (horizontal field of view, for footage of unknown intrinsics)")


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of every frame: one shared K, or one per BOP image id.

    ``per_image`` maps an integer image id to its Intrinsics; frames whose name is that id
    (``000012.png`` → 12) use it, the others use ``default``.
    """

    default: Intrinsics | None
    per_image: dict[int, Intrinsics] = field(default_factory=dict)
    source: str = ""
    #: ``--fov``: the horizontal field of view (degrees); each frame's K is built for its own size.
    fov: float | None = None

    def for_frame(self, name: str, index: int, size: tuple[int, int] | None = None) -> Intrinsics:
        """Intrinsics of the frame named ``name`` (file stem) at sequence position ``index``.

        ``size`` = (width, height) of that frame: used by ``--fov`` and by ``scene_camera.json``
        (which stores no image size); a camera.json keeps its own size (checked by :func:`check_size`).
        """
        if self.fov is not None and size is not None:
            return Intrinsics.from_fov(self.fov, int(size[0]), int(size[1]))
        if self.per_image:
            key = int(name) if name.isdigit() else index
            if key in self.per_image:
                intr = self.per_image[key]
                if size is not None and (intr.width, intr.height) != tuple(size):
                    intr = replace(intr, width=int(size[0]), height=int(size[1]))
                    _check_principal_point(intr, self.source, f"cam_K of image {key}")
                return intr
            if self.default is None:
                raise ValueError(f"{self.source}: no cam_K for image id {key} (frame {name!r}); expected one "
                                 f"entry per frame, keyed by the frame number")
        assert self.default is not None
        return self.default

    def to_dict(self) -> dict:
        """JSON-able description for the run manifest."""
        out: dict = {"source": self.source}
        if self.fov is not None:
            out["fov"] = self.fov
        if self.default is not None:
            out["default"] = self.default.to_dict()
        if self.per_image:
            out["per_image"] = {str(k): v.to_dict() for k, v in sorted(self.per_image.items())}
        return out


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
    _check_principal_point(intr, path, field_name)
    return intr


def _check_principal_point(intr: Intrinsics, path: str, field_name: str) -> None:
    if not (0.0 <= intr.cx <= intr.width and 0.0 <= intr.cy <= intr.height):
        raise ValueError(f"camera file {path!r}: principal point ({intr.cx:g}, {intr.cy:g}) in {field_name!r} lies "
                         f"outside the {intr.width}x{intr.height} image; expected 0 <= cx <= width and "
                         f"0 <= cy <= height (wrong camera file?)")


def load_camera_file(path: str, frame_size: tuple[int, int]) -> CameraModel:
    """Parse a camera file and check it against ``frame_size`` = (width, height) of the frames."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"camera file {path!r} does not exist")
    data = _read_json(path)
    width, height = frame_size
    if isinstance(data, dict) and "K" in data:
        for key in ("width", "height"):
            if key not in data:
                raise ValueError(f"camera file {path!r} lacks {key!r}: expected keys K, width, height")
        cam = CameraModel(_intrinsics(_matrix(data["K"], path, "K"), _pixels(data["width"], path, "width"),
                                      _pixels(data["height"], path, "height"), path, "K"), source=path)
    elif isinstance(data, dict) and {"fx", "fy", "cx", "cy"} <= set(data):
        if "width" not in data or "height" not in data:
            raise ValueError(f"camera file {path!r} lacks 'width'/'height'")
        fx, fy, cx, cy = (_number(data[k], path, k) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cam = CameraModel(_intrinsics(K, _pixels(data["width"], path, "width"), _pixels(data["height"], path, "height"),
                                      path, "fx, fy, cx, cy"), source=path)
    elif isinstance(data, dict) and data and all(isinstance(v, dict) and "cam_K" in v for v in data.values()):
        per_image = {}
        for key, entry in data.items():
            if not str(key).isdigit():
                raise ValueError(f"scene_camera file {path!r}: image id {key!r} is not an integer")
            K = _matrix(entry["cam_K"], path, f"{key}.cam_K")
            per_image[int(key)] = _intrinsics(K, width, height, path, f"{key}.cam_K")
        cam = CameraModel(None, per_image, source=path)
    else:
        raise ValueError(f"camera file {path!r} is neither camera.json (K, width, height), a BOP camera file "
                         f"(fx, fy, cx, cy, width, height) nor a BOP scene_camera.json (cam_K per image)")
    if cam.default is not None:
        check_size(cam.default, frame_size, path)
    return cam


def check_size(intrinsics: Intrinsics, frame_size: tuple[int, int], source: str) -> None:
    """Raise ``ValueError`` when the intrinsics' image size is not the frames' size."""
    width, height = frame_size
    if (int(intrinsics.width), int(intrinsics.height)) != (int(width), int(height)):
        raise ValueError(f"camera {source!r} is for {intrinsics.width}x{intrinsics.height} images but the frames "
                         f"are {width}x{height}; give the matching camera file (intrinsics are not rescaled)")


def resolve_camera(camera: str | None, fov: float | None, input_path: str,
                   frame_size: tuple[int, int]) -> CameraModel:
    """Pick the camera of a run: ``--camera``, else ``--fov``, else a camera file in the input folder.

    Raises ``ValueError`` with instructions when none is available, and for both flags at once.
    """
    if camera is not None and fov is not None:
        raise ValueError("give either --camera or --fov, not both")
    if camera is not None:
        return load_camera_file(camera, frame_size)
    if fov is not None:
        width, height = frame_size
        return CameraModel(Intrinsics.from_fov(float(fov), width, height), source=f"--fov {fov}", fov=float(fov))
    folder = input_path if os.path.isdir(input_path) else os.path.dirname(input_path)
    for candidate in AUTO_CAMERA_FILES:
        path = os.path.join(folder or ".", candidate)
        if os.path.isfile(path):
            return load_camera_file(path, frame_size)
    raise ValueError(f"no camera intrinsics for {input_path!r} (no {' or '.join(AUTO_CAMERA_FILES)} beside the "
                     f"frames): {CAMERA_HELP}")
