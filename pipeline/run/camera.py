"""Camera intrinsics for a run: ``camera.json``, BOP camera files, or a field of view.

Accepted files:

* ``camera.json`` written by the generator: ``{"K": 3x3, "width": W, "height": H}``;
* a BOP ``camera*.json``: ``{"fx", "fy", "cx", "cy", "width", "height", ...}``;
* a BOP ``scene_camera.json``: ``{"<im_id>": {"cam_K": [9 numbers], ...}, ...}``, one K per
  image (BOP stores no image size there, so the size is taken from the frames).

A K whose image size differs from the frames is an error: rescaling intrinsics silently
would hide a wrong calibration file.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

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

    def for_frame(self, name: str, index: int) -> Intrinsics:
        """Intrinsics of the frame named ``name`` (file stem) at sequence position ``index``."""
        if self.per_image:
            key = int(name) if name.isdigit() else index
            if key in self.per_image:
                return self.per_image[key]
            if self.default is None:
                raise ValueError(f"{self.source}: no cam_K for image id {key} (frame {name!r})")
        assert self.default is not None
        return self.default

    def to_dict(self) -> dict:
        """JSON-able description for the run manifest."""
        out: dict = {"source": self.source}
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


def load_camera_file(path: str, frame_size: tuple[int, int]) -> CameraModel:
    """Parse a camera file and check it against ``frame_size`` = (width, height) of the frames."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"camera file {path!r} does not exist")
    data = _read_json(path)
    width, height = frame_size
    if isinstance(data, dict) and "K" in data:
        cam = CameraModel(Intrinsics.from_dict(data), source=path)
    elif isinstance(data, dict) and {"fx", "fy", "cx", "cy"} <= set(data):
        if "width" not in data or "height" not in data:
            raise ValueError(f"camera file {path!r} lacks 'width'/'height'")
        cam = CameraModel(Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
                                     int(data["width"]), int(data["height"])), source=path)
    elif isinstance(data, dict) and data and all(isinstance(v, dict) and "cam_K" in v for v in data.values()):
        per_image = {}
        for key, entry in data.items():
            if not str(key).isdigit():
                raise ValueError(f"scene_camera file {path!r}: image id {key!r} is not an integer")
            K = np.asarray(entry["cam_K"], dtype=np.float64)
            if K.size != 9:
                raise ValueError(f"scene_camera file {path!r}: cam_K of image {key} has {K.size} numbers, expected 9")
            intr = Intrinsics.from_K(K.reshape(3, 3), width, height)
            if not (0.0 <= intr.cx <= width and 0.0 <= intr.cy <= height):
                raise ValueError(f"scene_camera file {path!r}: principal point ({intr.cx}, {intr.cy}) of image "
                                 f"{key} lies outside the {width}x{height} frames; wrong camera file?")
            per_image[int(key)] = intr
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
        return CameraModel(Intrinsics.from_fov(float(fov), width, height), source=f"--fov {fov}")
    folder = input_path if os.path.isdir(input_path) else os.path.dirname(input_path)
    for candidate in AUTO_CAMERA_FILES:
        path = os.path.join(folder or ".", candidate)
        if os.path.isfile(path):
            return load_camera_file(path, frame_size)
    raise ValueError(f"no camera intrinsics for {input_path!r} (no {' or '.join(AUTO_CAMERA_FILES)} beside the "
                     f"frames): {CAMERA_HELP}")
