"""Training-sample export: NOCS layout written from Blender, consistent NOCS / depth / pose / mask."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import consistency, write_sequence  # noqa: E402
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
