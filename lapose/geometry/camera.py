"""Pinhole intrinsics, projection and the K ↔ Blender camera mapping.

Conventions (used everywhere in the project):

* Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), u grows
  right, v grows down.
* Camera frame is OpenCV's: +x right, +y down, +z forward (optical axis).  Units: metres.
* ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.

Blender's camera is parameterised by focal length, sensor size/fit, lens shift and pixel
aspect.  :func:`blender_camera_from_K` and :func:`K_from_blender_camera` convert between the
two exactly (principal point as shift, fx ≠ fy through pixel aspect, portrait frames).
They are pure numpy so they can be tested without Blender; the add-on and the data
generator apply the resulting numbers to ``bpy`` objects.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not all(np.isfinite([self.fx, self.fy, self.cx, self.cy])):
            raise ValueError(f"intrinsics must be finite numbers, got fx={self.fx}, fy={self.fy}, "
                             f"cx={self.cx}, cy={self.cy}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """Build from a 3×3 matrix; rejects skew and a non-unit last row."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 or np.abs(K[2] - (0, 0, 1)).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
            raise ValueError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_fov(cls, fov_x_deg: float, width: int, height: int) -> "Intrinsics":
        """Square pixels, centred principal point, horizontal field of view in degrees."""
        if not 0.0 < fov_x_deg < 180.0:
            raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {fov_x_deg}")
        f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))

    def to_dict(self) -> dict:
        """The ``camera.json`` form: ``{"K": 3x3 list, "width": W, "height": H}``."""
        return {"K": self.K.tolist(), "width": int(self.width), "height": int(self.height)}

    @classmethod
    def from_dict(cls, data: dict) -> "Intrinsics":
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming a missing field."""
        for key in ("K", "width", "height"):
            if key not in data:
                raise ValueError(f"camera description lacks {key!r}: expected keys K, width, height")
        return cls.from_K(np.asarray(data["K"], dtype=np.float64), int(data["width"]), int(data["height"]))


#: REAL275 intrinsics (640×480), the default of the data generator.
REAL275 = Intrinsics(591.0125, 590.16775, 322.525, 244.11084, 640, 480)
#: CAMERA25 intrinsics (640×480).
CAMERA25 = Intrinsics(577.5, 577.5, 319.5, 239.5, 640, 480)


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project (..., 3) camera-frame points (metres, OpenCV frame) to (..., 2) pixels."""
    points = np.asarray(points, dtype=np.float64)
    uvw = points @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def backproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift (..., 2) pixels with z-depth (...,) in metres to (..., 3) OpenCV camera points."""
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1)


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project an (H, W) z-depth image (metres) to an (H, W, 3) map of camera points."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    return backproject(np.stack([u, v], axis=-1), depth, K)


@dataclass(frozen=True)
class BlenderCameraParams:
    """Numbers to set on a Blender camera + render settings to reproduce a K exactly.

    ``lens`` and ``sensor_size`` in millimetres; ``sensor_fit`` is 'HORIZONTAL' or
    'VERTICAL' (``sensor_size`` is then the sensor width resp. height); shifts are in
    units of the fitted sensor side, as Blender defines them.
    """

    lens: float
    sensor_fit: str
    sensor_size: float
    shift_x: float
    shift_y: float
    pixel_aspect_x: float
    pixel_aspect_y: float
    resolution_x: int
    resolution_y: int


def blender_camera_from_K(intrinsics: Intrinsics, sensor_size: float = 36.0) -> BlenderCameraParams:
    """Blender camera parameters that reproduce ``intrinsics`` exactly.

    fx ≠ fy is expressed through pixel aspect (Blender's y correction = fx/fy), the
    principal point through lens shift (OpenCV pixel centres are at integers, Blender's
    image plane is continuous, hence the +0.5), and portrait frames fit vertically.
    """
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    w, h = int(intrinsics.width), int(intrinsics.height)
    ycor = fx / fy
    asp_x, asp_y = (1.0, ycor) if ycor >= 1.0 else (1.0 / ycor, 1.0)
    dcx = (cx + 0.5) - w / 2.0
    dcy = (cy + 0.5) - h / 2.0
    # Fit the longer side (landscape: horizontal, portrait: vertical), as verified in
    # docs/conventions.md; the fit is explicit so Blender's AUTO rule never applies.
    if w >= h:
        return BlenderCameraParams(fx * sensor_size / w, "HORIZONTAL", sensor_size,
                                   -dcx / w, dcy * ycor / w, asp_x, asp_y, w, h)
    return BlenderCameraParams(fy * sensor_size / h, "VERTICAL", sensor_size,
                               -dcx / (ycor * h), dcy / h, asp_x, asp_y, w, h)


def K_from_blender_camera(params: BlenderCameraParams) -> Intrinsics:
    """Inverse of :func:`blender_camera_from_K`."""
    w, h = params.resolution_x, params.resolution_y
    ycor = params.pixel_aspect_y / params.pixel_aspect_x
    if params.sensor_fit == "HORIZONTAL":
        fx = params.lens * w / params.sensor_size
        dcx = -params.shift_x * w
        dcy = params.shift_y * w / ycor
    elif params.sensor_fit == "VERTICAL":
        fy_ = params.lens * h / params.sensor_size
        fx = fy_ * ycor
        dcx = -params.shift_x * ycor * h
        dcy = params.shift_y * h
    else:
        raise ValueError(f"sensor_fit must be 'HORIZONTAL' or 'VERTICAL', got {params.sensor_fit!r}")
    fy = fx / ycor
    return Intrinsics(fx, fy, dcx + w / 2.0 - 0.5, dcy + h / 2.0 - 0.5, w, h)
