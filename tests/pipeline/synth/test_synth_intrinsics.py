"""Intrinsics variety: per-image K (``<prefix>_camera.json``) written by the generator, read by the loaders."""
import shutil

import cv2
import numpy as np
import pytest
from synth_testkit import HAS_BPY, SMALL_CAMERA, small_config

from lapose.data.dataset import NocsSource, SourceSpec, load_frame
from lapose.formats import nocs_dataset as nd
from lapose.geometry.camera import Intrinsics, depth_to_points
from lapose.geometry.nocs import camera_to_nocs
from lapose.geometry.rotation import geodesic_angle_deg
from pipeline.synth.generate import GenerateConfig, image_prefix
from pipeline.synth.scene import SceneConfig, image_intrinsics


def test_image_intrinsics_stay_in_their_ranges():
    config = SceneConfig(intrinsics=SMALL_CAMERA, focal_jitter=0.3, principal_jitter=0.05)
    rng = np.random.default_rng(0)
    drawn = [image_intrinsics(rng, config) for _ in range(300)]
    factors = np.array([k.fx / SMALL_CAMERA.fx for k in drawn])
    assert 1 / 1.3 - 1e-9 <= factors.min() < 0.8 and 1.25 < factors.max() <= 1.3 + 1e-9
    np.testing.assert_allclose([k.fy / SMALL_CAMERA.fy for k in drawn], factors)  # pixel aspect kept
    assert max(abs(k.cx - SMALL_CAMERA.cx) for k in drawn) <= 0.05 * SMALL_CAMERA.width
    assert {(k.width, k.height) for k in drawn} == {(SMALL_CAMERA.width, SMALL_CAMERA.height)}
    with pytest.raises(ValueError, match="--focal-jitter"):
        SceneConfig(focal_jitter=-0.1)


def test_jitter_is_recorded_only_when_used():
    scene = GenerateConfig(out="x", images=1).fingerprint()["scene"]
    assert "focal_jitter" not in scene and "principal_jitter" not in scene
    jittered = GenerateConfig(out="x", images=1, scene=SceneConfig(focal_jitter=0.2)).fingerprint()["scene"]
    assert jittered["focal_jitter"] == 0.2 and "principal_jitter" not in jittered


def test_loader_refuses_a_per_image_camera_of_another_size(tmp_path):
    nd.write_camera(tmp_path, SMALL_CAMERA)
    nd.write_list(nd.list_file(tmp_path, "train"), ["train/00000/0000"])
    (tmp_path / "train" / "00000").mkdir(parents=True)
    prefix = tmp_path / "train" / "00000" / "0000"
    nd.write_image_camera(prefix, Intrinsics(100, 100, 50, 40, 100, 80))
    assert nd.read_image_camera(prefix).width == 100
    assert nd.read_image_camera(tmp_path / "missing", SMALL_CAMERA) == SMALL_CAMERA
    with pytest.raises(nd.NocsFormatError, match="_camera.json"):
        NocsSource(SourceSpec(str(tmp_path)))


@pytest.mark.blender
@pytest.mark.skipif(not HAS_BPY, reason="bpy is not installed")
def test_per_image_intrinsics_agree_with_depth_coord_and_label(tmp_path):
    import dataclasses

    from pipeline.synth.generate import generate
    from pipeline.synth.prepare import prepare_dataset

    base = small_config(tmp_path / "ds", images=3, seed=8)
    config = dataclasses.replace(base, scene=dataclasses.replace(base.scene, focal_jitter=0.3, principal_jitter=0.05))
    generate(config)
    root = tmp_path / "ds"
    assert nd.read_camera(root) == SMALL_CAMERA, "the root keeps the nominal camera"
    source = NocsSource(SourceSpec(str(root)))
    cameras = []
    for index in range(3):
        prefix = str(root / image_prefix("train", index))
        K = nd.read_image_camera(prefix).K
        cameras.append(K)
        assert load_frame(source, index).intrinsics == nd.read_image_camera(prefix)
        image = nd.load_image(prefix)
        points = depth_to_points(image.depth, K)
        for k, inst in enumerate(image.label["instance_ids"]):
            interior = cv2.erode((image.mask == inst).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            interior &= image.depth > 0
            predicted = camera_to_nocs(points[interior], image.label["rotations"][k],
                                       image.label["translations"][k], float(image.label["scales"][k]))
            assert np.abs(predicted - image.coord[interior]).max() <= 2.0 / 255
    assert len({round(K[0, 0], 6) for K in cameras}) == 3 and all(K[0, 0] != SMALL_CAMERA.fx for K in cameras)
    # `lapose data prepare` reads the per-image K too: it recovers the generator's poses.
    copy = tmp_path / "raw"
    shutil.copytree(root, copy)
    for path in copy.rglob("*_label.pkl"):
        path.unlink()
    assert prepare_dataset(str(copy), progress=False)["failed"] == 0
    for index in range(3):
        truth = nd.read_label(nd.image_files(root / image_prefix("train", index))["label"])
        got = nd.read_label(nd.image_files(copy / image_prefix("train", index))["label"])
        for a, inst in enumerate(truth["instance_ids"]):
            if inst in got["instance_ids"]:
                b = got["instance_ids"].index(inst)
                assert geodesic_angle_deg(truth["rotations"][a].astype(float), got["rotations"][b].astype(float)) < 0.5
                assert np.linalg.norm(truth["translations"][a] - got["translations"][b]) < 1e-3
