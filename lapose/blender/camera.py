"""Applying a K (``lapose.geometry.Intrinsics``) to a Blender camera and its render settings."""
from __future__ import annotations

from ..geometry.camera import Intrinsics, blender_camera_from_K


def apply_intrinsics(render, camera_data, intrinsics: Intrinsics, clip_end: float = 1000.0) -> None:
    """Set ``camera_data`` (a ``bpy.types.Camera``) and ``render`` (``scene.render``) so that
    Blender projects exactly like ``intrinsics`` (see :func:`lapose.geometry.blender_camera_from_K`).

    Resolution at 100 %, pixel aspect for fx ≠ fy, the principal point as lens shift.
    Clipping from 1 cm to ``clip_end`` metres.
    """
    params = blender_camera_from_K(intrinsics)
    render.resolution_x, render.resolution_y = params.resolution_x, params.resolution_y
    render.resolution_percentage = 100
    render.pixel_aspect_x, render.pixel_aspect_y = params.pixel_aspect_x, params.pixel_aspect_y
    camera_data.type, camera_data.lens_unit = "PERSP", "MILLIMETERS"
    camera_data.sensor_fit = params.sensor_fit
    if params.sensor_fit == "HORIZONTAL":
        camera_data.sensor_width = params.sensor_size
    else:
        camera_data.sensor_height = params.sensor_size
    camera_data.lens = params.lens
    camera_data.shift_x, camera_data.shift_y = params.shift_x, params.shift_y
    camera_data.clip_start, camera_data.clip_end = 0.01, clip_end
