"""Camera intrinsics for a run: ``camera.json``, BOP camera files (read by :mod:`lapose.formats.bop`),
or a field of view.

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

import os
from dataclasses import dataclass, field, replace

from lapose.formats import bop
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
                    bop.check_principal_point(intr, self.source, f"cam_K of image {key}")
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


def load_camera_file(path: str, frame_size: tuple[int, int]) -> CameraModel:
    """Parse a camera file (:func:`lapose.formats.bop.read_camera_file`) and check it against
    ``frame_size`` = (width, height) of the frames."""
    default, per_image = bop.read_camera_file(path, frame_size)
    cam = CameraModel(default, per_image, source=path)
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
