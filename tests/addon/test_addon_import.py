"""Import: camera reproduces K, footage background + compositor, proxies keyframed, re-import in place."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import jsonl, make_instances, submodule, write_sequence  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import Intrinsics, K_from_blender_camera, BlenderCameraParams, project  # noqa: E402

pytestmark = pytest.mark.blender

INTRINSICS = [
    Intrinsics(577.5, 577.5, 300.0, 250.0, 640, 480),          # off-centre principal point
    Intrinsics(600.0, 550.0, 330.2, 228.7, 640, 480),          # fx != fy, off-centre
    Intrinsics(500.0, 530.0, 170.4, 335.9, 360, 640),          # portrait, fx != fy
    Intrinsics(590.0, 610.0, 130.0, 120.0, 256, 256),          # square frame, fy > fx
]


def blender_project(scene, cam_obj, points_world):
    """Pixels (OpenCV convention) of world points through Blender's own camera matrices."""
    r = scene.render
    depsgraph = bpy.context.evaluated_depsgraph_get()
    proj = np.array(cam_obj.calc_matrix_camera(depsgraph, x=r.resolution_x, y=r.resolution_y,
                                               scale_x=r.pixel_aspect_x, scale_y=r.pixel_aspect_y))
    view = np.array(cam_obj.matrix_world.inverted())
    hom = np.c_[points_world, np.ones(len(points_world))] @ (proj @ view).T
    ndc = hom[:, :2] / hom[:, 3:4]
    u = (ndc[:, 0] + 1) / 2 * r.resolution_x - 0.5
    v = (1 - ndc[:, 1]) / 2 * r.resolution_y - 0.5
    return np.stack([u, v], 1)


@pytest.mark.parametrize("intr", INTRINSICS, ids=["offcentre", "fx!=fy", "portrait", "square"])
def test_camera_reproduces_K(lp, tmp_path, intr):
    path = write_sequence(tmp_path, n_frames=2, K=intr, footage=False)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    scene = bpy.context.scene
    bio = submodule("blender_io")
    cam_obj = bio.lapose_camera(scene)
    assert scene.camera == cam_obj
    assert (scene.render.resolution_x, scene.render.resolution_y) == (intr.width, intr.height)
    rng = np.random.default_rng(1)
    X_cv = np.c_[rng.uniform(-0.4, 0.4, 200), rng.uniform(-0.3, 0.3, 200), rng.uniform(0.5, 3.0, 200)]
    T = bio.camera_T_world_cv(cam_obj)
    X_world = X_cv @ T[:3, :3].T + T[:3, 3]
    err = np.abs(blender_project(scene, cam_obj, X_world) - project(X_cv, intr.K)).max()
    print(f"max reprojection error {err:.2e} px")
    assert err < 1e-3, err
    # The RNA values read back give K again.
    c, r = cam_obj.data, scene.render
    params = BlenderCameraParams(c.lens, c.sensor_fit, c.sensor_width if c.sensor_fit == "HORIZONTAL" else c.sensor_height,
                                 c.shift_x, c.shift_y, r.pixel_aspect_x, r.pixel_aspect_y, r.resolution_x, r.resolution_y)
    np.testing.assert_allclose(K_from_blender_camera(params).K, intr.K, atol=1e-3)


def test_import_builds_scene(lp, tmp_path):
    path = write_sequence(tmp_path, n_frames=5)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    scene = bpy.context.scene
    bio = submodule("blender_io")
    cam = bio.lapose_camera(scene)
    # Footage: an image sequence on the camera background (Crop) mapped frame by frame, and in the compositor.
    bg = cam.data.background_images[0]
    assert bg.image.source == "SEQUENCE" and bg.frame_method == "CROP" and cam.data.show_background_images
    for f in range(5):
        scene.frame_set(f)
        assert bg.image.filepath_from_user(image_user=bg.image_user).endswith(f"frames/{f:06d}.png")
    tree = scene.compositing_node_group
    plate = tree.nodes["LaPose Footage"]
    assert plate.image == bg.image and plate.frame_start == 0 and plate.frame_offset == -1
    assert {n.bl_idname for n in tree.nodes} >= {"CompositorNodeRLayers", "CompositorNodeAlphaOver", "NodeGroupOutput"}
    # Proxies: one per track, in category collections, keyed on their frames, hidden elsewhere.
    proxies = bio.proxies(scene)
    assert sorted(proxies) == [0, 1, 2]
    root = bio.find_root(scene)
    assert sorted(c.name for c in root.children) == ["LaPose bottle", "LaPose laptop", "LaPose mug"]
    assert proxies[1].users_collection[0].name == "LaPose mug"
    T = bio.camera_T_world_cv(cam)
    for f in range(5):
        scene.frame_set(f)
        for inst in make_instances(f):
            obj = proxies[inst.track_id]
            extent = np.asarray(obj.data[bio.EXTENT_KEY])
            expected = T @ inst.T @ np.diag([*(inst.size / extent), 1.0])
            np.testing.assert_allclose(np.array(obj.matrix_world), expected, atol=2e-6)
            assert not obj.hide_render
        present = {i.track_id for i in make_instances(f)}
        for track, obj in proxies.items():
            assert obj.hide_render == (track not in present)
    keyed = sorted({int(k.co[0]) for fc in bio.action_fcurves(proxies[1]) if fc.data_path == "location"
                    for k in fc.keyframe_points})
    assert keyed == [0, 1, 2, 3]
    assert len(scene.lapose.items) == sum(len(make_instances(f)) for f in range(5))
    assert scene.tool_settings.use_keyframe_insert_auto   # gizmo edits are keyed on their frame


def test_reimport_updates_in_place(lp, tmp_path):
    path = write_sequence(tmp_path, n_frames=5)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    scene = bpy.context.scene
    bio = submodule("blender_io")
    before = {k: o.name for k, o in bio.proxies(scene).items()}
    counts = (len(bpy.data.objects), len(bpy.data.cameras), len(bpy.data.images), len(bpy.data.collections),
              len(bpy.data.meshes), len(bpy.data.materials))
    # Change one pose, drop the laptop track, import again.
    records = jsonl(path)
    for rec in records:
        rec["instances"] = [i for i in rec["instances"] if i["track_id"] != 2]
    inst = P.PoseInstance.from_json(records[2]["instances"][0])
    records[2]["instances"][0] = inst.with_scale(inst.d * 1.5).to_json()
    P.write_poses(path, records)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    after = bio.proxies(scene)
    assert sorted(after) == [0, 1] and {k: before[k] for k in after} == {k: o.name for k, o in after.items()}
    assert len(bpy.data.cameras) == counts[1] and len(bpy.data.images) == counts[2]
    assert len(bpy.data.objects) == counts[0] - 1 and len(bpy.data.meshes) <= counts[4]
    assert sorted(c.name for c in bio.find_root(scene).children) == ["LaPose bottle", "LaPose mug"]
    assert len(scene.lapose.items) == sum(len(r["instances"]) for r in records)
    R, t, size = bio.current_pose(after[0], bio.lapose_camera(scene), 2)
    np.testing.assert_allclose(t, inst.t * 1.5, atol=1e-6)


def test_bad_file_reports_error(lp, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"frame": 0}\n')
    with pytest.raises(RuntimeError, match="missing required field"):
        bpy.ops.import_scene.lapose_poses(filepath=str(bad))
    assert submodule("blender_io").find_root(bpy.context.scene) is None


def test_refused_reimport_leaves_the_scene_as_it_was(lp, tmp_path):
    """A file refused on its content (a track that changes category) changes nothing in the scene."""
    path = write_sequence(tmp_path, n_frames=3)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    scene = bpy.context.scene
    bio = submodule("blender_io")
    root = bio.find_root(scene)
    state = (root["lapose_source"], root["lapose_records"], scene.frame_start, scene.frame_end,
             len(bpy.data.objects), len(bpy.data.images), len(scene.lapose.items))
    bad_dir = tmp_path / "other"
    bad_dir.mkdir()
    records = jsonl(path)
    records[1]["instances"][0]["category"] = "can" if records[1]["instances"][0]["category"] != "can" else "mug"
    for rec in records:
        rec["frame"] += 10
    bad = bad_dir / "poses.jsonl"
    P.write_poses(str(bad), records)
    with pytest.raises(RuntimeError, match="changes category between frames"):
        bpy.ops.import_scene.lapose_poses(filepath=str(bad))
    root = bio.find_root(scene)
    assert (root["lapose_source"], root["lapose_records"], scene.frame_start, scene.frame_end,
            len(bpy.data.objects), len(bpy.data.images), len(scene.lapose.items)) == state


def test_import_works_in_edit_mode(lp, tmp_path):
    """Built with bpy.data: importing while another object is in Edit Mode works (no mode switch)."""
    mesh = bpy.data.meshes.new("user mesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("user object", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.context.mode == "EDIT_MESH"
    path = write_sequence(tmp_path, n_frames=2, footage=False)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    assert bpy.context.mode == "EDIT_MESH"
    assert len(submodule("blender_io").proxies(bpy.context.scene)) == 3
