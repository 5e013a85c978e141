"""Correction and export: next-most-uncertain, nudges, symmetric lock, metric scale, copy, undo, export."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import jsonl, make_instances, submodule, write_sequence  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import geodesic_angle_deg, rot_y  # noqa: E402

pytestmark = pytest.mark.blender


def _setup(tmp_path, n_frames=5):
    path = write_sequence(tmp_path / "seq", n_frames=n_frames)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    return path, bpy.context.scene, submodule("blender_io"), submodule("review")


def _select(scene, obj):
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(False)
    obj.select_set(True)
    vl.objects.active = obj


def test_next_most_uncertain_visits_in_order(lp, tmp_path):
    _, scene, bio, review = _setup(tmp_path)
    expected = sorted(((-float(np.mean(list(i.uncertainty.values()))), f, i.track_id)
                       for f in range(5) for i in make_instances(f)))
    visited = []
    for _ in range(len(expected)):
        assert bpy.ops.lapose.next_uncertain() == {"FINISHED"}
        item = scene.lapose.items[scene.lapose.active_index]
        active = bpy.context.view_layer.objects.active
        assert scene.frame_current == item.frame and int(active[bio.TRACK_KEY]) == item.track_id
        assert active.select_get()
        visited.append((item.frame, item.track_id))
    assert visited == [(f, t) for _, f, t in expected]
    # Verified instances are skipped: verify the first three, start again.
    for f, t in visited[:3]:
        review.mark(scene, t, f, verified=True)
    scene.lapose.review_started = False
    bpy.ops.lapose.next_uncertain()
    item = scene.lapose.items[scene.lapose.active_index]
    assert (item.frame, item.track_id) == visited[3]


def test_nudge_flags_and_undo(lp, tmp_path):
    _, scene, bio, review = _setup(tmp_path)
    laptop = bio.proxies(scene)[2]
    _select(scene, laptop)
    scene.frame_set(2)
    cam = bio.lapose_camera(scene)
    R0, t0, s0 = bio.current_pose(laptop, cam, 2)
    bpy.ops.ed.undo_push(message="before nudge")
    assert bpy.ops.lapose.nudge(mode="TRANSLATE", axis="Z", direction=1, coarse=True) == {"FINISHED"}
    assert bpy.ops.lapose.nudge(mode="ROTATE", axis="X", direction=-1) == {"FINISHED"}
    R1, t1, s1 = bio.current_pose(laptop, cam, 2)
    np.testing.assert_allclose(t1 - t0, [0, 0, 0.01], atol=1e-6)
    assert abs(geodesic_angle_deg(R0, R1) - 1.0) < 1e-3
    np.testing.assert_allclose(s1, s0, atol=1e-6)
    assert review.find_item(scene, 2, 2)[1].corrected
    # Other frames are untouched.
    inst3 = [i for i in make_instances(3) if i.track_id == 2][0]
    np.testing.assert_allclose(bio.current_pose(laptop, cam, 3)[1], inst3.t, atol=1e-6)
    # Operators called from Python do not push undo steps themselves (the UI does, they are
    # flagged UNDO); push the step here as the UI would, then undo it.
    bpy.ops.ed.undo_push(message="after nudges")
    bpy.ops.ed.undo()
    scene = bpy.context.scene
    laptop = bio.proxies(scene)[2]
    np.testing.assert_allclose(bio.current_pose(laptop, bio.lapose_camera(scene), 2)[1], t0, atol=1e-6)
    assert not review.find_item(scene, 2, 2)[1].corrected


def test_symmetric_lock(lp, tmp_path):
    path, scene, bio, review = _setup(tmp_path)
    bottle, mug = bio.proxies(scene)[0], bio.proxies(scene)[1]
    cam = bio.lapose_camera(scene)
    scene.frame_set(1)
    _select(scene, bottle)
    R0, t0, _ = bio.current_pose(bottle, cam, 1)
    assert bpy.ops.lapose.nudge(mode="ROTATE", axis="Y", direction=1, coarse=True) == {"CANCELLED"}
    np.testing.assert_allclose(bio.current_pose(bottle, cam, 1)[0], R0, atol=1e-6)
    _select(scene, mug)   # handle visible: not symmetric, the same nudge rotates
    Rm0 = bio.current_pose(mug, cam, 1)[0]
    assert bpy.ops.lapose.nudge(mode="ROTATE", axis="Y", direction=1, coarse=True) == {"FINISHED"}
    assert abs(geodesic_angle_deg(Rm0, bio.current_pose(mug, cam, 1)[0]) - 15.0) < 1e-3
    # A mug whose handle is hidden in a frame is symmetric in that frame only.
    data = bio.frames_data(mug)
    data[2]["orig"]["handle_visible"] = False
    bio.store_frames_data(mug, data)
    scene.frame_set(2)
    assert bpy.ops.lapose.nudge(mode="ROTATE", axis="Y", direction=1) == {"CANCELLED"}
    scene.frame_set(3)
    assert bpy.ops.lapose.nudge(mode="ROTATE", axis="Y", direction=1) == {"FINISHED"}
    scene.frame_set(1)
    # A gizmo-style twist about the bottle's own y axis is ignored on export ...
    review.set_pose(scene, bottle, 1, R0 @ rot_y(33.0), t0, bio.current_pose(bottle, cam, 1)[2])
    # ... while a tilt of its axis is kept.
    review.set_pose(scene, bottle, 2, *(lambda R, t, s: (R @ rot_y(10.0) @ np.asarray(
        [[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]]), t, s))(
        *bio.current_pose(bottle, cam, 2)))
    out = tmp_path / "sym.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(out)) == {"FINISHED"}
    recs = {r["frame"]: {i["track_id"]: i for i in r["instances"]} for r in jsonl(out)}
    src = {r["frame"]: {i["track_id"]: i for i in r["instances"]} for r in jsonl(path)}
    assert recs[1][0] == src[1][0]                                  # twist only: unchanged, exact
    R2 = np.asarray(recs[2][0]["R"])
    R2_orig = np.asarray(src[2][0]["R"])
    assert recs[2][0]["corrected"] and recs[2][0]["source"] == "human"
    # The exported y axis is the edited one; the twist about it is the original's.
    edited = R2_orig @ rot_y(10.0) @ np.asarray([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)],
                                                 [0, np.sin(0.1), np.cos(0.1)]])
    np.testing.assert_allclose(R2[:, 1], edited[:, 1], atol=1e-5)
    assert geodesic_angle_deg(R2, R2_orig) < geodesic_angle_deg(edited, R2_orig)


def test_metric_scale_rescales_track(lp, tmp_path):
    _, scene, bio, review = _setup(tmp_path)
    mug = bio.proxies(scene)[1]
    _select(scene, mug)
    cam = bio.lapose_camera(scene)
    before = {f: bio.current_pose(mug, cam, f) for f in range(4)}
    d_old = bio.frames_data(mug)[0]["d"]
    assert bpy.ops.lapose.set_track_size(size=0.095, dimension="Y") == {"FINISHED"}
    data = bio.frames_data(mug)
    d_new = data[0]["d"]
    ratio = d_new / d_old
    for f in range(4):
        R, t, size = bio.current_pose(mug, cam, f)
        np.testing.assert_allclose(size[1], 0.095, rtol=1e-6)
        np.testing.assert_allclose(t, before[f][1] * ratio, rtol=1e-6)
        np.testing.assert_allclose(size, before[f][2] * ratio, rtol=1e-6)
        np.testing.assert_allclose(R, before[f][0], atol=1e-6)
        assert data[f]["d"] == d_new and review.find_item(scene, 1, f)[1].corrected
    # The bottle track is untouched.
    bottle_inst = make_instances(0)[0]
    np.testing.assert_allclose(bio.current_pose(bio.proxies(scene)[0], cam, 0)[1], bottle_inst.t, atol=1e-6)
    # Export keeps t = d·t_norm, size = d·s_norm with the new d; t_norm is unchanged.
    out = tmp_path / "scaled.jsonl"
    bpy.ops.lapose.export_poses(filepath=str(out))
    for rec in P.read_poses(out):
        inst = rec.instance(1)
        if inst is not None:
            orig = [i for i in make_instances(rec.frame) if i.track_id == 1][0]
            assert inst.d == pytest.approx(d_new)
            np.testing.assert_allclose(inst.t_norm, orig.t_norm, rtol=1e-5)
            np.testing.assert_allclose(inst.s_norm, orig.s_norm, rtol=1e-5)


def test_copy_pose_to_neighbours(lp, tmp_path):
    _, scene, bio, review = _setup(tmp_path)
    bottle = bio.proxies(scene)[0]
    _select(scene, bottle)
    scene.frame_set(2)
    cam = bio.lapose_camera(scene)
    R2, t2, s2 = bio.current_pose(bottle, cam, 2)
    t4 = bio.current_pose(bottle, cam, 4)[1]
    assert bpy.ops.lapose.copy_pose(before=1, after=1) == {"FINISHED"}
    for f in (1, 3):
        R, t, s = bio.current_pose(bottle, cam, f)
        np.testing.assert_allclose(R, R2, atol=1e-6)
        np.testing.assert_allclose(t, t2, atol=1e-6)
        assert review.find_item(scene, 0, f)[1].corrected
    np.testing.assert_allclose(bio.current_pose(bottle, cam, 4)[1], t4, atol=1e-7)
    assert not review.find_item(scene, 0, 0)[1].corrected


def test_edit_export_reimport_round_trip(lp, tmp_path):
    path, scene, bio, review = _setup(tmp_path)
    cam = bio.lapose_camera(scene)
    laptop, mug = bio.proxies(scene)[2], bio.proxies(scene)[1]
    scene.frame_set(3)
    _select(scene, laptop)
    bpy.ops.lapose.nudge(mode="TRANSLATE", axis="X", direction=-1)
    bpy.ops.lapose.nudge(mode="ROTATE", axis="Z", direction=1, coarse=True)
    bpy.ops.lapose.set_flag(flag="VERIFIED", action="SET")
    # A gizmo edit (scale + move), kept with "Key corrected pose".
    scene.frame_set(1)
    _select(scene, mug)
    mug.location.z += 0.02
    mug.scale *= 1.1
    assert bpy.ops.lapose.key_pose() == {"FINISHED"}
    # The input file is never overwritten.
    with pytest.raises(RuntimeError, match="refusing to overwrite"):
        bpy.ops.lapose.export_poses(filepath=path)
    out = tmp_path / "out" / "corrected.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(out)) == {"FINISHED"}
    with pytest.raises(RuntimeError, match="exists"):
        bpy.ops.lapose.export_poses(filepath=str(out))
    exported = P.read_poses(out)
    for line in jsonl(out):
        P.validate_with_jsonschema(line)
    src = {f.frame: f for f in P.read_poses(path)}
    scene_poses = {}
    for rec in exported:
        assert rec.image_path(out) == src[rec.frame].image_path(path)    # provenance: same image
        for inst in rec.instances:
            orig = src[rec.frame].instance(inst.track_id)
            edited = (rec.frame, inst.track_id) in {(3, 2), (1, 1)}
            assert inst.corrected == edited and (inst.source == "human") == (edited or inst.verified)
            assert inst.model == orig.model and inst.uncertainty == orig.uncertainty
            if not edited:
                assert inst.to_json() | {"verified": False, "source": "model"} == orig.to_json()
            obj = bio.proxies(scene)[inst.track_id]
            scene_poses[(rec.frame, inst.track_id)] = bio.current_pose(obj, cam, rec.frame)
            R, t, size = scene_poses[(rec.frame, inst.track_id)]
            np.testing.assert_allclose(inst.R, R, atol=1e-6)
            np.testing.assert_allclose(inst.t, t, atol=1e-6)
            np.testing.assert_allclose(inst.size, size, atol=1e-6)
    assert exported[3].instance(2).verified
    np.testing.assert_allclose(exported[1].instance(1).size, src[1].instance(1).size * 1.1, rtol=1e-6)
    # Re-import the export: every pose is preserved to 1e-6, and exporting again changes nothing.
    assert bpy.ops.import_scene.lapose_poses(filepath=str(out)) == {"FINISHED"}
    scene = bpy.context.scene
    cam = bio.lapose_camera(scene)
    for rec in exported:
        for inst in rec.instances:
            R, t, size = bio.current_pose(bio.proxies(scene)[inst.track_id], cam, rec.frame)
            np.testing.assert_allclose(R, inst.R, atol=1e-6)
            np.testing.assert_allclose(t, inst.t, atol=1e-6)
            np.testing.assert_allclose(size, inst.size, atol=1e-6)
    again = tmp_path / "again.jsonl"
    bpy.ops.lapose.export_poses(filepath=str(again))
    assert [r["instances"] for r in jsonl(again)] == [r["instances"] for r in jsonl(out)]
