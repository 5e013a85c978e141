"""Training-sample export: NOCS layout written from Blender, consistent NOCS / depth / pose / mask."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import consistency, submodule, write_sequence  # noqa: E402
from lapose.categories import category  # noqa: E402
from lapose.formats import nocs_dataset as layout  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import mask_to_bbox  # noqa: E402

pytestmark = [pytest.mark.blender]


def test_training_export_is_consistent(lp, tmp_path):
    path = write_sequence(tmp_path / "seq", n_frames=3)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    scene = bpy.context.scene
    # Review frames 0 and 2 completely, frame 1 only partly (so it is not exported).
    for item in scene.lapose.items:
        if item.frame != 1 or item.track_id == 0:
            item.verified = True
    root = tmp_path / "dataset"
    assert bpy.ops.lapose.export_training(directory=str(root)) == {"FINISHED"}
    prefixes = layout.read_list(layout.list_file(root, "train"))
    assert prefixes == ["train/seq/000000", "train/seq/000002"]
    intr = layout.read_camera(root)
    poses = {f.frame: f for f in P.read_poses(path)}
    np.testing.assert_allclose(intr.K, poses[0].K)
    for prefix, frame in zip(prefixes, (0, 2)):
        sample = layout.load_image(root / prefix)
        label = sample.label
        insts = poses[frame].instances
        assert sample.color.shape == (intr.height, intr.width, 3)
        import cv2
        footage = cv2.imread(str(poses[frame].image_path(path)))[..., ::-1]
        np.testing.assert_array_equal(sample.color, footage)
        assert label["class_ids"] == [category(i.category).class_id for i in insts]
        np.testing.assert_allclose(label["rotations"], [i.R for i in insts], atol=1e-6)
        np.testing.assert_allclose(label["translations"], [i.t for i in insts], atol=1e-6)
        # Unit-diagonal NOCS: the label scale is d·‖s_norm‖ = ‖size‖, the label size s_norm/‖s_norm‖.
        np.testing.assert_allclose(label["scales"], [np.linalg.norm(i.size) for i in insts], rtol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(label["size"], axis=1), 1.0, rtol=1e-6)
        for k, inst_id in enumerate(label["instance_ids"]):
            np.testing.assert_array_equal(label["bboxes"][k], mask_to_bbox(sample.instance_mask(inst_id)))
        residuals = consistency(sample, intr.K)
        print(frame, residuals)
        for inst_id, (pixels, p95) in residuals.items():
            assert pixels > 20
            # 8-bit NOCS quantisation (1/255 of the diagonal d ≈ 1 mm here) + 1 mm depth rounding.
            assert p95 < 0.004, (frame, inst_id, pixels, p95)
    # A second export appends to the list rather than losing it.
    for item in scene.lapose.items:
        item.verified = True
    bpy.ops.lapose.export_training(directory=str(root))
    assert layout.read_list(layout.list_file(root, "train")) == [f"train/seq/{f:06d}" for f in range(3)]
    # Object models as the generator writes them; mugs get an identity mug_meta entry.
    import pickle
    with open(root / "obj_models" / "synth_train.pkl", "rb") as fh:
        models = pickle.load(fh)
    assert sorted(models) == sorted({m for p in layout.read_list(layout.list_file(root, "train"))
                                     for m in layout.load_image(root / p).label["model_list"]})
    assert all(v.shape == (1024, 3) and np.abs(v).max() <= 0.5 + 1e-6 for v in models.values())
    mug = [m for m in models if m.startswith("mug") or m.endswith("mug")]
    assert mug and all(np.all(layout.read_mug_meta(layout.mug_meta_path(root))[m][0] == 0) for m in mug)
    # Another sequence with other intrinsics cannot go into the same root.
    from lapose.geometry import Intrinsics
    other = write_sequence(tmp_path / "seq2", n_frames=1, K=Intrinsics(90.0, 90.0, 40.0, 30.0, 96, 72))
    bpy.ops.import_scene.lapose_poses(filepath=other)
    for item in bpy.context.scene.lapose.items:
        item.verified = True
    with pytest.raises(RuntimeError, match="other intrinsics"):
        bpy.ops.lapose.export_training(directory=str(root))


@pytest.mark.parametrize("name", ["../elsewhere", "a/b", "..", "seq name"])
def test_a_sequence_name_that_is_not_one_folder_is_refused(lp, tmp_path, name):
    path = write_sequence(tmp_path / "seq", n_frames=1)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    for item in bpy.context.scene.lapose.items:
        item.verified = True
    scenes = set(bpy.data.scenes.keys())
    root = tmp_path / "dataset"
    with pytest.raises(RuntimeError, match="sequence must be one folder name"):
        bpy.ops.lapose.export_training(directory=str(root), sequence=name)
    assert not root.exists() and not (tmp_path / "elsewhere").exists()
    assert set(bpy.data.scenes.keys()) == scenes   # no render scene left behind
    assert bpy.ops.lapose.export_training(directory=str(root), sequence="take_2.v1") == {"FINISHED"}
    assert layout.read_list(layout.list_file(root, "train")) == ["train/take_2.v1/000000"]
    assert set(bpy.data.scenes.keys()) == scenes


def _rect(h, w, y1, x1, y2, x2):
    m = np.zeros((h, w), bool)
    m[y1:y2, x1:x2] = True
    return m


def test_the_runs_own_masks_label_the_objects(lp, tmp_path):
    """masks: RUN — the mask the network saw replaces the proxy silhouette where it fits the detection box;
    the NOCS map is the proxy's where they overlap and carried over the rest; other objects keep theirs."""
    from lapose.formats import instance_masks
    path = write_sequence(tmp_path / "seq", n_frames=2)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    for item in bpy.context.scene.lapose.items:
        item.verified = True
    proxy_root, run_root = tmp_path / "proxy", tmp_path / "run"
    assert bpy.ops.lapose.export_training(directory=str(proxy_root), masks="PROXY") == {"FINISHED"}
    frame0 = layout.load_image(proxy_root / "train/seq/000000")
    h, w = frame0.mask.shape
    ids0 = dict(zip(frame0.label["class_ids"], frame0.label["instance_ids"]))
    mug_id, bottle_id = ids0[category("mug").class_id], ids0[category("bottle").class_id]
    proxy_mug = frame0.instance_mask(mug_id)
    # The mug's (track 1) run mask in frame 0: its proxy silhouette grown by 3 pixels (the object is
    # fatter than the proxy), and its detection box that mask's; the laptop's (track 2) run mask in
    # frame 1 lies away from its detection box ([1, 2, 30, 40] for every test instance): not used.
    import cv2
    mug_mask = cv2.dilate(proxy_mug.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    records = P.read_poses(path)
    records[0].instance(1).bbox = mask_to_bbox(mug_mask).astype(np.float64)
    P.write_poses(path, records)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    for item in bpy.context.scene.lapose.items:
        item.verified = True
    instance_masks.write_frame_masks(tmp_path / "seq", 0, {1: mug_mask}, {1: 0.8})
    instance_masks.write_frame_masks(tmp_path / "seq", 1, {2: _rect(h, w, 40, 50, 70, 90)}, {2: 0.8})
    counts: dict = {}
    written = submodule("export").export_training(bpy.context.scene, str(run_root), masks="run", report=counts)
    assert written == ["train/seq/000000", "train/seq/000001"]

    run0 = layout.load_image(run_root / "train/seq/000000")
    np.testing.assert_array_equal(run0.instance_mask(mug_id), mug_mask)
    row = list(run0.label["instance_ids"]).index(mug_id)
    np.testing.assert_array_equal(run0.label["bboxes"][row], mask_to_bbox(mug_mask))
    both = proxy_mug & mug_mask
    assert both.any() and (mug_mask & ~proxy_mug).any()
    np.testing.assert_allclose(run0.coord[both], frame0.coord[both], atol=1e-6)          # the proxy's NOCS
    carried = run0.coord[mug_mask & ~proxy_mug]
    lo, hi = frame0.coord[proxy_mug].min(axis=0), frame0.coord[proxy_mug].max(axis=0)
    assert np.all(carried >= lo - 1e-6) and np.all(carried <= hi + 1e-6)                # ... carried over the rest
    np.testing.assert_array_equal(run0.instance_mask(bottle_id), frame0.instance_mask(bottle_id) & ~mug_mask)
    # Frame 1: the laptop's run mask misses its detection box, the others have none: proxy silhouettes.
    run1, proxy1 = layout.load_image(run_root / "train/seq/000001"), layout.load_image(proxy_root / "train/seq/000001")
    np.testing.assert_array_equal(run1.mask, proxy1.mask)
    expected_proxy = int((run0.instance_mask(bottle_id)).any()) + len(proxy1.label["instance_ids"])
    assert counts == {"run_masks": 1, "proxy_masks": expected_proxy}


def test_a_damaged_run_mask_is_refused_before_anything_is_written(lp, tmp_path):
    path = write_sequence(tmp_path / "seq", n_frames=2)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    for item in bpy.context.scene.lapose.items:
        item.verified = True
    (tmp_path / "seq" / "masks").mkdir()
    (tmp_path / "seq" / "masks" / "000001.png").write_bytes(b"not a png")
    root = tmp_path / "dataset"
    with pytest.raises(RuntimeError, match=r"masks/000001.png: not a PNG file.*masks: proxy"):
        bpy.ops.lapose.export_training(directory=str(root), masks="RUN")
    assert not root.exists()
    with pytest.raises(ValueError, match="masks must be one of run, proxy"):
        submodule("export").export_training(bpy.context.scene, str(root), masks="silhouette")
    assert not root.exists()
