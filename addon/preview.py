"""AR preview: the proxies rendered with Cycles (CPU) and composited over the footage."""
from __future__ import annotations

import os

import bpy
import numpy as np
from mathutils import Matrix

from . import blender_io as bio

SHADOW_CATCHER = "LaPose Shadow Catcher"
LIGHT = "LaPose Sun"


def _ensure_light(scene, root) -> None:
    light = next((o for o in root.all_objects if o.get(bio.TAG) == "light"), None)
    if light is None:
        light = bpy.data.objects.new(LIGHT, bpy.data.lights.new(LIGHT, "SUN"))
        light[bio.TAG] = "light"
        root.objects.link(light)
    light.data.energy = 3.0
    cam = bio.lapose_camera(scene)
    # Light from above and behind the camera: world up of the camera's OpenCV frame is −y.
    T = bio.camera_T_world_cv(cam)
    up = -T[:3, 1]
    direction = -(0.7 * up + 0.5 * T[:3, 2])   # light travels down and away from the camera
    z = -direction / np.linalg.norm(direction)   # a sun shines along its local −z
    x = np.cross(up, z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else T[:3, 0]
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z], 1)
    light.matrix_world = Matrix(M.tolist())


def update_shadow_catcher(scene, enable: bool) -> bpy.types.Object | None:
    """A large plane under the objects that only catches their shadows (Cycles shadow catcher).

    The support plane is estimated from the first frame's poses: its normal is the mean object up
    axis (NOCS +y in camera coordinates), through the lowest object bottom.
    """
    root = bio.find_root(scene)
    plane = next((o for o in root.all_objects if o.get(bio.TAG) == "shadow_catcher"), None)
    if not enable:
        if plane is not None:
            mesh = plane.data
            bpy.data.objects.remove(plane)
            if mesh.users == 0:
                bpy.data.meshes.remove(mesh)
        return None
    cam = bio.lapose_camera(scene)
    T = bio.camera_T_world_cv(cam)
    ups, bottoms = [], []
    for obj in bio.proxies(scene).values():
        frames = sorted(bio.frames_data(obj))
        R, t, size = bio.current_pose(obj, cam, frames[0])
        ups.append(R[:, 1])
        bottoms.append(t - R[:, 1] * size[1] / 2.0)
    if not ups:
        return None
    up = np.mean(ups, axis=0)
    up /= np.linalg.norm(up)
    offset = min(float(np.dot(b, up)) for b in bottoms)
    centre_cv = np.mean(bottoms, axis=0)
    centre_cv = centre_cv - (np.dot(centre_cv, up) - offset) * up
    if plane is None:
        mesh = bpy.data.meshes.new(SHADOW_CATCHER)
        mesh.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
        plane = bpy.data.objects.new(SHADOW_CATCHER, mesh)
        plane[bio.TAG] = "shadow_catcher"
        root.objects.link(plane)
    plane.is_shadow_catcher = True
    z = T[:3, :3] @ up
    x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z], 1) * 5.0
    M[:3, 3] = T[:3, :3] @ centre_cv + T[:3, 3]
    plane.matrix_world = Matrix(M.tolist())
    return plane


def configure_preview(scene, samples: int = 16, shadow_catcher: bool = False, threads: int = 0) -> None:
    """Cycles CPU render settings for the AR preview; footage stays untouched (Standard view)."""
    root = bio.find_root(scene)
    if root is None:
        raise ValueError("import LaPose poses first (File > Import > LaPose poses)")
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = max(1, int(samples))
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    if threads:
        r.threads_mode, r.threads = "FIXED", int(threads)
    r.film_transparent = True
    r.use_compositing = True
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    if scene.world is None:
        scene.world = bpy.data.worlds.new("LaPose World")
    scene.world.color = (0.05, 0.05, 0.05)
    _ensure_light(scene, root)
    update_shadow_catcher(scene, shadow_catcher)
    spec = bio.footage(scene)
    image = bio.load_footage(spec) if spec else None
    bio.build_compositor(scene, image, spec)


def render_preview(scene, output: str, kind: str = "IMAGES", frame_start: int | None = None,
                   frame_end: int | None = None, samples: int = 16, shadow_catcher: bool = False,
                   threads: int = 0) -> list[str]:
    """Render the AR preview of frames [frame_start, frame_end] (default: all imported frames).

    ``kind='IMAGES'``: PNG files ``<output>/preview_<frame>.png``; ``kind='VIDEO'``: one H.264
    MP4 at ``output``.  Returns the written paths.
    """
    configure_preview(scene, samples, shadow_catcher, threads)
    r = scene.render
    start = scene.frame_start if frame_start is None else int(frame_start)
    end = scene.frame_end if frame_end is None else int(frame_end)
    if end < start:
        raise ValueError(f"empty frame range {start}..{end}")
    old_range = (scene.frame_start, scene.frame_end, scene.frame_current)
    output = os.path.abspath(bpy.path.abspath(output))
    settings = r.image_settings
    try:
        scene.frame_start, scene.frame_end = start, end
        if kind == "IMAGES":
            os.makedirs(output, exist_ok=True)
            if hasattr(settings, "media_type"):
                settings.media_type = "IMAGE"
            settings.file_format = "PNG"
            settings.color_mode = "RGB"
            settings.color_depth = "8"
            r.filepath = os.path.join(output, "preview_")
            r.use_file_extension = True
            bpy.ops.render.render(animation=True, scene=scene.name)
            paths = [r.frame_path(frame=f) for f in range(start, end + 1)]
        elif kind == "VIDEO":
            os.makedirs(os.path.dirname(output) or ".", exist_ok=True)
            if hasattr(settings, "media_type"):
                settings.media_type = "VIDEO"
            settings.file_format = "FFMPEG"
            r.ffmpeg.format = "MPEG4"
            r.ffmpeg.codec = "H264"
            r.use_file_extension = False
            r.filepath = output
            bpy.ops.render.render(animation=True, scene=scene.name)
            paths = [output]
        else:
            raise ValueError(f"preview kind must be IMAGES or VIDEO, got {kind!r}")
    finally:
        scene.frame_start, scene.frame_end = old_range[0], old_range[1]
        scene.frame_set(old_range[2])
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        raise RuntimeError(f"render finished but these files are missing: {missing[:3]}")
    return paths
