"""Review poses in Blender headless: import, metric-scale correction, export corrected poses + training samples.

Run with the venv's Python (the ``bpy`` module), after building the add-on with
``lapose addon build --out OUT/addon`` (see README.md):

    .venv/bin/python examples/blender_review/review.py OUT/addon POSES.jsonl OUT

It enables the add-on from the build folder (a temporary local extension repository), imports
POSES.jsonl (camera, footage, one proxy per track), tells Blender "the mug is 10 cm tall" (one
scale for the whole track: t and size of every frame scale together), marks the first frames of
every track verified, and writes OUT/corrected_poses.jsonl and OUT/samples/ (NOCS layout) with
the add-on's export operators.
"""
import os
import sys
import tempfile

# Keep Blender's user folders out of the home directory (must be set before the first `import bpy`).
_tmp = tempfile.mkdtemp(prefix="lapose-review-")
os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_tmp, "blender"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))

import importlib  # noqa: E402

import bpy  # noqa: E402  (importing bpy puts addon_utils on sys.path)

REPO_MODULE = "lapose_example"
MODULE = f"bl_ext.{REPO_MODULE}.lapose_studio"
REVIEWED_FRAMES = 3
MUG_HEIGHT_M = 0.10


def enable_addon(build_folder: str):
    """Register ``build_folder`` (holding lapose_studio/) as a local extension repo and enable the add-on."""
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE,
                                                 custom_directory=os.path.abspath(build_folder), source="USER")
    addon_utils.enable(MODULE, default_set=True, handle_error=None)
    return importlib.import_module(MODULE)


def select(obj) -> None:
    layer = bpy.context.view_layer
    for other in layer.objects:
        other.select_set(False)
    obj.select_set(True)
    layer.objects.active = obj


def main(build_folder: str, poses: str, out: str) -> None:
    ext = enable_addon(build_folder)
    assert bpy.ops.import_scene.lapose_poses(filepath=os.path.abspath(poses), proxy_shape="MESH") == {"FINISHED"}
    scene = bpy.context.scene
    bio = ext.blender_io
    tracks = bio.proxies(scene)
    print(f"imported {len(tracks)} tracks over {scene.frame_end - scene.frame_start + 1} frames")

    # Metric-scale correction: "this mug is 10 cm tall" (its y extent), one scale for the whole track.
    mugs = [obj for obj in tracks.values() if obj["lapose_category"] == "mug"]
    if not mugs:
        sys.exit("no mug track in the poses file: this example corrects a mug's height")
    mug = mugs[0]
    cam = bio.lapose_camera(scene)
    scene.frame_set(0)
    before = bio.current_pose(mug, cam, 0)[2]
    select(mug)
    assert bpy.ops.lapose.set_track_size(size=MUG_HEIGHT_M, dimension="Y") == {"FINISHED"}
    after = bio.current_pose(mug, cam, 0)[2]
    print(f"{mug.name}: size at frame 0 {[round(float(v), 4) for v in before]} m -> "
          f"{[round(float(v), 4) for v in after]} m")

    # A reviewer checked the first frames of every track.
    for item in scene.lapose.items:
        if item.frame < REVIEWED_FRAMES:
            item.verified = True

    os.makedirs(out, exist_ok=True)
    corrected = os.path.join(os.path.abspath(out), "corrected_poses.jsonl")
    assert bpy.ops.lapose.export_poses(filepath=corrected, overwrite=True) == {"FINISHED"}
    samples = os.path.join(os.path.abspath(out), "samples")
    assert bpy.ops.lapose.export_training(directory=samples, only_reviewed=True, split="train",
                                          sequence="review") == {"FINISHED"}
    print(f"wrote {corrected}")
    print(f"wrote {samples} (NOCS layout, frames whose instances are all verified or corrected)")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
