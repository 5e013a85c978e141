"""End-to-end smoke run of the built extension under any bpy (run as a script by test_addon_bpy_versions.py).

Usage: ``python compat_smoke.py STAGING_PARENT WORK_DIR`` with an interpreter that has ``bpy``
and numpy, and the repository root on ``PYTHONPATH``.  Prints ``SMOKE OK <bpy version>`` on success.
"""
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="lapose-compat-"))
os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp(prefix="lapose-compat-cache-"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from addon_testdata import enable_from, make_instances, submodule, write_sequence  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import project  # noqa: E402


def main(staging_parent: str, work: str) -> None:
    work = Path(work)
    enable_from(staging_parent)
    path = write_sequence(work / "seq", n_frames=3)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    scene = bpy.context.scene
    bio, review = submodule("blender_io"), submodule("review")
    cam = bio.lapose_camera(scene)
    # Camera: Blender's projection equals K.
    r = scene.render
    dg = bpy.context.evaluated_depsgraph_get()
    proj = np.array(cam.calc_matrix_camera(dg, x=r.resolution_x, y=r.resolution_y, scale_x=r.pixel_aspect_x,
                                           scale_y=r.pixel_aspect_y)) @ np.array(cam.matrix_world.inverted())
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.5, 2, 50)]
    T = bio.camera_T_world_cv(cam)
    h = np.c_[X @ T[:3, :3].T + T[:3, 3], np.ones(50)] @ proj.T
    uv = np.c_[(h[:, 0] / h[:, 3] + 1) / 2 * r.resolution_x - 0.5, (1 - h[:, 1] / h[:, 3]) / 2 * r.resolution_y - 0.5]
    K = np.asarray(P.read_poses(path)[0].K)
    err = float(np.abs(uv - project(X, K)).max())
    assert err < 1e-3, err
    # Keys and poses.
    for f in range(3):
        for inst in make_instances(f):
            R, t, size = bio.current_pose(bio.proxies(scene)[inst.track_id], cam, f)
            assert np.abs(t - inst.t).max() < 1e-6 and np.abs(R - inst.R).max() < 1e-6
    # Correction + export + re-import.
    laptop = bio.proxies(scene)[2]
    bpy.context.view_layer.objects.active = laptop
    scene.frame_set(1)
    assert bpy.ops.lapose.nudge(mode="TRANSLATE", axis="X", direction=1, coarse=True) == {"FINISHED"}
    assert bpy.ops.lapose.next_uncertain() == {"FINISHED"}
    out = work / "out.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(out)) == {"FINISHED"}
    edited = P.read_poses(out)[1].instance(2)
    assert edited.corrected and abs(edited.t[0] - make_instances(1)[2].t[0] - 0.01) < 1e-6
    assert bpy.ops.import_scene.lapose_poses(filepath=str(out)) == {"FINISHED"}
    # Training export and AR preview render (Cycles CPU, compositor over the footage).
    for item in scene.lapose.items:
        item.verified = True
    assert bpy.ops.lapose.export_training(directory=str(work / "dataset"), sequence="seq") == {"FINISHED"}
    assert len(list((work / "dataset" / "train" / "seq").glob("*_coord.png"))) == 3
    assert bpy.ops.lapose.render_preview(filepath=str(work / "preview"), samples=1, frame_start=0, frame_end=0) \
        == {"FINISHED"}
    # The footage shows through around the proxies (compositor wired right on this version).
    footage = bpy.data.images.load(str(work / "seq" / "frames" / "000000.png"))
    render = bpy.data.images.load(str(work / "preview" / "preview_0000.png"))
    a, b = np.empty(len(footage.pixels), np.float32), np.empty(len(render.pixels), np.float32)
    footage.pixels.foreach_get(a)
    render.pixels.foreach_get(b)
    same = (np.abs(a - b).reshape(-1, 4)[:, :3].max(axis=1) < 3 / 255).mean()
    assert same > 0.5, same
    print(f"SMOKE OK {bpy.app.version_string} camera error {err:.1e} px, footage pixels kept {same:.2f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
