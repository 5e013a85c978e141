"""Round trips and edge cases of the NOCS per-image layout (lapose.formats.nocs_dataset)."""
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from lapose.formats import nocs_dataset as nd
from lapose.geometry.camera import REAL275, Intrinsics
from lapose.geometry.rotation import rot_y


def _label(n=2):
    rng = np.random.default_rng(0)
    R = np.stack([rot_y(30.0 * k) for k in range(n)])
    return nd.make_label([1, 6][:n], [1, 2][:n], ["bottle_a", "mug_b"][:n], [[1, 2, 30, 40], [5, 6, 50, 60]][:n],
                         rng.uniform(0.1, 0.3, n), R, rng.normal(0, 0.3, (n, 3)), [1, 0][:n],
                         rng.uniform(0.2, 0.8, (n, 3)))


def test_module_imports_no_cv2_at_import_time():
    code = "import sys, lapose.formats.nocs_dataset; print('cv2' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_label_fields_dtypes_and_poses(tmp_path):
    label = _label()
    path = tmp_path / "0000_label.pkl"
    nd.write_label(path, label)
    back = nd.read_label(path)
    assert set(nd.TRAIN_LABEL_FIELDS + nd.TEST_LABEL_FIELDS) <= set(back)
    assert back["bboxes"].dtype == np.int32 and back["scales"].dtype == np.float32
    assert back["rotations"].shape == (2, 3, 3) and back["translations"].shape == (2, 3)
    sRT = back["poses"][1]
    np.testing.assert_allclose(sRT[:3, :3], back["scales"][1] * back["rotations"][1], rtol=1e-6)
    np.testing.assert_allclose(sRT[:3, 3], back["translations"][1])
    assert list(back["handle_visibility"]) == [1, 0]


def test_label_bytes_are_deterministic():
    assert nd.label_bytes(_label()) == nd.label_bytes(_label())


def test_label_with_inconsistent_lengths_is_rejected(tmp_path):
    label = _label()
    label["model_list"] = ["only_one"]
    with pytest.raises(nd.NocsFormatError, match="model_list"):
        nd.write_label(tmp_path / "x_label.pkl", label)
    with open(tmp_path / "bad_label.pkl", "wb") as handle:
        pickle.dump({"class_ids": [1]}, handle)
    with pytest.raises(nd.NocsFormatError, match="missing field"):
        nd.read_label(tmp_path / "bad_label.pkl")


def test_empty_label_round_trip(tmp_path):
    label = nd.make_label([], [], [], np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    nd.write_label(tmp_path / "e_label.pkl", label)
    assert nd.read_label(tmp_path / "e_label.pkl")["class_ids"] == []


def test_meta_real_and_camera_forms(tmp_path):
    rows = [nd.MetaRow(1, 3, "camera_x"), nd.MetaRow(2, 0, "distractor_0_box")]
    nd.write_meta(tmp_path / "a_meta.txt", rows)
    assert (tmp_path / "a_meta.txt").read_text() == "1 3 camera_x\n2 0 distractor_0_box\n"
    assert nd.read_meta(tmp_path / "a_meta.txt") == rows
    (tmp_path / "c_meta.txt").write_text("1 6 03797390 b9be7cfe\n\n2 1 02876657 abc\n")
    camera_rows = nd.read_meta(tmp_path / "c_meta.txt")
    assert camera_rows[0] == nd.MetaRow(1, 6, "b9be7cfe", synset="03797390") and camera_rows[1].model_name == "abc"
    (tmp_path / "bad_meta.txt").write_text("1 x mug\n")
    with pytest.raises(nd.NocsFormatError, match="bad_meta.txt:1"):
        nd.read_meta(tmp_path / "bad_meta.txt")
    with pytest.raises(ValueError, match="255"):
        nd.write_meta(tmp_path / "b_meta.txt", [nd.MetaRow(255, 1, "m")])


def test_list_and_camera_files(tmp_path):
    nd.write_list(nd.list_file(tmp_path, "train"), ["train/00000/0000", "train/00000/0001"])
    assert nd.read_list(tmp_path / "train_list.txt") == ["train/00000/0000", "train/00000/0001"]
    nd.write_camera(tmp_path, REAL275)
    assert nd.read_camera(tmp_path) == REAL275
    assert nd.read_camera(tmp_path / "camera.json").K[0, 0] == pytest.approx(591.0125)
    (tmp_path / "bad.json").write_text('{"K": [[1,0,0],[0,1,0],[0,0,1]]}')
    with pytest.raises(nd.NocsFormatError, match="width"):
        nd.read_camera(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="val_list"):
        nd.dataset_prefixes(tmp_path, "val")


def test_images_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    prefix = str(tmp_path / "sub" / "0000")
    files = nd.image_files(prefix)
    rgb = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    nd.write_color(files["color"], rgb)
    np.testing.assert_array_equal(nd.read_color(files["color"]), rgb)

    nocs = rng.uniform(-0.5, 0.5, (12, 16, 3))
    mask = np.full((12, 16), nd.BACKGROUND_ID, np.uint8)
    mask[2:8, 3:9] = 4
    nd.write_coord(files["coord"], nocs, mask != nd.BACKGROUND_ID)
    nd.write_mask(files["mask"], mask)
    decoded = nd.read_coord(files["coord"])
    inside = mask == 4
    assert np.abs(decoded[inside] - nocs[inside]).max() <= 0.5 / 255 + 1e-9
    assert (nd.read_coord_rgb(files["coord"])[~inside] == 0).all()
    np.testing.assert_array_equal(nd.read_mask(files["mask"]), mask)

    depth = rng.uniform(0.3, 2.0, (12, 16))
    depth[0, 0] = 0.0
    depth[0, 1] = np.inf
    nd.write_depth(files["depth"], depth)
    back = nd.read_depth(files["depth"])
    assert back[0, 0] == 0 and back[0, 1] == 0
    assert np.abs(back[1:] - depth[1:]).max() <= 0.0005 + 1e-12
    nd.write_meta(files["meta"], [nd.MetaRow(4, 2, "bowl_x")])
    image = nd.load_image(prefix)
    assert image.label is None and image.instance_mask(4).sum() == 36
    assert not [f for f in os.listdir(tmp_path / "sub") if f.startswith(".tmp-")]


def test_three_channel_mask_and_camera_depth_encoding(tmp_path):
    import cv2

    mask3 = np.zeros((4, 5, 3), np.uint8)
    mask3[..., 2] = 7
    mask3[0, 0, 2] = 255
    cv2.imwrite(str(tmp_path / "m_mask.png"), mask3)
    assert nd.read_mask(tmp_path / "m_mask.png")[1, 1] == 7
    depth_mm = np.array([[1234, 32001]], dtype=np.int64)
    encoded = np.zeros((1, 2, 3), np.uint8)
    encoded[..., 1] = depth_mm // 256
    encoded[..., 2] = depth_mm % 256
    cv2.imwrite(str(tmp_path / "c_depth.png"), encoded)
    np.testing.assert_allclose(nd.read_depth(tmp_path / "c_depth.png"), [[1.234, 0.0]])


def test_depth_out_of_range_is_an_error():
    with pytest.raises(ValueError, match="uint16"):
        nd.depth_to_mm(np.array([[70.0]]))


def test_mug_recentring_keeps_camera_points():
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.4, 0.4, (50, 3))
    R, t, s = rot_y(40.0), np.array([0.1, -0.05, 0.8]), 0.2
    T0, s0 = np.array([0.06, 0.0, 0.0]), 1.3
    X = s * x @ R.T + t
    x_new = nd.recentre_mug_nocs(x, T0, s0)
    t_new, s_new = nd.recentre_mug_pose(R, t, s, T0, s0)
    np.testing.assert_allclose(s_new * x_new @ R.T + t_new, X, atol=1e-12)


def test_mug_meta_round_trip(tmp_path):
    path = nd.mug_meta_path(tmp_path)
    assert nd.read_mug_meta(path) == {}
    nd.write_mug_meta(path, {"mug_a": (np.array([0.1, 0, 0]), 0.9)})
    T0, s0 = nd.read_mug_meta(path)["mug_a"]
    np.testing.assert_allclose(T0, [0.1, 0, 0]) and s0 == pytest.approx(0.9)


def test_intrinsics_from_camera_json_keep_non_square_pixels(tmp_path):
    intr = Intrinsics(300.0, 280.0, 80.5, 60.25, 160, 120)
    nd.write_camera(tmp_path, intr)
    assert nd.read_camera(tmp_path) == intr
