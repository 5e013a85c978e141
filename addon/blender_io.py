"""Scene building for LaPose poses, with ``bpy.data`` only (works in any UI mode, headless too).

World frame (documented in docs/blender_addon.md): the LaPose camera sits at the world origin
looking along world +Y with world +Z up, i.e. its OpenCV camera-to-world rotation is
``look_at_cv((0,0,0), (0,1,0), up=(0,0,1))``.  An object pose (R, t) in the OpenCV camera frame
becomes ``matrix_world = T_world_cv · [R | t] · diag(scale)``.  Export always converts back with
the camera's matrix_world *at that frame*, so moving the camera moves nothing in the exported
poses' frame of reference except what the camera sees.

With a ``world.json`` beside the poses file (sequence fusion; ``poses.jsonl`` pairs with
``world.json``, any other ``NAME.jsonl`` with ``NAME.world.json``) the Blender world *is* that
world (z up, metres): the camera is animated along the solved path (registered frames keyed,
the others hold the previous pose) and every fused object is **one static proxy** at its
``T_world_obj``.  Editing that proxy once changes its pose in every registered frame; export
derives each frame's pose from it and writes the corrected world next to the poses.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import replace
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Quaternion

from ._lapose import categories as lp_categories
from ._lapose.blender.camera import apply_intrinsics as lp_apply_intrinsics
from ._lapose.blender.mesh import mesh_from_triangles
from ._lapose.formats import poses as poses_format
from ._lapose.formats import world as world_format
from ._lapose.geometry import (Intrinsics, blender_camera_matrix_world,
                               cv_camera_from_blender_matrix_world, look_at_cv)
from . import proxy_meshes

ROOT_COLLECTION = "LaPose"
CAMERA_NAME = "LaPose Camera"
TAG = "lapose_role"          # custom property marking the objects this add-on owns
TRACK_KEY = "lapose_track"
FRAMES_KEY = "lapose_frames"  # per proxy: {frame: {"orig": instance JSON, "d": metres}}
EXTENT_KEY = "lapose_mesh_extent"
WORLD_KEY = "lapose_world"    # on the root: the imported world.json (JSON text); on a proxy: True when static

#: Category colours (linear RGB) for proxies and the panel.
CATEGORY_COLOURS = {
    "bottle": (0.10, 0.45, 0.90), "bowl": (0.95, 0.55, 0.05), "camera": (0.55, 0.15, 0.75),
    "can": (0.15, 0.75, 0.25), "laptop": (0.85, 0.10, 0.15), "mug": (0.95, 0.85, 0.10),
}

#: OpenCV camera → world transform of a freshly imported LaPose camera (z-up world, +Y forward).
DEFAULT_T_WORLD_CV = look_at_cv(np.zeros(3), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))


# --------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------
def apply_intrinsics(scene: bpy.types.Scene, cam: bpy.types.Camera, intr: Intrinsics) -> None:
    """Set camera data and render settings so Blender's projection equals K exactly."""
    lp_apply_intrinsics(scene.render, cam, intr, clip_end=1000.0)


def camera_T_world_cv(cam_obj: bpy.types.Object, frame: int | None = None) -> np.ndarray:
    """OpenCV camera-to-world 4×4 of a Blender camera object: at ``frame`` when the camera is
    animated along a solved path (its keys), else from its current matrix_world."""
    if frame is not None and cam_obj.get(WORLD_KEY) and find_fcurve(cam_obj, "location", 0) is not None:
        loc, quat, _ = keyed_pose(cam_obj, frame)
        M = Matrix.Translation(loc) @ Quaternion(quat).normalized().to_matrix().to_4x4()
        return cv_camera_from_blender_matrix_world(np.array(M, dtype=np.float64))
    return cv_camera_from_blender_matrix_world(np.array(cam_obj.matrix_world, dtype=np.float64))


def is_world_proxy(obj: bpy.types.Object) -> bool:
    """True for the static proxy of an object fused over the sequence (world.json)."""
    return bool(obj.get(WORLD_KEY, False))


def ensure_camera(scene: bpy.types.Scene, root: bpy.types.Collection) -> bpy.types.Object:
    cam_obj = next((o for o in root.all_objects if o.get(TAG) == "camera"), None)
    if cam_obj is None:
        cam_obj = bpy.data.objects.new(CAMERA_NAME, bpy.data.cameras.new(CAMERA_NAME))
        cam_obj[TAG] = "camera"
        root.objects.link(cam_obj)
        cam_obj.matrix_world = Matrix(blender_camera_matrix_world(DEFAULT_T_WORLD_CV).tolist())
    scene.camera = cam_obj
    return cam_obj


# --------------------------------------------------------------------------------------
# Footage
# --------------------------------------------------------------------------------------
_NUMBER = re.compile(r"^(.*?)(\d+)(\.[^.]+)$")
MOVIE_EXTENSIONS = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".ogv"}


#: Blender's last usable scene frame (MAXFRAME in DNA_scene_types.h).
BLENDER_MAX_FRAME = 1048574


def footage_warnings(frames: list, poses_path: str, spec: dict | None) -> list[str]:
    """What the user should know about the footage of ``frames``: missing images, a frozen background."""
    warnings = []
    paths = [f.image_path(poses_path) for f in frames]
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        warnings.append(f"{len(missing)} of {len(paths)} frame images are missing (first: {missing[0]}); "
                        + ("no footage is shown" if spec is None else "those frames show no or stale footage"))
    if spec is not None and spec["kind"] == "FILE" and len(set(map(str, paths))) > 1:
        warnings.append("the frame images are not numbered in step with the frame index (or not in one folder), "
                        "so Blender cannot play them as a sequence: the background shows only "
                        f"{os.path.basename(spec['path'])}")
    return warnings


def footage_spec(frames: list, poses_path: str) -> dict | None:
    """How to show the footage of ``frames``: a movie, a numbered image sequence, or a single image.

    Returns ``{"kind", "path", "first_number", "first_frame", "count"}`` or None when the images are
    missing.  A movie is used when every record names the same movie file; a sequence when the
    files share folder/prefix/suffix and their numbers advance exactly with the frame index.
    """
    paths = [str(f.image_path(poses_path)) for f in frames]
    if not paths or not os.path.exists(paths[0]):
        return None
    first = frames[0].frame
    if Path(paths[0]).suffix.lower() in MOVIE_EXTENSIONS and len(set(paths)) == 1:
        start = frames[0].video_frame if frames[0].video_frame is not None else first
        return {"kind": "MOVIE", "path": paths[0], "first_number": start, "first_frame": first,
                "count": frames[-1].frame - first + 1}
    match = _NUMBER.match(os.path.basename(paths[0]))
    if match:
        prefix, digits, suffix = match.groups()
        n0 = int(digits)
        ok = True
        for f, p in zip(frames, paths):
            m = _NUMBER.match(os.path.basename(p))
            if (not m or os.path.dirname(p) != os.path.dirname(paths[0]) or m.group(1) != prefix
                    or m.group(3) != suffix or int(m.group(2)) - n0 != f.frame - first):
                ok = False
                break
        if ok and len(frames) > 1:
            return {"kind": "SEQUENCE", "path": paths[0], "first_number": n0, "first_frame": first,
                    "count": frames[-1].frame - first + 1}
    return {"kind": "FILE", "path": paths[0], "first_number": 0, "first_frame": first, "count": 1}


def _configure_image_user(user, spec: dict) -> None:
    """Map scene frame F to file/movie frame ``F - first_frame + first_number``."""
    if spec["kind"] == "FILE":
        return
    # Blender: number = (F - frame_start + 1) + frame_offset, clamped to [1, duration] before the offset.
    # A sequence uses that number as the file number; a movie counts its frames from 1.
    user.frame_start = spec["first_frame"]
    user.frame_offset = spec["first_number"] - (1 if spec["kind"] == "SEQUENCE" else 0)
    user.frame_duration = spec["count"]
    user.use_auto_refresh = True


def load_footage(spec: dict) -> bpy.types.Image:
    image = next((im for im in bpy.data.images if im.get(TAG) == "footage"
                  and bpy.path.abspath(im.filepath) == spec["path"]), None)
    if image is None:
        image = bpy.data.images.load(spec["path"], check_existing=False)
        image[TAG] = "footage"
    image.source = {"MOVIE": "MOVIE", "SEQUENCE": "SEQUENCE", "FILE": "FILE"}[spec["kind"]]
    return image


def set_camera_background(cam: bpy.types.Camera, image: bpy.types.Image, spec: dict) -> None:
    cam.background_images.clear()
    bg = cam.background_images.new()
    bg.source = "IMAGE"
    bg.image = image
    bg.frame_method = "CROP"
    bg.alpha = 1.0
    bg.display_depth = "BACK"
    _configure_image_user(bg.image_user, spec)
    cam.show_background_images = True


def build_compositor(scene: bpy.types.Scene, image: bpy.types.Image | None, spec: dict | None) -> None:
    """Footage behind the render (Alpha Over), for the AR preview.  Blender 5 and 4.x node APIs."""
    if hasattr(scene, "compositing_node_group"):          # Blender ≥ 5.0
        tree = scene.compositing_node_group
        if tree is None or tree.get(TAG) != "compositor":
            tree = bpy.data.node_groups.new("LaPose Compositor", "CompositorNodeTree")
            tree[TAG] = "compositor"
            scene.compositing_node_group = tree
        tree.nodes.clear()
        if not tree.interface.items_tree:
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        out = tree.nodes.new("NodeGroupOutput")
        out_socket = out.inputs[0]
    else:                                                  # Blender 4.2 – 4.x
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        out = tree.nodes.new("CompositorNodeComposite")
        out_socket = out.inputs["Image"]
    layers = tree.nodes.new("CompositorNodeRLayers")
    layers.scene = scene
    layers.location = (-300, 0)
    out.location = (300, 0)
    if image is None:
        tree.links.new(layers.outputs["Image"], out_socket)
        return
    plate = tree.nodes.new("CompositorNodeImage")
    plate.name = plate.label = "LaPose Footage"
    plate.image = image
    plate.location = (-300, 300)
    _configure_image_user(plate, spec)
    over = tree.nodes.new("CompositorNodeAlphaOver")
    if "Background" in over.inputs:   # Blender ≥ 5.0: Background, Foreground, Factor, ...
        back, front = over.inputs["Background"], over.inputs["Foreground"]
    else:                              # Blender 4.x: Fac, Image (background), Image (foreground)
        back, front = over.inputs[1], over.inputs[2]
    tree.links.new(plate.outputs["Image"], back)
    tree.links.new(layers.outputs["Image"], front)
    tree.links.new(over.outputs["Image"], out_socket)


# --------------------------------------------------------------------------------------
# Proxies
# --------------------------------------------------------------------------------------
def category_material(category: str) -> bpy.types.Material:
    name = f"LaPose {category}"
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
        mat[TAG] = "material"
        colour = (*CATEGORY_COLOURS[category], 1.0)
        mat.diffuse_color = colour
        bsdf = mat.node_tree.nodes.get("Principled BSDF") if mat.node_tree else None
        if bsdf is None:   # Blender < 5: node trees are opt-in
            mat.use_nodes = True
            bsdf = mat.node_tree.nodes.get("Principled BSDF")
        bsdf.inputs["Base Color"].default_value = colour
        bsdf.inputs["Roughness"].default_value = 0.6
    return mat


def proxy_mesh(category: str, shape: str) -> tuple[bpy.types.Mesh, np.ndarray]:
    """Shared mesh data of a category proxy and its extents (x, y, z) in mesh units."""
    name = f"LaPose {shape} {category}"
    mesh = bpy.data.meshes.get(name)
    if mesh is None:
        vertices, faces = proxy_meshes.category_mesh(category) if shape == "MESH" else proxy_meshes.unit_box()
        mesh = mesh_from_triangles(bpy, name, vertices, faces, validate=True)
        mesh.materials.append(category_material(category))
        # Symmetric extents 2·max|v| about the frame origin: the generator's normalised size
        # (equal to the tight extents for shapes centred on their tight box).
        mesh[EXTENT_KEY] = (2.0 * np.abs(np.asarray(vertices, dtype=np.float64)).max(axis=0)).tolist()
    return mesh, np.asarray(mesh[EXTENT_KEY], dtype=np.float64)


def category_collection(root: bpy.types.Collection, category: str) -> bpy.types.Collection:
    name = f"LaPose {category}"
    coll = root.children.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
        coll[TAG] = "category"
        root.children.link(coll)
    return coll


def pose_to_world(T_world_cv: np.ndarray, R: np.ndarray, t: np.ndarray, size: np.ndarray,
                  extent: np.ndarray) -> tuple[np.ndarray, Quaternion, np.ndarray]:
    """(location, rotation quaternion, scale) of a proxy for an OpenCV-frame pose."""
    Rw = T_world_cv[:3, :3] @ np.asarray(R, dtype=np.float64)
    loc = T_world_cv[:3, :3] @ np.asarray(t, dtype=np.float64) + T_world_cv[:3, 3]
    quat = Matrix(Rw.tolist()).to_quaternion()
    return loc, quat, np.asarray(size, dtype=np.float64) / extent


def world_to_pose(T_world_cv: np.ndarray, loc, quat, scale, extent) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_to_world`: (R, t, size) in the OpenCV camera frame."""
    Rw = np.array(Quaternion(quat).normalized().to_matrix(), dtype=np.float64)
    Rc = T_world_cv[:3, :3].T
    R = Rc @ Rw
    t = Rc @ (np.asarray(loc, dtype=np.float64) - T_world_cv[:3, 3])
    return R, t, np.asarray(scale, dtype=np.float64) * np.asarray(extent, dtype=np.float64)


def _fcurves(obj: bpy.types.Object, path: str, count: int) -> list:
    """The F-curves of ``obj.<path>[0..count)`` (created if missing), across Blender 4.2 and 5.x."""
    if obj.animation_data is None:
        obj.animation_data_create()
    if obj.animation_data.action is None:
        obj.animation_data.action = bpy.data.actions.new(f"{obj.name} Action")
    action = obj.animation_data.action
    curves = []
    for i in range(count):
        fc = None
        if hasattr(action, "fcurve_ensure_for_datablock"):            # Blender ≥ 4.4 (layered actions)
            fc = action.fcurve_ensure_for_datablock(obj, path, index=i)
        else:
            fc = action.fcurves.find(path, index=i) or action.fcurves.new(path, index=i)
        curves.append(fc)
    return curves


def action_fcurves(obj: bpy.types.Object) -> list:
    """Every F-curve of the object's action (legacy or layered)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if hasattr(action, "layers") and len(action.layers):
        out = []
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    out.extend(bag.fcurves)
        return out
    return list(action.fcurves)


def find_fcurve(obj: bpy.types.Object, path: str, index: int):
    for fc in action_fcurves(obj):
        if fc.data_path == path and fc.array_index == index:
            return fc
    return None


def set_keys(obj: bpy.types.Object, path: str, frames: np.ndarray, values: np.ndarray,
             interpolation: str = "LINEAR") -> None:
    """Replace the keys at ``frames`` on ``obj.<path>`` with ``values`` (F, n); other keys stay."""
    values = np.asarray(values, dtype=np.float64).reshape(len(frames), -1)
    for i, fc in enumerate(_fcurves(obj, path, values.shape[1])):
        existing = {int(round(k.co[0])): k for k in fc.keyframe_points}
        new = []
        for f, v in zip(frames, values[:, i]):
            key = existing.get(int(f))
            if key is None:
                new.append((float(f), float(v)))
            else:
                key.co[1] = float(v)
                key.handle_left[1] = key.handle_right[1] = float(v)
                key.interpolation = interpolation
        if new:
            start = len(fc.keyframe_points)
            fc.keyframe_points.add(len(new))
            for k, (f, v) in zip(list(fc.keyframe_points)[start:], new):
                k.co = (f, v)
                k.handle_left = (f - 0.3, v)
                k.handle_right = (f + 0.3, v)
                k.interpolation = interpolation
        fc.update()


def clear_keys(obj: bpy.types.Object) -> None:
    if obj.animation_data is not None and obj.animation_data.action is not None:
        action = obj.animation_data.action
        obj.animation_data.action = None
        if action.users == 0:
            bpy.data.actions.remove(action)


def keyed_pose(obj: bpy.types.Object, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(location (3,), quaternion (4,), scale (3,)) of the proxy at ``frame`` from its F-curves.

    Falls back to the object's current transform for channels without a curve.
    """
    def read(path, n, current):
        out = np.array(current, dtype=np.float64)
        for i in range(n):
            fc = find_fcurve(obj, path, i)
            if fc is not None:
                out[i] = fc.evaluate(frame)
        return out
    return (read("location", 3, obj.location), read("rotation_quaternion", 4, obj.rotation_quaternion),
            read("scale", 3, obj.scale))


def key_pose(obj: bpy.types.Object, frame: int, loc, quat, scale) -> None:
    """Insert/replace the pose keys of one frame (constant interpolation between frames)."""
    set_keys(obj, "location", [frame], [list(loc)], "CONSTANT")
    set_keys(obj, "rotation_quaternion", [frame], [list(quat)], "CONSTANT")
    set_keys(obj, "scale", [frame], [list(scale)], "CONSTANT")


def frames_data(obj: bpy.types.Object) -> dict:
    """{frame: {"orig": dict, "d": float}} of a proxy (decoded from its custom property)."""
    raw = obj.get(FRAMES_KEY)
    if raw is None:
        return {}
    return {int(k): {"orig": json.loads(v["orig"]), "d": float(v["d"])} for k, v in raw.items()}


def store_frames_data(obj: bpy.types.Object, data: dict) -> None:
    obj[FRAMES_KEY] = {str(k): {"orig": json.dumps(v["orig"]), "d": float(v["d"])} for k, v in data.items()}


def set_frame_d(obj: bpy.types.Object, frame: int, d: float) -> None:
    obj[FRAMES_KEY][str(int(frame))]["d"] = float(d)


def current_pose(obj: bpy.types.Object, cam_obj: bpy.types.Object, frame: int):
    """(R, t, size) of a proxy at ``frame`` in that frame's camera's OpenCV frame (metres).

    A fused object's static proxy has no keys (its transform holds in every frame) unless
    auto-keying added some; either way its pose at ``frame`` is what the viewport shows there.
    """
    loc, quat, scale = keyed_pose(obj, frame)
    return world_to_pose(camera_T_world_cv(cam_obj, frame), loc, quat, scale, obj.data[EXTENT_KEY])


def find_root(scene: bpy.types.Scene) -> bpy.types.Collection | None:
    return next((c for c in scene.collection.children if c.get(TAG) == "root"), None)


def proxies(scene: bpy.types.Scene) -> dict[int, bpy.types.Object]:
    """{track_id: proxy object} of the scene's LaPose setup."""
    root = find_root(scene)
    if root is None:
        return {}
    return {int(o[TRACK_KEY]): o for o in root.all_objects if o.get(TAG) == "proxy"}


def lapose_camera(scene: bpy.types.Scene) -> bpy.types.Object | None:
    root = find_root(scene)
    return None if root is None else next((o for o in root.all_objects if o.get(TAG) == "camera"), None)


# --------------------------------------------------------------------------------------
# World (sequence fusion)
# --------------------------------------------------------------------------------------
def world_path_for(poses_path: str) -> str:
    """The world.json that belongs to a poses file: ``NAME.world.json``, or ``world.json`` for ``poses.jsonl``."""
    folder, name = os.path.split(poses_path)
    stem = name[:-6] if name.endswith(".jsonl") else os.path.splitext(name)[0]
    own = os.path.join(folder, f"{stem}.world.json")
    if os.path.exists(own) or stem != "poses":
        return own
    return os.path.join(folder, world_format.WORLD_FILE)


def read_world_for(poses_path: str):
    """The metric World of a poses file, or None (no world.json, or one without a metric scale)."""
    path = world_path_for(poses_path)
    if not os.path.exists(path):
        return None
    world = world_format.read_world(path)
    return world if world.scale_source != "none" else None


def camera_path(world, frames: list) -> dict[int, np.ndarray]:
    """OpenCV camera-to-world per imported frame along the solved path: a frame without a camera
    holds the previous one (the first registered before it), as the camera's constant keys do."""
    registered = {f.frame: f.T_world_cam for f in world.frames if f.T_world_cam is not None}
    order = sorted(registered)
    out = {}
    for f in frames:
        before = [k for k in order if k <= f.frame]
        out[f.frame] = registered[before[-1] if before else order[0]]
    return out


def animate_camera(cam_obj: bpy.types.Object, world) -> list[int]:
    """Key the camera along the solved path (registered frames, constant interpolation); returns them."""
    clear_keys(cam_obj)
    cam_obj.rotation_mode = "QUATERNION"
    frames, locs, quats, prev = [], [], [], None
    for rec in world.frames:
        if rec.T_world_cam is None:
            continue
        M = Matrix(blender_camera_matrix_world(rec.T_world_cam).tolist())
        loc, quat, _ = M.decompose()
        if prev is not None and prev.dot(quat) < 0:
            quat.negate()
        prev = quat
        frames.append(rec.frame)
        locs.append(list(loc))
        quats.append(list(quat))
    set_keys(cam_obj, "location", np.array(frames), locs, "CONSTANT")
    set_keys(cam_obj, "rotation_quaternion", np.array(frames), quats, "CONSTANT")
    cam_obj[WORLD_KEY] = True
    return frames


def imported_world(scene: bpy.types.Scene):
    """The World imported with the poses (None without one)."""
    root = find_root(scene)
    raw = "" if root is None else root.get(WORLD_KEY, "")
    return world_format.World.from_json(json.loads(raw)) if raw else None


# --------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------
def import_poses(scene: bpy.types.Scene, filepath: str, proxy_shape: str = "BOX",
                 with_footage: bool = True) -> dict:
    """Build or update the LaPose setup of ``scene`` from a poses.jsonl file.

    Returns a summary ``{"frames", "tracks", "created", "updated", "removed", "world_objects", "warnings"}``
    (``warnings``: problems that did not stop the import, e.g. missing footage).
    Re-importing updates the same camera and proxies in place (keys are replaced, tracks that
    disappeared are removed); nothing is duplicated.  With the file's world.json (see
    :func:`world_path_for`) the camera follows the solved path and each fused object is one
    static proxy; without it everything is keyed per frame from a fixed camera.
    """
    filepath = os.path.abspath(bpy.path.abspath(filepath))
    frames = poses_format.read_poses(filepath)
    # Everything that can refuse the file is read and checked before the scene is touched.
    intr = _one_camera(frames, filepath)
    tracks = _tracks_of(frames, filepath)
    world = read_world_for(filepath)
    root = _ensure_root(scene, filepath)
    cam_obj = ensure_camera(scene, root)
    apply_intrinsics(scene, cam_obj.data, intr)
    cam_obj["lapose_K"] = json.dumps({"K": frames[0].K.tolist(), "width": intr.width, "height": intr.height})
    cameras, static = _place_camera(root, cam_obj, frames, world)
    scene.frame_start, scene.frame_end = frames[0].frame, frames[-1].frame
    warnings = _set_footage(scene, root, cam_obj, frames, filepath, with_footage)
    created, updated, removed = _sync_proxies(scene, root, tracks, proxy_shape, cameras, static,
                                              (frames[0].frame, frames[-1].frame))
    # Frame records without instances still matter for export (frame list, image paths).
    root["lapose_records"] = json.dumps([{k: v for k, v in f.to_json().items() if k != "instances"}
                                         for f in frames])
    scene.frame_set(frames[0].frame)
    return {"frames": len(frames), "tracks": len(tracks), "created": created, "updated": updated,
            "removed": removed, "world_objects": len(static), "warnings": warnings}


def _one_camera(frames: list, filepath: str) -> Intrinsics:
    """The one camera of a poses file's ``frames``; ``ValueError`` (naming ``filepath``) when there is no
    frame, a frame index is outside Blender's range, or the image size or K changes between frames."""
    if not frames:
        raise ValueError(f"{filepath} holds no frames")
    beyond = [f.frame for f in frames if not 0 <= f.frame <= BLENDER_MAX_FRAME]
    if beyond:
        raise ValueError(f"{filepath}: frame index {beyond[0]} is outside Blender's frame range 0..{BLENDER_MAX_FRAME}; "
                         f"expected 'frame' to be the 0-based index of the frame in the sequence")
    sizes = {(f.width, f.height) for f in frames}
    if len(sizes) != 1:
        raise ValueError(f"{filepath}: frames have different image sizes {sorted(sizes)}")
    K0 = frames[0].K
    if any(np.abs(f.K - K0).max() > 1e-9 for f in frames):
        raise ValueError(f"{filepath}: K changes between frames; the add-on supports one camera per file")
    return Intrinsics.from_K(K0, frames[0].width, frames[0].height)


def _ensure_root(scene: bpy.types.Scene, filepath: str) -> bpy.types.Collection:
    """The scene's LaPose root collection (created and linked when missing), recording ``filepath`` as its source."""
    root = find_root(scene)
    if root is None:
        root = bpy.data.collections.new(ROOT_COLLECTION)
        root[TAG] = "root"
        scene.collection.children.link(root)
    root["lapose_source"] = filepath
    return root


def _place_camera(root: bpy.types.Collection, cam_obj: bpy.types.Object, frames: list,
                  world) -> tuple[dict[int, np.ndarray], dict]:
    """Key the camera along ``world``'s solved path, or (``world`` None) put it back at the fixed
    default pose; stores the world (or "") on ``root``.

    Returns the OpenCV camera-to-world (4×4, metres) per frame and ``{track_id: WorldObject}``
    of the fused objects (empty without a world).
    """
    if world is not None:
        animate_camera(cam_obj, world)
        cameras = camera_path(world, frames)
        static = {o.track_id: o for o in world.objects}
        root[WORLD_KEY] = json.dumps(world.to_json())
        return cameras, static
    if cam_obj.get(WORLD_KEY):   # re-import without a world: back to the fixed camera
        clear_keys(cam_obj)
        cam_obj[WORLD_KEY] = False
        cam_obj.matrix_world = Matrix(blender_camera_matrix_world(DEFAULT_T_WORLD_CV).tolist())
    cameras = {f.frame: camera_T_world_cv(cam_obj) for f in frames}
    root[WORLD_KEY] = ""
    return cameras, {}


def _set_footage(scene: bpy.types.Scene, root: bpy.types.Collection, cam_obj: bpy.types.Object, frames: list,
                 filepath: str, with_footage: bool) -> list[str]:
    """Show the frames' footage (camera background and compositor; none without ``with_footage``)
    and record its spec on ``root``; returns the footage warnings (e.g. missing images)."""
    spec = footage_spec(frames, filepath) if with_footage else None
    warnings = footage_warnings(frames, filepath, spec) if with_footage else []
    image = load_footage(spec) if spec else None
    if image is not None:
        set_camera_background(cam_obj.data, image, spec)
    else:
        cam_obj.data.background_images.clear()
    build_compositor(scene, image, spec)
    root["lapose_footage"] = json.dumps(spec) if spec else ""
    return warnings


def _sync_proxies(scene: bpy.types.Scene, root: bpy.types.Collection, tracks: dict[int, list], proxy_shape: str,
                  cameras: dict[int, np.ndarray], static: dict, frame_range: tuple[int, int]) -> tuple[int, int, int]:
    """Make the scene's proxies those of ``tracks``: re-key existing ones, create the new ones, remove
    those of tracks no longer in the file and the emptied category collections.

    ``cameras``: OpenCV camera-to-world per frame; ``static``: the fused world objects by track id.
    Returns the numbers of proxies (created, updated, removed).
    """
    existing = proxies(scene)
    created = updated = 0
    for track_id, items in sorted(tracks.items()):
        obj = existing.pop(track_id, None)
        created, updated = created + (obj is None), updated + (obj is not None)
        _build_proxy(root, obj, track_id, items, proxy_shape, cameras.__getitem__, frame_range, static.get(track_id))
    removed = 0
    for obj in existing.values():
        bpy.data.objects.remove(obj)
        removed += 1
    for coll in list(root.children):   # categories that no longer have a track
        if coll.get(TAG) == "category" and not coll.objects:
            bpy.data.collections.remove(coll)
    return created, updated, removed


def _tracks_of(frames: list, filepath: str) -> dict[int, list]:
    """{track_id: [(frame, instance), ...]} of a poses file's frames; one category per track."""
    tracks: dict[int, list] = {}
    for f in frames:
        for inst in f.instances:
            tracks.setdefault(inst.track_id, []).append((f.frame, inst))
    for track_id, items in tracks.items():
        if any(inst.category != items[0][1].category for _, inst in items):
            raise ValueError(f"{filepath}: track {track_id} changes category between frames")
    return tracks


def _build_proxy(root: bpy.types.Collection, obj: bpy.types.Object | None, track_id: int, items: list,
                 proxy_shape: str, camera_at, frame_range: tuple[int, int], fused=None) -> bpy.types.Object:
    """Create (``obj`` None) or re-key the proxy of one track from its ``(frame, instance)`` items.

    ``frame_range``: (first, last) frame of the imported sequence (the track is hidden on the others).

    ``camera_at(frame)``: the OpenCV camera-to-world of that frame.  With ``fused`` (the track's
    world.json object) the proxy is static at its world pose instead of keyed per frame.
    """
    category = items[0][1].category
    mesh, extent = proxy_mesh(category, proxy_shape)
    if obj is not None and obj.data is not mesh:
        obj.data = mesh
    if obj is None:
        obj = bpy.data.objects.new(f"{category} {track_id}", mesh)
        obj[TAG] = "proxy"
        obj[TRACK_KEY] = track_id
    else:
        clear_keys(obj)
    obj["lapose_category"] = category
    coll = category_collection(root, category)
    for c in list(obj.users_collection):
        if c is not coll:
            c.objects.unlink(obj)
    if obj.name not in coll.objects:
        coll.objects.link(obj)
    obj.rotation_mode = "QUATERNION"
    obj.show_wire = True
    obj[WORLD_KEY] = fused is not None
    store_frames_data(obj, {f: {"orig": inst.to_json(), "d": inst.d} for f, inst in items})
    if fused is not None:   # one pose in the world, every frame
        obj.location = fused.T_world_obj[:3, 3].tolist()
        obj.rotation_quaternion = Matrix(fused.T_world_obj[:3, :3].tolist()).to_quaternion()
        obj.scale = (fused.size / extent).tolist()
        obj.hide_render = obj.hide_viewport = False
        return obj
    frame_ids = np.array([f for f, _ in items])
    locs, quats, scales = [], [], []
    prev = None
    for f, inst in items:
        loc, quat, scale = pose_to_world(camera_at(f), inst.R, inst.t, inst.size, extent)
        if prev is not None and prev.dot(quat) < 0:   # keep quaternions on one hemisphere
            quat.negate()
        prev = quat
        locs.append(loc)
        quats.append(list(quat))
        scales.append(scale)
    set_keys(obj, "location", frame_ids, locs, "CONSTANT")
    set_keys(obj, "rotation_quaternion", frame_ids, quats, "CONSTANT")
    set_keys(obj, "scale", frame_ids, scales, "CONSTANT")
    # Visible only on frames where the track has an instance: constant keys where that changes
    # (one key per gap, not per frame, so a sparse file with large frame numbers stays cheap).
    key_frames, hidden = visibility_keys(frame_ids, *frame_range)
    set_keys(obj, "hide_render", key_frames, hidden[:, None], "CONSTANT")
    set_keys(obj, "hide_viewport", key_frames, hidden[:, None], "CONSTANT")
    return obj


def visibility_keys(present: np.ndarray, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
    """(frames, hidden 0/1) of constant keys that show a track exactly on its ``present`` frames in first..last."""
    present = np.unique(np.asarray(present, dtype=np.int64))
    starts = present[np.r_[True, np.diff(present) > 1]]          # first frame of each run
    ends = present[np.r_[np.diff(present) > 1, True]] + 1        # frame after each run
    keys = {int(f): 0.0 for f in starts}
    keys.update({int(f): 1.0 for f in ends if f <= last and int(f) not in keys})
    if first not in keys:
        keys[int(first)] = 1.0
    frames_sorted = np.array(sorted(keys), dtype=np.int64)
    return frames_sorted, np.array([keys[int(f)] for f in frames_sorted], dtype=np.float64)


def add_tracks(scene: bpy.types.Scene, filepath: str, proxy_shape: str = "BOX") -> list[int]:
    """Add every track of another poses file (e.g. ``lapose add-object`` output for the same footage) to the
    imported scene as new proxies with new track ids (after the highest one); nothing else changes.

    Returns the new track ids.  ``ValueError`` when the file's frames, size or K do not match the import.
    """
    filepath = os.path.abspath(bpy.path.abspath(filepath))
    root, cam_obj = find_root(scene), lapose_camera(scene)
    if root is None or cam_obj is None:
        raise ValueError("this scene has no imported LaPose poses (File > Import > LaPose poses)")
    frames = poses_format.read_poses(filepath)
    records = {r["frame"]: r for r in frame_records(scene)}
    for f in frames:
        rec = records.get(f.frame)
        if rec is None:
            raise ValueError(f"{filepath}: frame {f.frame} is not a frame of the imported poses")
        if (f.width, f.height) != (rec["width"], rec["height"]) or np.abs(f.K - np.asarray(rec["K"])).max() > 1e-6:
            raise ValueError(f"{filepath}: frame {f.frame} has another image size or K than the imported poses")
    tracks = _tracks_of(frames, filepath)
    next_id = max(proxies(scene), default=0) + 1
    frame_range = (min(records), max(records))
    added = []
    for old_id, items in sorted(tracks.items()):
        new_id = next_id + len(added)
        items = [(f, replace(inst, track_id=new_id)) for f, inst in items]
        _build_proxy(root, None, new_id, items, proxy_shape, lambda f: camera_T_world_cv(cam_obj, f), frame_range)
        added.append(new_id)
    return added


def frame_records(scene: bpy.types.Scene) -> list[dict]:
    """The imported frame records without instances (frame, image, K, width, height, ...)."""
    root = find_root(scene)
    if root is None or "lapose_records" not in root:
        raise ValueError("this scene has no imported LaPose poses (File > Import > LaPose poses)")
    return json.loads(root["lapose_records"])


def source_path(scene: bpy.types.Scene) -> str:
    root = find_root(scene)
    return "" if root is None else str(root.get("lapose_source", ""))


def footage(scene: bpy.types.Scene) -> dict | None:
    root = find_root(scene)
    raw = "" if root is None else root.get("lapose_footage", "")
    return json.loads(raw) if raw else None


def instance_categories() -> tuple[str, ...]:
    return lp_categories.CATEGORIES
