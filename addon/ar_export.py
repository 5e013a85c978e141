"""AR hand-off: the imported LaPose setup (camera + proxies) as USDZ or GLB, through Blender's exporters.

The scene is the one :func:`blender_io.import_poses` built (no second scene builder); this module
only selects what to ship and calls ``bpy.ops.wm.usd_export`` / ``bpy.ops.export_scene.gltf``:

* metres (``meters_per_unit`` 1) and y-up: USD with Blender's axis conversion (forward −Z, up +Y),
  glTF with its built-in y-up conversion;
* the camera with the exact intrinsics as focal length, sensor and shift (USD: aperture and
  aperture offsets; glTF can only store a vertical field of view and an aspect ratio, so the
  exact K also travels in the camera node's extras as ``lapose_K``);
* one proxy per track, animated per frame (constant between keys), named ``<category> <track>``
  with ``lapose_category`` / ``lapose_track`` as USD ``userProperties`` and glTF node extras.

The per-frame bookkeeping the add-on keeps on each proxy (original instances, for the poses
export) is left out of the file and restored afterwards; the user's scene is not changed.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import bpy

from . import blender_io as bio

FORMATS = {"usdz": ".usdz", "glb": ".glb"}
#: Custom properties that stay in Blender (large or internal); everything else is exported as metadata.
_PRIVATE_KEYS = (bio.FRAMES_KEY,)


def _plain(value):
    """A Python copy of an ID property (groups become dicts), safe to keep after the property is deleted."""
    return value.to_dict() if hasattr(value, "to_dict") else value


def check_target(filepath: str, fmt: str, overwrite: bool = False) -> Path:
    """The output path, after checking format, extension, folder and overwrite (raises ValueError)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown AR format {fmt!r}; expected one of {', '.join(FORMATS)}")
    target = Path(bpy.path.abspath(filepath)).resolve() if filepath else None
    if target is None or target.suffix.lower() != FORMATS[fmt]:
        raise ValueError(f"the {fmt} output must end in {FORMATS[fmt]}, got {filepath!r}")
    if not target.parent.is_dir():
        raise ValueError(f"the output folder {target.parent} does not exist; create it first")
    if target.exists() and not overwrite:
        raise ValueError(f"{target} already exists; choose another name or allow overwriting")
    return target


def shipped_objects(scene: bpy.types.Scene) -> tuple[bpy.types.Object, list[bpy.types.Object]]:
    """(camera, proxies sorted by track) of the scene's LaPose setup; ValueError when either is missing."""
    cam = bio.lapose_camera(scene)
    if cam is None:
        raise ValueError("this scene has no imported LaPose camera (File > Import > LaPose poses)")
    objs = [obj for _, obj in sorted(bio.proxies(scene).items())]
    if not objs:
        raise ValueError("the imported poses hold no objects: nothing to place in an AR viewer")
    return cam, objs


def export_ar(scene: bpy.types.Scene, filepath: str, fmt: str, overwrite: bool = False) -> Path:
    """Write the LaPose camera and proxies of ``scene`` to ``filepath`` as ``fmt`` (usdz | glb).

    Written to a temporary file beside the target and moved into place when the exporter
    succeeded, so a failed export leaves an existing file untouched.  Returns the path.
    """
    target = check_target(filepath, fmt, overwrite)
    cam, objs = shipped_objects(scene)
    shipped = [cam, *objs]
    view_layer = bpy.context.view_layer
    selection = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    hidden = {o.name: (o.hide_get(), o.hide_viewport, o.hide_render) for o in shipped}
    # Proxies are keyed hidden on frames without their track; exporters skip hidden objects, so the
    # visibility curves are muted for the export (the file carries the pose keys, not visibility).
    muted = [fc for o in shipped for fc in bio.action_fcurves(o)
             if fc.data_path in ("hide_render", "hide_viewport") and not fc.mute]
    stash = {o.name: {k: _plain(o[k]) for k in _PRIVATE_KEYS if k in o} for o in shipped}
    frame = scene.frame_current
    fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    try:
        for o in shipped:
            for k in stash[o.name]:
                del o[k]
        for o in view_layer.objects:
            o.select_set(False)
        for fc in muted:
            fc.mute = True
        for o in shipped:
            o.hide_viewport = o.hide_render = False
            o.hide_set(False)
            o.select_set(True)
        view_layer.objects.active = cam
        if fmt == "usdz":
            result = bpy.ops.wm.usd_export(
                filepath=tmp, check_existing=False, selected_objects_only=True, export_animation=True,
                export_materials=True, generate_preview_surface=True, export_custom_properties=True,
                convert_orientation=True, export_global_forward_selection="NEGATIVE_Z",
                export_global_up_selection="Y", convert_scene_units="METERS", meters_per_unit=1.0,
                export_lights=False, export_cameras=True, export_meshes=True, xform_op_mode="TRS",
                evaluation_mode="RENDER")
        else:
            result = bpy.ops.export_scene.gltf(
                filepath=tmp, check_existing=False, export_format="GLB", use_selection=True,
                export_cameras=True, export_lights=False, export_extras=True, export_yup=True,
                export_animations=True, export_animation_mode="SCENE", export_anim_scene_split_object=False,
                export_frame_range=True,
                export_force_sampling=True, export_optimize_animation_size=False,
                export_anim_slide_to_zero=False, export_negative_frame="SLIDE", export_materials="EXPORT")
        if "FINISHED" not in result or os.path.getsize(tmp) == 0:
            raise ValueError(f"Blender's {fmt} exporter did not write {target} ({result})")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would surprise whoever serves the file
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        for fc in muted:
            fc.mute = False
        for o in shipped:
            for k, v in stash[o.name].items():
                o[k] = v
            o.hide_set(hidden[o.name][0])
            o.hide_viewport, o.hide_render = hidden[o.name][1:]
        for o in view_layer.objects:
            o.select_set(o in selection)
        view_layer.objects.active = active
        scene.frame_set(frame)
    return target
