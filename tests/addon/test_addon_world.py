"""world.json in Blender: animated camera along the solved path, one static proxy per fused object,
edit once → every frame's exported pose changes consistently; without world.json nothing changes."""
import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import SMALL_K, jsonl, submodule  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.formats import world as W  # noqa: E402
from lapose.geometry import invert_rigid, look_at_cv, make_transform, rot_x, rot_y, rot_z  # noqa: E402

pytestmark = pytest.mark.blender

N_FRAMES = 5
UNREGISTERED = 3
MUG = make_transform(rot_z(30) @ rot_x(90), [0.05, 0.02, 0.045])   # standing on the z = 0 table
MUG_SIZE = np.array([0.12, 0.09, 0.1])


def _camera(f):
    a = np.radians(-20 + 10 * f)
    return look_at_cv(np.array([0.8 * np.sin(a), -0.8 * np.cos(a), 0.4]), np.zeros(3), np.array([0.0, 0.0, 1.0]))


def write_fused_run(folder):
    """A run folder as the pipeline writes it: poses.jsonl with a fused mug (track 1) on the registered
    frames and its per-frame estimate on the unregistered one, a per-frame bottle (track 2), world.json."""
    folder.mkdir(parents=True, exist_ok=True)
    d = float(np.linalg.norm(MUG_SIZE))
    records = []
    for f in range(N_FRAMES):
        T_cam_obj = invert_rigid(_camera(f)) @ MUG
        if f == UNREGISTERED:
            T_cam_obj = T_cam_obj @ make_transform(rot_y(7), [0.01, 0, 0])   # this frame's own estimate
        mug = P.PoseInstance.from_metric(1, "mug", T_cam_obj[:3, :3], T_cam_obj[:3, 3], MUG_SIZE, d=d, score=0.9,
                                         model=P.ModelInfo("m", "1"), handle_visible=True,
                                         source="model" if f == UNREGISTERED else "fused")
        bottle = P.PoseInstance.from_metric(2, "bottle", rot_x(-20 + 2 * f), [0.1, 0.05, 0.9 + 0.01 * f],
                                            [0.07, 0.2, 0.07], score=0.8, model=P.ModelInfo("m", "1"))
        records.append(P.FramePoses(f, f"frames/{f:06d}.png", SMALL_K.K, SMALL_K.width, SMALL_K.height, [mug, bottle]))
    P.write_poses(folder / "poses.jsonl", records)
    world = W.World([W.WorldFrame(f, f"frames/{f:06d}.png", None if f == UNREGISTERED else _camera(f))
                     for f in range(N_FRAMES)],
                    [W.WorldObject(1, "mug", MUG, MUG_SIZE, d, [0, 1, 2, 4])], "scale_net",
                    {"frames": N_FRAMES, "registered": N_FRAMES - 1})
    W.write_world(folder / "world.json", world)
    return str(folder / "poses.jsonl")


def test_world_import_animates_the_camera_and_places_one_static_proxy(lp, tmp_path):
    path = write_fused_run(tmp_path / "run")
    assert bpy.ops.import_scene.lapose_poses(filepath=path, footage=False) == {"FINISHED"}
    scene = bpy.context.scene
    bio = submodule("blender_io")
    cam = bio.lapose_camera(scene)
    proxies = bio.proxies(scene)
    assert sorted(proxies) == [1, 2]
    mug, bottle = proxies[1], proxies[2]
    assert bio.is_world_proxy(mug) and not bio.is_world_proxy(bottle)
    assert bio.action_fcurves(mug) == [] and bio.action_fcurves(bottle)   # static vs per-frame keys
    extent = np.asarray(mug.data[bio.EXTENT_KEY])
    np.testing.assert_allclose(np.array(mug.matrix_world), MUG @ np.diag([*(MUG_SIZE / extent), 1.0]), atol=1e-6)
    records = {r.frame: r for r in P.read_poses(path)}
    for f in range(N_FRAMES):
        scene.frame_set(f)
        held = _camera(UNREGISTERED - 1) if f == UNREGISTERED else _camera(f)
        np.testing.assert_allclose(bio.camera_T_world_cv(cam), held, atol=1e-6)       # the solved path
        np.testing.assert_allclose(bio.camera_T_world_cv(cam, f), held, atol=1e-6)    # read from the keys
        if f != UNREGISTERED:   # the static proxy, seen from this frame, is the file's fused pose
            R, t, size = bio.current_pose(mug, cam, f)
            inst = records[f].instance(1)
            np.testing.assert_allclose(R, inst.R, atol=1e-5)
            np.testing.assert_allclose(t, inst.t, atol=1e-5)
        R, t, _ = bio.current_pose(bottle, cam, f)   # per-frame tracks are placed through the moving camera
        np.testing.assert_allclose(t, records[f].instance(2).t, atol=1e-5)


def test_edit_once_changes_every_frame_consistently(lp, tmp_path):
    path = write_fused_run(tmp_path / "run")
    bpy.ops.import_scene.lapose_poses(filepath=path, footage=False)
    scene = bpy.context.scene
    bio = submodule("blender_io")
    mug = bio.proxies(scene)[1]
    # One correction in the world: 4 cm along x and a 10° turn about the table normal.
    mug.location = (np.array(mug.location) + [0.04, 0.0, 0.0]).tolist()
    from mathutils import Quaternion
    mug.rotation_quaternion = Quaternion((0, 0, 1), np.radians(10)) @ mug.rotation_quaternion
    out = tmp_path / "corrected.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(out)) == {"FINISHED"}
    T_new = make_transform(rot_z(10) @ MUG[:3, :3], MUG[:3, 3] + [0.04, 0, 0])
    original = {r.frame: r for r in P.read_poses(path)}
    for rec in P.read_poses(out):
        mug_inst, bottle_inst = rec.instance(1), rec.instance(2)
        assert bottle_inst.to_json() == original[rec.frame].instance(2).to_json()   # untouched
        if rec.frame == UNREGISTERED:   # no camera: the frame keeps its own estimate
            assert mug_inst.to_json() == original[rec.frame].instance(1).to_json()
            continue
        assert mug_inst.source == "human" and mug_inst.corrected
        expected = invert_rigid(_camera(rec.frame)) @ T_new
        np.testing.assert_allclose(mug_inst.R, expected[:3, :3], atol=1e-5)
        np.testing.assert_allclose(mug_inst.t, expected[:3, 3], atol=1e-5)
        assert mug_inst.d == original[rec.frame].instance(1).d
    world = W.read_world(tmp_path / "corrected.world.json")
    W.validate_with_jsonschema(json.loads((tmp_path / "corrected.world.json").read_text()))
    obj = world.object(1)
    assert obj.source == "human"
    np.testing.assert_allclose(obj.T_world_obj, T_new, atol=1e-5)
    np.testing.assert_allclose(world.camera(2), _camera(2), atol=1e-12)
    assert world.frames[0].image == "run/frames/000000.png"   # relative to the new file's folder
    # Import the corrected pair again: the proxy sits where it was left.
    bpy.ops.import_scene.lapose_poses(filepath=str(out), footage=False)
    np.testing.assert_allclose(np.array(bio.proxies(scene)[1].location), T_new[:3, 3], atol=1e-6)
    # the imported files themselves are never overwritten
    with pytest.raises(RuntimeError, match="refusing to overwrite"):
        bpy.ops.lapose.export_poses(filepath=str(out))
    assert jsonl(path)


def test_without_world_json_the_camera_stays_fixed(lp, tmp_path):
    path = write_fused_run(tmp_path / "run")
    bpy.ops.import_scene.lapose_poses(filepath=path, footage=False)
    (tmp_path / "run" / "world.json").unlink()
    assert bpy.ops.import_scene.lapose_poses(filepath=path, footage=False) == {"FINISHED"}
    scene = bpy.context.scene
    bio = submodule("blender_io")
    cam = bio.lapose_camera(scene)
    assert bio.action_fcurves(cam) == [] and not bio.is_world_proxy(bio.proxies(scene)[1])
    np.testing.assert_allclose(bio.camera_T_world_cv(cam), bio.DEFAULT_T_WORLD_CV, atol=1e-6)
    for f in range(N_FRAMES):   # every track keyed per frame, as before
        scene.frame_set(f)
        R, t, _ = bio.current_pose(bio.proxies(scene)[1], cam, f)
        np.testing.assert_allclose(t, P.read_poses(path)[f].instance(1).t, atol=1e-5)
