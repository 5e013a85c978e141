"""A scripted annotator: drives the real add-on headless to correct K poses and export training samples.

Run with the venv's Python (the ``bpy`` module)::

    .venv/bin/python examples/closed_loop/annotate.py --zip ADDON.zip --poses RUN/poses.jsonl \
        --truth SEQ/poses_gt.jsonl --corrections K --samples SAMPLES --sequence NAME

It simulates a person with the add-on's own operators, in the order a person uses them:

1. installs the extension from its built zip into a temporary local repository (Blender's
   ``extensions.package_install_files``, the same as "Install from Disk");
2. imports the pipeline's poses (``import_scene.lapose_poses``; a ``world.json`` beside them
   gives fused proxies, where one correction holds in every frame);
3. visits instances with "Next most uncertain" (``lapose.next_uncertain``: most uncertain first,
   reviewed ones skipped) and, for each of the first K, moves the selected proxy to the true pose
   from the generator's labels (what a person does with the gizmo) and keys it with "Key
   corrected pose" (``lapose.key_pose``, which marks it corrected);
4. exports training samples (``lapose.export_training``) of the reviewed instances; with
   ``--unreviewed model`` of every instance instead ("Only reviewed frames" off: the corrections where
   made, the model's imported poses elsewhere), for self-training on footage nobody reviewed
   (``--corrections 0``).

The truth is matched to the visited instance by category and 2D box overlap in that frame (the
run's track ids are not the generator's instance ids).  Prints one JSON line: corrections made,
their rotation errors before the correction, and the exported sample prefixes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

# Keep Blender's user folders out of the home directory (must be set before the first `import bpy`).
_TMP = tempfile.mkdtemp(prefix="lapose-annotator-")
for _name in ("BLENDER_USER_RESOURCES", "BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_DATAFILES",
              "BLENDER_USER_EXTENSIONS"):
    os.environ.setdefault(_name, os.path.join(_TMP, _name.lower()))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_TMP, "cache"))

import importlib  # noqa: E402

import bpy  # noqa: E402  (importing bpy puts addon_utils on sys.path)
import numpy as np  # noqa: E402

REPO_MODULE = "lapose_annotator"
MODULE = f"bl_ext.{REPO_MODULE}.lapose_studio"
MIN_BOX_IOU = 0.5


def install_from_zip(zip_path: str):
    """Install and enable the extension from its zip in a fresh local repository; returns its module."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    repo_dir = os.path.join(_TMP, "repo")
    os.makedirs(repo_dir, exist_ok=True)
    bpy.context.preferences.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=repo_dir,
                                                 source="USER")
    result = bpy.ops.extensions.package_install_files(filepath=os.path.abspath(zip_path), repo=REPO_MODULE,
                                                      enable_on_install=True)
    if result != {"FINISHED"}:
        sys.exit(f"annotate: error: installing {zip_path} failed ({result})")
    return importlib.import_module(MODULE)


def truth_by_frame(path: str) -> dict:
    from lapose.formats.poses import read_poses

    return {f.frame: f.instances for f in read_poses(path)}


def match_truth(inst_json: dict, truths: list):
    """The true instance of the same category whose box overlaps the visited one most (IoU >= 0.5), or None."""
    from lapose.geometry import box_iou

    box = np.asarray(inst_json["bbox"], dtype=np.float64)
    scored = [(box_iou(box, gt.bbox), k) for k, gt in enumerate(truths) if gt.category == inst_json["category"]]
    if not scored or max(scored)[0] < MIN_BOX_IOU:
        return None
    return truths[max(scored)[1]]


def parse_frames(text: str):
    """``A-B`` -> (A, B) inclusive frame indices; empty -> None (every frame)."""
    if not text:
        return None
    try:
        lo, hi = (int(v) for v in text.split("-", 1))
    except ValueError:
        sys.exit(f"annotate: error: --frames {text!r}: expected A-B, e.g. 0-7")
    return lo, hi


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--zip", required=True, help="the built extension (lapose addon build --out DIR)")
    p.add_argument("--poses", required=True, help="poses.jsonl of `lapose run` on the sequence")
    p.add_argument("--truth", default=None,
                   help="the generator's poses_gt.jsonl of the same sequence (needed when --corrections > 0)")
    p.add_argument("--corrections", type=int, required=True, help="K: instances to correct, most uncertain first")
    p.add_argument("--samples", required=True, help="training-sample folder (NOCS layout; merged when it exists)")
    p.add_argument("--sequence", default="", help="sample prefix folder (default: the poses file's folder name)")
    p.add_argument("--frames", default="", metavar="A-B",
                   help="correct only instances of frames A..B (the rest of the sequence is held out); default all")
    p.add_argument("--masks", choices=("run", "proxy"), default="proxy",
                   help="object masks of the exported samples: the run's own (masks/ beside --poses) or the proxy "
                        "silhouettes (the export operator's 'Object masks')")
    p.add_argument("--unreviewed", choices=("skip", "model"), default="skip",
                   help="instances nobody reviewed: left out of the export (skip) or labelled with the imported "
                        "poses (model: the export operator's 'Only reviewed frames' off; self-training)")
    p.add_argument("--blend", default=None, help="also save the corrected scene as this .blend")
    args = p.parse_args(argv)
    if args.corrections < 0:
        p.error(f"--corrections {args.corrections}: expected a whole number >= 0")
    if args.corrections > 0 and not args.truth:
        p.error(f"--corrections {args.corrections} needs --truth (the generator's poses_gt.jsonl the scripted person "
                "sets); only --corrections 0 runs without it")
    frames = parse_frames(args.frames)

    ext = install_from_zip(args.zip)
    bio = ext.blender_io
    assert bpy.ops.import_scene.lapose_poses(filepath=os.path.abspath(args.poses), proxy_shape="MESH") == {"FINISHED"}
    scene = bpy.context.scene
    truths = truth_by_frame(args.truth) if args.truth else {}
    cam = bio.lapose_camera(scene)
    corrected, skipped, visits = [], 0, 0
    while len(corrected) < args.corrections and visits <= len(scene.lapose.items):
        if bpy.ops.lapose.next_uncertain() != {"FINISHED"}:
            break   # every instance reviewed
        visits += 1
        item = scene.lapose.items[scene.lapose.active_index]
        if frames is not None and not frames[0] <= item.frame <= frames[1]:
            continue   # a held-out frame: the queue moves on from here
        obj = bio.proxies(scene)[item.track_id]
        orig = bio.frames_data(obj)[item.frame]["orig"]
        gt = match_truth(orig, truths.get(item.frame, []))
        if gt is None:   # a false detection: a person would leave it; the queue moves on from here
            skipped += 1
            continue
        R0, _, _ = bio.current_pose(obj, cam, item.frame)
        # The gizmo edit: the proxy's transform at the true pose (the category mesh's extent stays).
        loc, quat, scale = bio.pose_to_world(bio.camera_T_world_cv(cam, item.frame), gt.R, gt.t, gt.size,
                                             np.asarray(obj.data[bio.EXTENT_KEY]))
        obj.location, obj.rotation_quaternion, obj.scale = loc, quat, scale
        assert bpy.ops.lapose.key_pose() == {"FINISHED"}
        err = float(np.degrees(np.arccos(np.clip((np.trace(R0.T @ gt.R) - 1) / 2, -1, 1))))
        corrected.append({"frame": int(item.frame), "track": int(item.track_id), "category": item.category,
                          "uncertainty": round(float(item.uncertainty), 6), "rot_error_before_deg": round(err, 2)})
    written = []
    if corrected or args.unreviewed == "model":
        before = set()
        listed = os.path.join(args.samples, "train_list.txt")
        if os.path.exists(listed):
            with open(listed, encoding="utf-8") as fh:
                before = {line.strip() for line in fh if line.strip()}
        only_reviewed = args.unreviewed == "skip"
        assert bpy.ops.lapose.export_training(directory=os.path.abspath(args.samples), only_reviewed=only_reviewed,
                                              partial_frames=True, split="train", masks=args.masks.upper(),
                                              sequence=args.sequence) == {"FINISHED"}
        with open(listed, encoding="utf-8") as fh:
            written = sorted({line.strip() for line in fh if line.strip()} - before)
    if args.blend:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.blend))
    reviewed = sum(1 for i in scene.lapose.items if i.corrected or i.verified)
    print(json.dumps({"poses": args.poses, "corrections": len(corrected), "reviewed_instances": reviewed,
                      "false_detections_skipped": skipped, "samples": args.samples, "new_prefixes": len(written),
                      "corrected": corrected}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
