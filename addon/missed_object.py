"""Add an object the detector missed: a box on one frame → ``lapose add-object`` → a new tracked proxy.

The annotator places a rectangle ("LaPose box", a wire mesh in front of the LaPose camera) over
the object in camera view — or types its pixel box — on the frame where it is best seen.  The
add-on runs the installed ``lapose`` command (its path is an add-on preference; no torch here)
in a subprocess::

    lapose add-object POSES --frame F --box X1,Y1,X2,Y2 --category C --out OUT

which follows the box through the footage, poses the object on every frame it stays visible in,
and writes ``OUT/poses.jsonl``; its track is added to the scene as a new proxy
(:func:`blender_io.add_tracks`).  OUT defaults to ``added_objects/frame<F>_<category>_<n>/``
beside the imported poses file.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import blender_io as bio

BOX_NAME = "LaPose box"
BOX_ROLE = "box"


def _intrinsics(cam_obj) -> tuple[np.ndarray, int, int]:
    data = json.loads(cam_obj["lapose_K"])
    return np.asarray(data["K"], np.float64), int(data["width"]), int(data["height"])


def placed_box(scene) -> bpy.types.Object | None:
    root = bio.find_root(scene)
    return None if root is None else next((o for o in root.all_objects if o.get(bio.TAG) == BOX_ROLE), None)


def place_box(scene, box_px=None, depth_m: float = 1.0) -> bpy.types.Object:
    """Create (or reset) the "LaPose box" rectangle covering pixel box ``box_px`` (x1, y1, x2, y2; default:
    the middle quarter of the image) at ``depth_m`` in front of the LaPose camera; move or scale it in
    camera view to frame the missed object."""
    cam_obj = bio.lapose_camera(scene)
    if cam_obj is None:
        raise ValueError("this scene has no imported LaPose poses (File > Import > LaPose poses)")
    K, w, h = _intrinsics(cam_obj)
    x1, y1, x2, y2 = box_px if box_px is not None else (w / 4, h / 4, 3 * w / 4, 3 * h / 4)
    T = bio.camera_T_world_cv(cam_obj)
    corners = []
    for u, v in ((x1, y1), (x2, y1), (x2, y2), (x1, y2)):
        p_cv = np.array([(u - K[0, 2]) / K[0, 0] * depth_m, (v - K[1, 2]) / K[1, 1] * depth_m, depth_m, 1.0])
        corners.append(tuple((T @ p_cv)[:3]))
    obj = placed_box(scene)
    mesh = bpy.data.meshes.new(BOX_NAME)
    mesh.from_pydata(corners, [(0, 1), (1, 2), (2, 3), (3, 0)], [(0, 1, 2, 3)])
    if obj is None:
        obj = bpy.data.objects.new(BOX_NAME, mesh)
        obj[bio.TAG] = BOX_ROLE
        obj.display_type = "WIRE"
        obj.hide_render = True
        bio.find_root(scene).objects.link(obj)
    else:
        old, obj.data = obj.data, mesh
        bpy.data.meshes.remove(old)
        obj.matrix_world = Matrix.Identity(4)
    return obj


def box_pixels(scene, obj) -> tuple[float, float, float, float]:
    """Pixel box (x1, y1, x2, y2) of ``obj``'s vertices projected through the LaPose camera, clipped to the
    image; ``ValueError`` when it is behind the camera or outside the image."""
    cam_obj = bio.lapose_camera(scene)
    K, w, h = _intrinsics(cam_obj)
    T_cv_world = np.linalg.inv(bio.camera_T_world_cv(cam_obj))
    M = np.array(obj.matrix_world, np.float64)
    pts = np.array([list(v.co) + [1.0] for v in obj.data.vertices], np.float64) @ M.T @ T_cv_world.T
    if len(pts) == 0 or np.any(pts[:, 2] <= 1e-6):
        raise ValueError(f"'{obj.name}' is (partly) behind the camera: place it in front of the LaPose camera")
    u = K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2]
    v = K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]
    x1, x2 = float(np.clip(u.min(), 0, w)), float(np.clip(u.max(), 0, w))
    y1, y2 = float(np.clip(v.min(), 0, h)), float(np.clip(v.max(), 0, h))
    if x2 - x1 < 4 or y2 - y1 < 4:
        raise ValueError(f"'{obj.name}' covers less than 4x4 pixels of the image: move it over the object")
    return x1, y1, x2, y2


def default_out(poses_path: str, frame: int, category: str) -> str:
    """A fresh ``added_objects/frame<F>_<category>_<n>`` folder name beside the poses file."""
    base = Path(poses_path).parent / "added_objects"
    n = 1
    while (base / f"frame{frame:06d}_{category}_{n}").exists():
        n += 1
    return str(base / f"frame{frame:06d}_{category}_{n}")


def run_add_object(command: str, poses_path: str, frame: int, box, category: str, out: str,
                   timeout_s: float = 3600.0) -> str:
    """Run ``lapose add-object`` and return OUT/poses.jsonl; ``RuntimeError`` with the command's error text."""
    exe = command.strip() or "lapose"
    args = [exe, "add-object", poses_path, "--frame", str(int(frame)),
            "--box", ",".join(f"{v:.1f}" for v in box), "--category", category, "--out", out]
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s)
    except FileNotFoundError:
        raise RuntimeError(f"the lapose command {exe!r} was not found: set its path in the add-on preferences "
                           "(Edit > Preferences > Add-ons > LaPose Studio)") from None
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"lapose add-object did not finish within {timeout_s:.0f} s") from None
    if done.returncode not in (0, 1):  # 1: some frames failed, the rest is written
        lines = [ln for ln in (done.stderr or done.stdout).strip().splitlines() if ln.strip()]
        raise RuntimeError(lines[-1] if lines else f"lapose add-object exited with {done.returncode}")
    poses = os.path.join(out, "poses.jsonl")
    if not os.path.isfile(poses):
        raise RuntimeError(f"lapose add-object wrote no {poses}")
    return poses
