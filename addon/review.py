"""Correction logic: review list, next-most-uncertain, nudges, symmetric lock, metric scale, copy pose.

The pose of a proxy lives in its F-curves (what Blender's gizmos and the Dope Sheet edit); the
exact original prediction and the per-frame metric scale ``d`` live in the proxy's
``lapose_frames`` custom property; review flags live in ``scene.lapose.items``.  All of it is
Blender data, so global undo restores every change.
"""
from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Matrix

from . import blender_io as bio
from ._lapose.categories import is_symmetric
from ._lapose.geometry import axis_angle_to_matrix

#: Nudge steps: (fine, coarse).  Translation in metres, rotation in degrees.
TRANSLATION_STEPS = (0.001, 0.01)
ROTATION_STEPS = (1.0, 15.0)
AXES = {"X": 0, "Y": 1, "Z": 2}


# --------------------------------------------------------------------------------------
# Review items
# --------------------------------------------------------------------------------------
def uncertainty_of(inst_json: dict) -> float:
    """Mean per-stream σ² of an instance record, −1 when it has none."""
    unc = inst_json.get("uncertainty")
    if not unc:
        return -1.0
    return float(np.mean([float(v) for v in unc.values()]))


def rebuild_items(scene: bpy.types.Scene, keep_flags: bool = False) -> None:
    """Fill ``scene.lapose.items`` from the proxies' records (one item per instance and frame);
    ``keep_flags`` keeps the verified/corrected marks of the items already there (a track was added)."""
    settings = scene.lapose
    kept = {(i.track_id, i.frame): (i.verified, i.corrected) for i in settings.items} if keep_flags else {}
    settings.items.clear()
    rows = []
    for track_id, obj in bio.proxies(scene).items():
        for frame, data in bio.frames_data(obj).items():
            rows.append((frame, track_id, obj["lapose_category"], data["orig"]))
    for frame, track_id, category, orig in sorted(rows):
        item = settings.items.add()
        item.frame, item.track_id, item.category = frame, track_id, category
        item.uncertainty = uncertainty_of(orig)
        item.verified, item.corrected = kept.get((track_id, frame), (bool(orig.get("verified", False)),
                                                                    bool(orig.get("corrected", False))))
    follow, settings.follow_selection = settings.follow_selection, False   # no jump while rebuilding
    settings.active_index = 0 if len(settings.items) else -1
    settings.follow_selection = follow


def find_item(scene, track_id: int, frame: int):
    for i, item in enumerate(scene.lapose.items):
        if item.track_id == track_id and item.frame == frame:
            return i, item
    return -1, None


def review_order(scene) -> list[int]:
    """Indices of review items, most uncertain first (ties: earlier frame, lower track id)."""
    items = scene.lapose.items
    return sorted(range(len(items)), key=lambda i: (-items[i].uncertainty, items[i].frame, items[i].track_id))


def next_most_uncertain(scene, include_reviewed: bool = False) -> int:
    """Index of the next item to review after the active one in :func:`review_order`, or −1.

    Verified or corrected items are skipped unless ``include_reviewed``.  Wraps around.
    """
    items = scene.lapose.items
    order = review_order(scene)
    if not order:
        return -1
    active = scene.lapose.active_index
    start = order.index(active) + 1 if (active in order and scene.lapose.review_started) else 0
    for k in range(len(order)):
        idx = order[(start + k) % len(order)]
        if include_reviewed or not (items[idx].verified or items[idx].corrected):
            return idx
    return -1


def focus_item(context, index: int) -> None:
    """Jump the timeline to the item's frame and make its proxy the only selected, active object."""
    scene = context.scene
    item = scene.lapose.items[index]
    if scene.lapose.active_index != index:   # the index's update callback calls back here
        scene.lapose.active_index = index
    scene.lapose.review_started = True
    scene.frame_set(item.frame)
    obj = bio.proxies(scene).get(item.track_id)
    view_layer = context.view_layer
    for o in view_layer.objects:
        if o.select_get(view_layer=view_layer):
            o.select_set(False, view_layer=view_layer)
    if obj is not None and obj.name in view_layer.objects:
        obj.select_set(True, view_layer=view_layer)
        view_layer.objects.active = obj


def active_track(context) -> tuple[bpy.types.Object | None, int | None]:
    """(proxy, track id) of the active object, if it is a LaPose proxy."""
    obj = context.view_layer.objects.active if context.view_layer else None
    if obj is not None and obj.get(bio.TAG) == "proxy":
        return obj, int(obj[bio.TRACK_KEY])
    return None, None


def mark(scene, track_id: int, frame: int, verified: bool | None = None, corrected: bool | None = None) -> None:
    _, item = find_item(scene, track_id, frame)
    if item is None:
        raise ValueError(f"track {track_id} has no instance in frame {frame}")
    if verified is not None:
        item.verified = verified
    if corrected is not None:
        item.corrected = corrected


# --------------------------------------------------------------------------------------
# Pose edits (in the camera's OpenCV frame)
# --------------------------------------------------------------------------------------
def _require_instance(obj, frame: int) -> dict:
    data = bio.frames_data(obj)
    if frame not in data:
        raise ValueError(f"track {obj[bio.TRACK_KEY]} has no instance in frame {frame}")
    return data


def set_pose(scene, obj, frame: int, R, t, size) -> None:
    """Key the proxy at ``frame`` to (R, t, size) given in that frame's camera's OpenCV frame.

    A fused object's static proxy is moved instead (its one world pose: every frame changes).
    """
    cam = bio.lapose_camera(scene)
    T = bio.camera_T_world_cv(cam, frame)
    loc, quat, scale = bio.pose_to_world(T, R, t, size, np.asarray(obj.data[bio.EXTENT_KEY]))
    if bio.is_world_proxy(obj):
        obj.location, obj.rotation_quaternion, obj.scale = loc, quat, scale
        return
    prev = bio.keyed_pose(obj, frame)[1]
    if np.dot(prev, list(quat)) < 0:
        quat.negate()
    bio.key_pose(obj, frame, loc, quat, scale)
    if scene.frame_current == frame:
        obj.location, obj.rotation_quaternion, obj.scale = loc, quat, scale


def get_pose(scene, obj, frame: int):
    return bio.current_pose(obj, bio.lapose_camera(scene), frame)


def nudge(scene, obj, frame: int, mode: str, axis: str, direction: float, coarse: bool = False) -> bool:
    """Move (camera axes: x right, y down, z away) or rotate (object axes) the proxy by one step.

    Returns False, changing nothing, for a rotation about the symmetry axis (y) of a symmetric
    category — that rotation does not change the object's pose.
    """
    _require_instance(obj, frame)
    R, t, size = get_pose(scene, obj, frame)
    k = AXES[axis]
    if mode == "TRANSLATE":
        step = TRANSLATION_STEPS[int(coarse)] * float(np.sign(direction))
        t = t.copy()
        t[k] += step
    elif mode == "ROTATE":
        if k == 1 and symmetric_track(obj, frame):
            return False
        angle = math.radians(ROTATION_STEPS[int(coarse)]) * float(np.sign(direction))
        R = R @ axis_angle_to_matrix(np.eye(3)[k] * angle)
    else:
        raise ValueError(f"nudge mode must be TRANSLATE or ROTATE, got {mode!r}")
    set_pose(scene, obj, frame, R, t, size)
    for f in edited_frames(scene, obj, frame):
        mark(scene, int(obj[bio.TRACK_KEY]), f, corrected=True)
    return True


def symmetric_track(obj, frame: int, data: dict | None = None) -> bool:
    """True when the proxy's pose at ``frame`` is defined only up to a rotation about its y axis.

    bottle, bowl, can always; a mug when that frame's record says ``handle_visible: false``.
    """
    category = obj["lapose_category"]
    if category != "mug":
        return is_symmetric(category)
    data = bio.frames_data(obj) if data is None else data
    handle = data.get(frame, {}).get("orig", {}).get("handle_visible", True)
    return is_symmetric(category, handle_visible=bool(handle))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (3×3)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return axis_angle_to_matrix(perp / np.linalg.norm(perp) * math.pi)
    return axis_angle_to_matrix(axis / s * math.atan2(s, c))


def lock_symmetry_twist(R_edit: np.ndarray, R_orig: np.ndarray) -> np.ndarray:
    """Rotation with the edited symmetry (y) axis and no twist about it relative to the original.

    For a y-symmetric object only the y axis is observable; the twist is taken from the original
    pose (the smallest rotation carrying the original y axis onto the edited one), so edits never
    invent a rotation about the symmetry axis.
    """
    return rotation_between(R_orig[:, 1], R_edit[:, 1]) @ R_orig


def set_track_size(scene, obj, size_m: float, dimension: str = "Y") -> float:
    """Rescale a track so its ``dimension`` extent ('X', 'Y', 'Z' or 'DIAGONAL') is ``size_m`` metres.

    One metric scale for the whole track: ``d_new = size_m / median_f(s_norm_f[dim])``; on every
    frame t and size are multiplied by ``d_new/d_f`` (t = d·t_norm, size = d·s_norm with t_norm and
    s_norm kept).  Returns ``d_new``.
    """
    if not size_m > 0:
        raise ValueError(f"known size must be positive metres, got {size_m}")
    data = bio.frames_data(obj)
    if not data:
        raise ValueError("this proxy has no frames")
    s_norms = []
    for frame, fd in data.items():
        _, _, size = get_pose(scene, obj, frame)
        s_norms.append(size / fd["d"])
    s_norms = np.asarray(s_norms)
    norm = np.linalg.norm(s_norms, axis=1) if dimension == "DIAGONAL" else s_norms[:, AXES[dimension]]
    d_new = float(size_m / np.median(norm))
    if bio.is_world_proxy(obj):
        # One world pose: the box grows about its centre; its place in the solved scene stays.
        ratio = d_new / float(np.median([fd["d"] for fd in data.values()]))
        obj.scale = [v * ratio for v in obj.scale]
        for frame in data:
            bio.set_frame_d(obj, frame, d_new)
            mark(scene, int(obj[bio.TRACK_KEY]), frame, corrected=True)
        return d_new
    for frame, fd in data.items():
        R, t, size = get_pose(scene, obj, frame)
        ratio = d_new / fd["d"]
        set_pose(scene, obj, frame, R, t * ratio, size * ratio)
        bio.set_frame_d(obj, frame, d_new)
        mark(scene, int(obj[bio.TRACK_KEY]), frame, corrected=True)
    return d_new


def copy_pose(scene, obj, frame: int, before: int, after: int) -> list[int]:
    """Copy the proxy's pose (R, t, size, d) at ``frame`` to its frames in [frame−before, frame+after].

    Only frames where the track has an instance are changed; returns them.
    """
    data = _require_instance(obj, frame)
    if bio.is_world_proxy(obj):
        raise ValueError(f"track {obj[bio.TRACK_KEY]} is fused over the sequence: it already has one pose in "
                         "every frame (move its proxy)")
    R, t, size = get_pose(scene, obj, frame)
    d = data[frame]["d"]
    changed = []
    for f in sorted(data):
        if f != frame and frame - before <= f <= frame + after:
            set_pose(scene, obj, f, R, t, size)
            bio.set_frame_d(obj, f, d)
            mark(scene, int(obj[bio.TRACK_KEY]), f, corrected=True)
            changed.append(f)
    return changed


def edited_frames(scene, obj, frame: int) -> list[int]:
    """Frames an edit of the proxy at ``frame`` changes: that frame, or for a fused object's static
    proxy every frame of the track with a solved camera (one world pose holds in all of them)."""
    if not bio.is_world_proxy(obj):
        return [frame]
    world = bio.imported_world(scene)
    registered = set() if world is None else {f.frame for f in world.frames if f.T_world_cam is not None}
    return sorted({frame} | (set(bio.frames_data(obj)) & registered))


def key_current(scene, obj, frame: int) -> None:
    """Key the proxy's current transform (e.g. after a gizmo edit) at ``frame`` and mark it corrected.

    A fused object's static proxy is not keyed (its transform is its pose in every frame); the
    correction is marked in every frame it holds in (:func:`edited_frames`).
    """
    _require_instance(obj, frame)
    if not bio.is_world_proxy(obj):
        bio.key_pose(obj, frame, obj.location, obj.rotation_quaternion, obj.scale)
    for f in edited_frames(scene, obj, frame):
        mark(scene, int(obj[bio.TRACK_KEY]), f, corrected=True)


def matrix_from_pose(R, t) -> Matrix:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return Matrix(T.tolist())
