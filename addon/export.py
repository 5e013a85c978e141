"""Export: corrected poses back to poses.jsonl (same schema), and NOCS-layout training samples."""
from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path

import bpy
import numpy as np

from . import blender_io as bio, proxy_meshes
from . import review
from ._lapose.categories import category as category_info
from ._lapose.formats import nocs_dataset as layout, png, poses as poses_format
from ._lapose.formats import instance_masks
from ._lapose.formats import world as world_format
from ._lapose.formats.safe_pickle import load_pickle
from ._lapose.geometry import Intrinsics, box_iou, extend_values, mask_to_bbox

#: A keyed pose within these tolerances of the stored original counts as unchanged; F-curves hold
#: float32, so an untouched pose comes back with ~1e-7 noise, a human edit moves ≥ 1 mm / 1°.
UNCHANGED_ROTATION_TOL = 1e-5
UNCHANGED_TRANSLATION_TOL = 1e-5  # metres
#: Object masks of a training export: the run's own (``masks/`` beside the poses file; the proxy
#: silhouette where it has none) or always the proxy mesh's silhouette.
MASK_SOURCES = ("run", "proxy")
#: A run mask labels an instance only when its tight box overlaps the instance's detection box this much
#: (a mask file of another run, or of other track ids, is not used).
MIN_RUN_MASK_BOX_IOU = 0.5


def _same(a, b, tol) -> bool:
    return bool(np.abs(np.asarray(a) - np.asarray(b)).max() <= tol)


class SceneSnapshot:
    """Decoded per-proxy records and review flags of a scene, read once (exports touch every frame)."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.camera = bio.lapose_camera(scene)
        self.proxies = sorted(bio.proxies(scene).items())
        self.frames = {track: bio.frames_data(obj) for track, obj in self.proxies}
        self.items = {(item.track_id, item.frame): item for item in scene.lapose.items}
        self.world = bio.imported_world(scene)
        self.registered = set() if self.world is None else \
            {f.frame for f in self.world.frames if f.T_world_cam is not None}


def corrected_instances(scene, frame: int, snapshot: SceneSnapshot | None = None) -> list[poses_format.PoseInstance]:
    """The instances of ``frame`` as they stand in the scene (edits, flags and scale applied)."""
    snap = snapshot or SceneSnapshot(scene)
    out = []
    for track_id, obj in snap.proxies:
        data = snap.frames[track_id]
        if frame not in data:
            continue
        orig = poses_format.PoseInstance.from_json(data[frame]["orig"])
        d = data[frame]["d"]
        if bio.is_world_proxy(obj) and frame not in snap.registered:
            out.append(orig)   # no camera in this frame: the fused proxy says nothing about it
            continue
        R, t, size = bio.current_pose(obj, snap.camera, frame)
        item = snap.items.get((track_id, frame))
        verified = bool(item.verified) if item is not None else orig.verified
        flagged = bool(item.corrected) if item is not None else orig.corrected
        if review.symmetric_track(obj, frame, data):
            R = review.lock_symmetry_twist(R, orig.R)
        changed = not (_same(R, orig.R, UNCHANGED_ROTATION_TOL) and _same(t, orig.t, UNCHANGED_TRANSLATION_TOL)
                       and _same(size, orig.size, UNCHANGED_TRANSLATION_TOL) and d == orig.d)
        if changed:
            # Re-orthonormalise (float32 keys) so the record passes the rotation check exactly.
            u, _, vt = np.linalg.svd(R)
            R = u @ vt
            inst = poses_format.PoseInstance(
                track_id=track_id, category=orig.category, R=R, t_norm=t / d, s_norm=size / d, d=d,
                score=orig.score, bbox=orig.bbox, uncertainty=orig.uncertainty, source="human",
                model=orig.model, verified=verified, corrected=True, handle_visible=orig.handle_visible,
                extra=orig.extra)
        else:
            inst = orig
            inst.verified, inst.corrected = verified, flagged   # the review items start from the file's flags
            if verified or inst.corrected:
                inst.source = "human" if orig.source != "gt" else "gt"
        out.append(inst)
    return out


def export_poses(scene, filepath: str, overwrite: bool = False) -> Path:
    """Write the scene's poses to ``filepath`` (never the imported file itself).

    Unchanged instances keep their exact original values; edited ones get source ``human`` and
    ``corrected``; model provenance (``model``, ``score``, ``uncertainty``) is kept.  Relative image
    paths are rewritten relative to the new file's folder so the frame provenance stays valid.
    """
    target = Path(os.path.abspath(bpy.path.abspath(filepath)))
    src = bio.source_path(scene)
    if src and os.path.exists(src) and target.exists() and os.path.samefile(src, target):
        raise ValueError(f"refusing to overwrite the imported poses file {target}; choose another name")
    if src and os.path.abspath(src) == str(target):
        raise ValueError(f"refusing to overwrite the imported poses file {target}; choose another name")
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; enable overwrite or choose another name")
    frames = []
    snapshot = SceneSnapshot(scene)
    src_dir = Path(src).parent if src else target.parent
    for rec in bio.frame_records(scene):
        image = rec["image"]
        if not os.path.isabs(image):
            absolute = os.path.normpath(src_dir / image)
            try:
                image = os.path.relpath(absolute, target.parent)
            except ValueError:  # different drive on Windows
                image = absolute
        frames.append(poses_format.FramePoses(
            frame=rec["frame"], image=image, K=rec["K"], width=rec["width"], height=rec["height"],
            instances=corrected_instances(scene, rec["frame"], snapshot), video_frame=rec.get("video_frame"),
            extra=rec.get("extra")))
    written = poses_format.write_poses(target, frames, overwrite=True)
    if snapshot.world is not None:
        export_world(snapshot, bio.world_path_for(str(target)), overwrite)
    return written


def export_world(snapshot: SceneSnapshot, filepath: str, overwrite: bool = False) -> Path:
    """The imported world with each fused object at its proxy's current world pose.

    An object whose proxy moved gets ``source: "human"``; the camera path is kept.  Written as
    the world file of the exported poses (``NAME.world.json``), never over the imported one.
    """
    target = Path(filepath)
    src = bio.world_path_for(bio.source_path(snapshot.scene))
    if os.path.exists(src) and target.exists() and os.path.samefile(src, target):
        raise ValueError(f"refusing to overwrite the imported world file {target}; choose another poses file name")
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; enable overwrite or choose another name")
    world = snapshot.world
    proxies = dict(snapshot.proxies)
    objects = []
    for obj in world.objects:
        proxy = proxies.get(obj.track_id)
        if proxy is None or not bio.is_world_proxy(proxy):
            continue
        extent = np.asarray(proxy.data[bio.EXTENT_KEY], dtype=np.float64)
        T = np.eye(4)
        q = proxy.rotation_quaternion.normalized()
        T[:3, :3] = np.array(q.to_matrix(), dtype=np.float64)
        u, _, vt = np.linalg.svd(T[:3, :3])   # float32 channels: exactly orthonormal for the check
        T[:3, :3] = u @ vt
        T[:3, 3] = np.array(proxy.location, dtype=np.float64)
        size = np.array(proxy.scale, dtype=np.float64) * extent
        ds = [fd["d"] for fd in snapshot.frames[obj.track_id].values()]
        d = float(np.median(ds)) if ds else obj.d
        moved = not (_same(T, obj.T_world_obj, UNCHANGED_TRANSLATION_TOL) and _same(size, obj.size, UNCHANGED_TRANSLATION_TOL)
                     and d == obj.d)
        objects.append(world_format.WorldObject(obj.track_id, obj.category, T if moved else obj.T_world_obj,
                                                size if moved else obj.size, d, obj.frames,
                                                "human" if moved else obj.source, obj.extra))
    image_dir = Path(bio.source_path(snapshot.scene)).parent
    frames = []
    for rec in world.frames:   # image paths relative to the new file's folder, like the poses
        image = rec.image
        if not os.path.isabs(image):
            image = os.path.relpath(os.path.normpath(image_dir / image), target.parent)
        frames.append(world_format.WorldFrame(rec.frame, image, rec.T_world_cam, rec.video_frame, rec.status))
    return world_format.write_world(target, world_format.World(frames, objects, world.scale_source, world.sfm,
                                                               world.extra), overwrite=True)


# --------------------------------------------------------------------------------------
# Training samples in the NOCS layout
# --------------------------------------------------------------------------------------
def _nocs_material() -> bpy.types.Material:
    """Emission of the mesh's local coordinates + 0.5 (its vertices are NOCS coordinates)."""
    mat = bpy.data.materials.get("LaPose NOCS")
    if mat is not None:
        return mat
    mat = bpy.data.materials.new("LaPose NOCS")
    mat[bio.TAG] = "nocs_material"
    if mat.node_tree is None:   # Blender < 5: node trees are opt-in
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    coords = nodes.new("ShaderNodeTexCoord")
    add = nodes.new("ShaderNodeVectorMath")
    add.operation = "ADD"
    add.inputs[1].default_value = (0.5, 0.5, 0.5)
    emit = nodes.new("ShaderNodeEmission")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(coords.outputs["Object"], add.inputs[0])
    links.new(add.outputs["Vector"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def _id_depth_material() -> bpy.types.Material:
    """Emission (instance id, camera z-depth in metres, 0) read from the object's custom property."""
    mat = bpy.data.materials.get("LaPose ID Depth")
    if mat is not None:
        return mat
    mat = bpy.data.materials.new("LaPose ID Depth")
    mat[bio.TAG] = "id_material"
    if mat.node_tree is None:   # Blender < 5: node trees are opt-in
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "OBJECT"
    attr.attribute_name = "lapose_inst_id"
    cam = nodes.new("ShaderNodeCameraData")
    comb = nodes.new("ShaderNodeCombineXYZ")
    emit = nodes.new("ShaderNodeEmission")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(attr.outputs["Fac"], comb.inputs["X"])
    links.new(cam.outputs["View Z Depth"], comb.inputs["Y"])
    links.new(comb.outputs["Vector"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def _data_scene(src_scene, intr: Intrinsics) -> bpy.types.Scene:
    scene = bpy.data.scenes.new("LaPose NOCS render")
    scene[bio.TAG] = "nocs_scene"
    cam = bpy.data.objects.new("LaPose NOCS camera", bpy.data.cameras.new("LaPose NOCS camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    bio.apply_intrinsics(scene, cam.data, intr)
    cam.matrix_world = bio.lapose_camera(src_scene).matrix_world.copy()
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.cycles.max_bounces = 0
    scene.cycles.filter_width = 0.01      # every sample at the pixel centre: exact data, no blending
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    r.film_transparent = True
    r.use_compositing = False
    r.use_sequencer = False
    scene.view_settings.view_transform = "Raw"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("LaPose NOCS world")
    world.color = (0, 0, 0)
    scene.world = world
    settings = r.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = "IMAGE"
    settings.file_format = "OPEN_EXR"
    settings.color_mode = "RGBA"
    settings.color_depth = "32"
    return scene


def _render_exr(scene, path: str) -> np.ndarray:
    """Render ``scene`` to an EXR at ``path`` and return its (H, W, 4) float pixels, top row first."""
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True, scene=scene.name)
    img = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1].astype(np.float64)


def _read_footage_rgb(path: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an 8-bit footage image, read through Blender (no colour transform)."""
    img = bpy.data.images.load(path, check_existing=False)
    try:
        img.colorspace_settings.name = "Non-Color" if img.is_float else img.colorspace_settings.name
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    return np.clip(np.rint(px.reshape(h, w, 4)[::-1, :, :3] * 255.0), 0, 255).astype(np.uint8)


def _checked_sequence_name(name: str) -> str:
    """``name`` when it is one folder name (letters, digits, ``-``, ``_``, ``.``; not ``.``/``..``).

    ``ValueError`` otherwise, before anything is written: a name with a separator or ``..``
    would put the samples outside ``<root>/<split>/``.
    """
    if name in (".", "..") or not all(c.isalnum() or c in "-_." for c in name):
        raise ValueError(f"sequence must be one folder name (letters, digits, '-', '_', '.'), got {name!r}")
    return name


def _sequence_name(src: str) -> str:
    name = Path(src).resolve().parent.name if src else "sequence"
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "sequence"


def reviewed_proxies_missing(scene) -> dict[int, list[int]]:
    """{track id: frames} of review items marked verified or corrected whose proxy is no longer in the scene."""
    present = set(bio.proxies(scene))
    missing: dict[int, list[int]] = {}
    for item in scene.lapose.items:
        if (item.verified or item.corrected) and item.track_id not in present:
            missing.setdefault(int(item.track_id), []).append(int(item.frame))
    return missing


def check_reviewed(scene) -> int:
    """Number of reviewed (verified or corrected) instances; ``ValueError`` when there is none, or when
    a reviewed instance's proxy was deleted (its correction would silently go missing)."""
    missing = reviewed_proxies_missing(scene)
    if missing:
        listed = "; ".join(f"track {t} (frames {', '.join(map(str, sorted(f)[:6]))}{' ...' if len(f) > 6 else ''})"
                           for t, f in sorted(missing.items()))
        raise ValueError(f"reviewed poses of deleted proxies: {listed}; undo the deletion (Ctrl+Z) or re-import "
                         "the poses and review them again (nothing was written)")
    present = set(bio.proxies(scene))
    reviewed = sum(1 for i in scene.lapose.items if (i.verified or i.corrected) and i.track_id in present)
    if not reviewed:
        raise ValueError("no instance is verified or corrected: correct poses (Key corrected pose) or mark them "
                         "verified first (nothing was written)")
    return reviewed


def export_training(scene, directory: str, only_reviewed: bool = True, split: str = "train",
                    shape: str = "MESH", sequence: str = "", partial_frames: bool = False,
                    masks: str = "proxy", report: dict | None = None) -> list[str]:
    """Write NOCS-layout samples (color, coord, mask, depth, meta, label) for reviewed frames.

    A frame is exported when every instance in it is verified or corrected (``only_reviewed``), so
    no object in a training image goes unlabelled.  With ``partial_frames`` a frame is exported
    when at least one of its instances is reviewed, and only the reviewed instances are labelled
    (rendered into mask, coord and depth; the others are background): right for fine-tuning the
    pose network on a few corrections, wrong for training a detector.  With ``only_reviewed``,
    a scene with no reviewed instance, or with a reviewed instance whose proxy was deleted, is
    refused (``ValueError``) before anything is written.  Each instance's NOCS map and mask are rendered
    with Cycles on the CPU from the category proxy mesh (the generator's shape, NOCS-normalised),
    stretched to the instance's normalised size, at its corrected pose; the label scale is the
    unit-diagonal one (``d·‖s_norm‖``), so NOCS coordinates stay in the unit-diagonal box.  Depth is
    the proxies' z-depth (metres), 0 elsewhere.  With ``masks="run"`` an instance's mask is instead the
    mask the pose network was given at inference (``masks/NNNNNN.png`` of the ``lapose run`` beside the
    imported poses file, :mod:`lapose.formats.instance_masks`; the object's own pixels, whatever the
    correction did to the pose): its NOCS map is the proxy's where the two overlap and the nearest proxy
    pixels' elsewhere (:func:`lapose.geometry.extend_values`), its box the mask's.  An instance
    without such a mask (no file, an empty mask, or a mask whose box overlaps the instance's detection
    box less than ``MIN_RUN_MASK_BOX_IOU``) keeps the proxy silhouette.  ``report``, when given, gets
    the counts ``run_masks`` and ``proxy_masks`` of labelled instances.  A mask file that is not a
    16-bit PNG of the frame's size is refused (``ValueError``) before anything is written.
    Image prefixes are ``<split>/<sequence>/<frame>``
    (sequence: the poses file's folder name unless given).  As the generator does, the proxies'
    surface points go to ``obj_models/synth_<split>.pkl`` (merged) and mugs get an identity
    ``mug_meta`` entry.  Returns the written prefixes (root-relative).
    """
    root = Path(os.path.abspath(bpy.path.abspath(directory)))
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {', '.join(MASK_SOURCES)}, got {masks!r}")
    if only_reviewed:
        check_reviewed(scene)
    src = bio.source_path(scene)
    records = bio.frame_records(scene)
    intr = _export_camera(scene, records, split, root / layout.CAMERA_FILE)
    seq = _checked_sequence_name(sequence) if sequence else _sequence_name(src)
    written, models = [], {}
    counts = {"run_masks": 0, "proxy_masks": 0}
    snapshot = SceneSnapshot(scene)
    to_export = [(rec, insts) for rec in records
                 if (insts := _export_instances(scene, rec["frame"], snapshot, only_reviewed, partial_frames))]
    run_dir = Path(src).parent if (masks == "run" and src) else None
    if run_dir is not None:   # a damaged mask file is refused before anything is written
        for rec, _ in to_export:
            _run_masks(run_dir, rec)
    tmp = tempfile.mkdtemp(prefix="lapose-nocs-")
    # Created last, just before the try: nothing that can raise stands between it and its removal.
    data_scene = _data_scene(scene, intr)
    materials = _nocs_material(), _id_depth_material()
    try:
        for rec, insts in to_export:
            frame = rec["frame"]
            image_path = _footage_image(rec, src)
            proxies, units = _link_nocs_proxies(scene, data_scene, frame, insts, shape, models)
            ids, depth, nocs = _render_ids_depth_nocs(data_scene, proxies, materials, tmp)
            frame_masks = _run_masks(run_dir, rec) if run_dir is not None else None
            ids, depth, nocs = _apply_run_masks(insts, ids, depth, nocs, frame_masks, counts)
            prefix_rel = f"{split}/{seq}/{frame:06d}"
            _write_sample(root / prefix_rel, image_path, insts, units, ids, depth, nocs, shape)
            written.append(prefix_rel)
        if written:
            _update_dataset_root(root, split, intr, written, models)
    finally:
        _remove_render_scene(data_scene, tmp)
    if report is not None:
        report.update(counts)
    return written


def _run_masks(run_dir: Path, rec: dict) -> np.ndarray | None:
    """The run's (H, W) track-id masks of a frame record, or None; ``ValueError`` for a damaged file."""
    try:
        return instance_masks.read_frame_masks(run_dir, rec["frame"], size_hw=(rec["height"], rec["width"]))
    except instance_masks.InstanceMaskError as exc:
        raise ValueError(f"{exc}: re-run `lapose run` to write the masks again, or export with the proxy "
                         "silhouettes (masks: proxy)") from None


def _apply_run_masks(insts: list, ids: np.ndarray, depth: np.ndarray, nocs: np.ndarray,
                     frame_masks: np.ndarray | None, counts: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The proxy render (ids ``k + 1``, depth, NOCS) relabelled with the run's masks where they fit.

    Instance ``k`` takes the pixels of its track in ``frame_masks`` when they are non-empty, its
    proxy is visible, and the mask's box overlaps the instance's detection box by at least
    ``MIN_RUN_MASK_BOX_IOU``; its NOCS map is extended from the proxy's over them, and its depth
    kept where the proxy covers them (0 elsewhere).  Other instances keep their proxy silhouette
    on the pixels no run mask claimed.  Counts go to ``counts``.
    """
    visible = [k for k in range(len(insts)) if (ids == k + 1).any()]
    if frame_masks is None:
        counts["proxy_masks"] += len(visible)
        return ids, depth, nocs
    new_ids = np.full_like(ids, layout.BACKGROUND_ID)
    new_depth = np.zeros_like(depth)
    new_nocs = np.zeros_like(nocs)
    fallback = []
    for k in visible:
        proxy = ids == k + 1
        track_id = int(insts[k].track_id)   # 0 is the masks' background: no run mask can hold track 0
        own = frame_masks == track_id if track_id >= 1 else np.zeros_like(proxy)
        box = mask_to_bbox(own)
        if box is None or box_iou(box.astype(np.float64), np.asarray(insts[k].bbox, np.float64)) < MIN_RUN_MASK_BOX_IOU:
            fallback.append(k)
            continue
        new_ids[own] = k + 1
        new_nocs[own] = extend_values(nocs, proxy, own)[own]
        new_depth[own & proxy] = depth[own & proxy]
        counts["run_masks"] += 1
    for k in fallback:   # the proxy silhouette, under the pixels the run's masks left free
        free = (ids == k + 1) & (new_ids == layout.BACKGROUND_ID)
        new_ids[free], new_depth[free], new_nocs[free] = k + 1, depth[free], nocs[free]
        counts["proxy_masks"] += int(free.any())
    return new_ids, new_depth, new_nocs


def _export_camera(scene, records: list[dict], split: str, camera_file: Path) -> Intrinsics:
    """The one camera of a training export (the first frame record's K and image size).

    ``ValueError`` before anything is written when the footage is a movie, ``split`` is not
    train/test/val, or ``camera_file`` (the root's camera.json) holds other intrinsics.
    """
    spec = bio.footage(scene)
    if spec is not None and spec["kind"] == "MOVIE":
        raise ValueError("training export needs image footage (a folder of frames); this import uses a movie")
    if split not in ("train", "test", "val"):
        raise ValueError(f"split must be train, test or val, got {split!r}")
    rec0 = records[0]
    intr = Intrinsics.from_K(np.asarray(rec0["K"]), rec0["width"], rec0["height"])
    if camera_file.exists():
        existing = layout.read_camera(camera_file)
        if existing.width != intr.width or existing.height != intr.height or np.abs(existing.K - intr.K).max() > 1e-6:
            raise ValueError(f"{camera_file} holds other intrinsics ({existing.K.tolist()}); "
                             "a NOCS-layout root has one camera: export into another folder")
    return intr


def _export_instances(scene, frame: int, snapshot: SceneSnapshot, only_reviewed: bool,
                      partial_frames: bool) -> list[poses_format.PoseInstance]:
    """The instances of ``frame`` to label, or [] when the frame is not exported.

    With ``only_reviewed``: all of them if every one is verified or corrected, else none; with
    ``partial_frames`` too, just the reviewed ones.
    """
    insts = corrected_instances(scene, frame, snapshot)
    if not only_reviewed:
        return insts
    reviewed = [i for i in insts if i.verified or i.corrected]
    if partial_frames or len(reviewed) == len(insts):
        return reviewed
    return []


def _footage_image(rec: dict, src: str) -> Path:
    """The footage image of a frame record (a relative path is relative to the poses file ``src``);
    ``FileNotFoundError`` when it is missing."""
    image_path = Path(rec["image"])
    if not image_path.is_absolute():
        image_path = Path(src).parent / image_path
    if not image_path.exists():
        raise FileNotFoundError(f"frame {rec['frame']}: footage image {image_path} not found")
    return image_path


def _link_nocs_proxies(scene, data_scene, frame: int, insts: list, shape: str,
                       models: dict) -> tuple[list, list[tuple[np.ndarray, float]]]:
    """Link one proxy per instance into ``data_scene``, vertices in NOCS coordinates, at its pose.

    Instance ``k`` (0-based) gets id ``k + 1`` (the ``lapose_inst_id`` property the ID material
    reads).  The proxy mesh is stretched to the unit-diagonal box ``s_unit = s_norm / ‖s_norm‖``
    and placed with scale ``d_unit = d·‖s_norm‖`` (metres), so its world size is the instance's.
    Adds each new proxy model's surface points (NOCS, float32) to ``models``.
    Returns the linked ``(object, mesh)`` pairs and ``(s_unit, d_unit)`` per instance.
    """
    objs, units = [], []
    for k, inst in enumerate(insts):
        vertices, faces = proxy_meshes.proxy_geometry(inst.category, shape)
        extent = 2.0 * np.abs(vertices).max(axis=0)
        norm = float(np.linalg.norm(inst.s_norm))
        s_unit, d_unit = inst.s_norm / norm, inst.d * norm      # unit-diagonal NOCS box
        nocs_vertices = vertices * (s_unit / extent)           # NOCS coords of the stretched proxy
        mesh = bio.mesh_from_triangles(bpy, f"nocs {frame} {k}", nocs_vertices, faces)
        obj = bpy.data.objects.new(mesh.name, mesh)
        obj["lapose_inst_id"] = float(k + 1)
        obj.matrix_world = _cv_pose_to_world(scene, inst.R, inst.t, d_unit)
        data_scene.collection.objects.link(obj)
        objs.append((obj, mesh))
        units.append((s_unit, d_unit))
        name = proxy_meshes.proxy_model_name(inst.category, shape)
        if name not in models:
            models[name] = proxy_meshes.sample_surface(vertices, faces).astype(np.float32)
    return objs, units


def _render_ids_depth_nocs(data_scene, objs: list, materials: tuple,
                           tmp: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render ``data_scene`` twice (its proxies ``objs`` with the NOCS, then the ID/depth material;
    EXRs in ``tmp``), then remove the proxies and their meshes.

    Returns (H, W) instance ids (``layout.BACKGROUND_ID`` where no proxy is hit), (H, W) z-depth
    in metres (0 there) and (H, W, 3) NOCS coordinates (centred on 0), top row first.
    """
    nocs_mat, id_mat = materials
    for obj, mesh in objs:
        mesh.materials.clear()
        mesh.materials.append(nocs_mat)
    nocs_px = _render_exr(data_scene, os.path.join(tmp, "nocs.exr"))
    for obj, mesh in objs:
        mesh.materials.clear()
        mesh.materials.append(id_mat)
    id_px = _render_exr(data_scene, os.path.join(tmp, "id.exr"))
    for obj, mesh in objs:
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(mesh)
    hit = id_px[..., 3] > 0.5
    ids = np.where(hit, np.rint(id_px[..., 0]), layout.BACKGROUND_ID).astype(np.int64)
    depth = np.where(hit, id_px[..., 1], 0.0)
    return ids, depth, nocs_px[..., :3] - 0.5


def _write_sample(prefix: Path, image_path: Path, insts: list, units: list, ids: np.ndarray, depth: np.ndarray,
                  nocs: np.ndarray, shape: str) -> None:
    """Write one NOCS-layout sample at ``prefix``: colour (the footage), coord, mask, depth (mm), meta, label.

    Labelled are the instances whose id (``k + 1``) the render hit; ``units``: their (s_unit, d_unit).
    """
    mask = ids.astype(np.uint8)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    files = layout.image_files(prefix)
    layout.atomic_write_bytes(files["color"], png.encode_png(_read_footage_rgb(str(image_path))))
    layout.atomic_write_bytes(files["coord"], png.encode_png(
        layout.encode_coord_png(nocs, mask != layout.BACKGROUND_ID)))
    layout.atomic_write_bytes(files["mask"], png.encode_png(mask))
    layout.atomic_write_bytes(files["depth"], png.encode_png(layout.depth_to_mm(depth)))
    kept = [(k + 1, inst, units[k]) for k, inst in enumerate(insts) if (ids == k + 1).any()]
    names = [proxy_meshes.proxy_model_name(i.category, shape) for _, i, _ in kept]
    layout.write_meta(files["meta"], [layout.MetaRow(k, category_info(i.category).class_id, n)
                                      for (k, i, _), n in zip(kept, names)])
    label = layout.make_label(
        class_ids=[category_info(i.category).class_id for _, i, _ in kept],
        instance_ids=[k for k, _, _ in kept], model_list=names,
        bboxes=np.asarray([mask_to_bbox(ids == k) for k, _, _ in kept], dtype=np.int64).reshape(len(kept), 4),
        scales=[u[1] for _, _, u in kept], rotations=[i.R for _, i, _ in kept],
        translations=[i.t for _, i, _ in kept],
        handle_visibility=[int(i.handle_visible is not False) for _, i, _ in kept],
        sizes=[u[0] for _, _, u in kept])
    layout.write_label(files["label"], label)


def _update_dataset_root(root: Path, split: str, intr: Intrinsics, written: list[str], models: dict) -> None:
    """After a training export: the root's camera, ``<split>`` list (merged with the prefixes it
    held) and object models as the generator writes them (``obj_models/synth_<split>.pkl`` merged,
    an identity ``mug_meta`` entry per mug model)."""
    layout.write_camera(root / layout.CAMERA_FILE, intr)
    listed = layout.list_file(root, split)
    previous = layout.read_list(listed) if os.path.exists(listed) else []
    layout.write_list(listed, sorted(set(previous) | set(written)))
    models_path = root / "obj_models" / f"synth_{split}.pkl"
    merged = {}
    if models_path.exists():  # restricted unpickler: the dataset folder may come from anyone
        merged = load_pickle(models_path, "model points pickle")
    merged.update(models)
    layout.atomic_write_bytes(models_path, pickle.dumps(dict(sorted(merged.items())),
                                                        protocol=layout.PICKLE_PROTOCOL))
    meta = layout.read_mug_meta(layout.mug_meta_path(root))
    meta.update({name: (np.zeros(3), 1.0) for name in models if name.startswith("mug_") or name.endswith("_mug")})
    layout.write_mug_meta(layout.mug_meta_path(root), meta)


def _remove_render_scene(data_scene, tmp: str) -> None:
    """Remove the NOCS render scene with its objects, and the temporary render folder ``tmp``."""
    for obj in list(data_scene.objects):
        bpy.data.objects.remove(obj)
    bpy.data.scenes.remove(data_scene)
    for name in os.listdir(tmp):
        os.unlink(os.path.join(tmp, name))
    os.rmdir(tmp)


def _cv_pose_to_world(scene, R, t, d):
    from mathutils import Matrix
    T_world_cv = bio.camera_T_world_cv(bio.lapose_camera(scene))
    T = np.eye(4)
    T[:3, :3] = d * np.asarray(R)
    T[:3, 3] = t
    return Matrix((T_world_cv @ T).tolist())
