"""Camera resolution: camera.json, BOP files, --fov, missing camera, size mismatch."""
import json

import numpy as np
import pytest

from pipeline.run.camera import load_camera_file, resolve_camera


def test_camera_json_and_auto_discovery(tmp_path):
    (tmp_path / "camera.json").write_text(json.dumps({"K": [[500, 0, 319.5], [0, 501, 239.5], [0, 0, 1]],
                                                      "width": 640, "height": 480}))
    cam = resolve_camera(None, None, str(tmp_path), (640, 480))
    assert cam.for_frame("0000", 0).fy == 501
    with pytest.raises(ValueError, match="640x480 images but the frames are 320x240"):
        resolve_camera(None, None, str(tmp_path), (320, 240))


def test_bop_camera_and_scene_camera(tmp_path):
    bop = tmp_path / "camera_primesense.json"
    bop.write_text(json.dumps({"cx": 325.2, "cy": 242.0, "fx": 572.4, "fy": 573.6, "width": 640, "height": 480,
                               "depth_scale": 1.0}))
    assert load_camera_file(str(bop), (640, 480)).default.cx == pytest.approx(325.2)
    scene = tmp_path / "scene_camera.json"
    K1 = [572.4, 0, 325.2, 0, 573.6, 242.0, 0, 0, 1]
    K2 = [600.0, 0, 320.0, 0, 600.0, 240.0, 0, 0, 1]
    scene.write_text(json.dumps({"1": {"cam_K": K1, "depth_scale": 1.0}, "2": {"cam_K": K2}}))
    cam = load_camera_file(str(scene), (640, 480))
    assert cam.for_frame("000002", 1).fx == 600.0 and cam.for_frame("000001", 0).fx == pytest.approx(572.4)
    with pytest.raises(ValueError, match="no cam_K for image id 7"):
        cam.for_frame("000007", 2)
    with pytest.raises(ValueError, match="outside the 160x120 image"):
        load_camera_file(str(scene), (160, 120))


def test_fov_and_missing_camera(tmp_path):
    cam = resolve_camera(None, 90.0, str(tmp_path), (200, 100))
    intr = cam.for_frame("a", 0)
    assert intr.fx == pytest.approx(100.0) and intr.cx == pytest.approx(99.5)
    with pytest.raises(ValueError, match="--camera FILE .* or --fov"):
        resolve_camera(None, None, str(tmp_path), (200, 100))
    with pytest.raises(ValueError, match="not both"):
        resolve_camera("x.json", 60.0, str(tmp_path), (200, 100))
    with pytest.raises(FileNotFoundError):
        resolve_camera(str(tmp_path / "missing.json"), None, str(tmp_path), (200, 100))
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_camera_file(str(bad), (200, 100))
    bad.write_text(json.dumps({"focal": 3}))
    with pytest.raises(ValueError, match="neither camera.json"):
        load_camera_file(str(bad), (200, 100))
    assert np.allclose(cam.default.K[2], [0, 0, 1])
