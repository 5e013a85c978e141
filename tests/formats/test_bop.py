"""lapose.formats.bop: BOP camera files and the BOP'19 results CSV (no Blender, no model)."""
import json

import numpy as np
import pytest

from lapose.formats import bop


def test_bop_csv_round_trip(tmp_path, pose_frame):
    fp = pose_frame()
    bop.write_bop_csv(tmp_path, [fp], {0: 42}, scene_id=3, times={0: 0.5})
    rows = bop.read_bop_csv(tmp_path / "bop_results.csv")
    assert len(rows) == 2 and rows[0]["scene_id"] == 3 and rows[0]["im_id"] == 42 and rows[0]["obj_id"] == 1
    assert np.allclose(rows[1]["R"], fp.instances[1].R) and np.allclose(rows[1]["t"], fp.instances[1].t * 1000)
    assert np.allclose(rows[1]["size"], [80, 200, 80]) and rows[1]["track_id"] == 2 and rows[1]["obj_id"] == 6
    std_lines = (tmp_path / "bop_results_bop19.csv").read_text().strip().splitlines()
    assert std_lines[0] == bop.BOP_HEADER and all(len(line.split(",")) == 7 for line in std_lines)


def test_bop_camera_file(tmp_path):
    path = tmp_path / "camera_primesense.json"
    path.write_text(json.dumps({"cx": 325.2, "cy": 242.0, "fx": 572.4, "fy": 573.6, "width": 640, "height": 480,
                                "depth_scale": 1.0}))
    default, per_image = bop.read_camera_file(str(path), (640, 480))
    assert per_image == {} and (default.width, default.height) == (640, 480)
    assert (default.fx, default.fy, default.cx, default.cy) == pytest.approx((572.4, 573.6, 325.2, 242.0))


def test_scene_camera_file_takes_the_given_image_size(tmp_path):
    path = tmp_path / "scene_camera.json"
    path.write_text(json.dumps({"3": {"cam_K": [500, 0, 160, 0, 501, 120, 0, 0, 1], "depth_scale": 1.0},
                                "4": {"cam_K": [[600, 0, 160], [0, 600, 120], [0, 0, 1]]}}))
    default, per_image = bop.read_camera_file(str(path), (320, 240))
    assert default is None and sorted(per_image) == [3, 4]
    assert per_image[3].fy == 501 and (per_image[4].width, per_image[4].height) == (320, 240)


@pytest.mark.parametrize("content, message", [
    ({"fx": 500, "fy": 500, "cx": 160, "cy": 120, "width": 320}, "lacks 'width'/'height'"),
    ({"fx": "500", "fy": 500, "cx": 160, "cy": 120, "width": 320, "height": 240}, "field 'fx' must be a number"),
    ({"fx": 500, "fy": 500, "cx": 160, "cy": 120, "width": 320.5, "height": 240}, "positive whole number of pixels"),
    ({"fx": 500, "fy": 500, "cx": 900, "cy": 120, "width": 320, "height": 240}, "principal point .* outside"),
    ({"K": [[500, 0, 160], [0, 500, 120]], "width": 320, "height": 240}, "must be a 3x3 list"),
    ({"1": {"cam_K": [1, 2, 3]}}, "must be 9 numbers"),
    ({"x": {"cam_K": [500, 0, 160, 0, 500, 120, 0, 0, 1]}}, "image id 'x' is not an integer"),
    ({"focal": 3}, "neither camera.json"),
])
def test_bad_camera_files_name_the_field(tmp_path, content, message):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=message):
        bop.read_camera_file(str(path), (320, 240))


def test_missing_and_broken_camera_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        bop.read_camera_file(str(tmp_path / "none.json"), (320, 240))
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        bop.read_camera_file(str(tmp_path / "bad.json"), (320, 240))


def test_standard_csv_reads_without_extension_columns(tmp_path, pose_frame):
    bop.write_bop_csv(tmp_path, [pose_frame()], {0: 5})
    rows = bop.read_bop_csv(tmp_path / "bop_results_bop19.csv")
    assert [r["im_id"] for r in rows] == [5, 5] and "size" not in rows[0] and "track_id" not in rows[0]
    assert rows[0]["time"] == -1.0 and np.allclose(rows[0]["R"], np.eye(3))
