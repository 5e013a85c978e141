"""Renderer checks in this process: mug handle visibility, depth and index against Cycles' own passes,
and a short sequence end to end."""
import json
import os

import numpy as np
import pytest
from synth_testkit import HAS_BPY, SMALL_CAMERA

from lapose.formats import nocs_dataset as nd
from lapose.geometry.axes import invert_rigid, make_transform
from lapose.geometry.rotation import geodesic_angle_deg
from pipeline.synth.generate import ShapeLibrary
from pipeline.synth.render import RenderConfig
from pipeline.synth.scene import (HANDLE_OFFSET, UPRIGHT, LightSpec, ObjectSpec, SceneConfig, SceneSpec,
                                  camera_pose, object_materials, sample_scene)
from pipeline.synth.shapes import make_shape

pytestmark = [pytest.mark.blender, pytest.mark.skipif(not HAS_BPY, reason="bpy is not installed")]


@pytest.fixture(scope="module")
def renderer(tmp_path_factory):
    from pipeline.synth.render import Renderer

    return Renderer(RenderConfig(samples=1, denoise=False, threads=1, min_label_pixels=16),
                    str(tmp_path_factory.mktemp("staging")))


def _mug_scene(azimuth_deg: float) -> SceneSpec:
    mug = make_shape("mug", "test", 1)
    scale = 0.15
    lift = -scale * mug.mesh().vertices[:, 1].min()
    obj = ObjectSpec(1, 6, mug, make_transform(UPRIGHT, [0.0, 0.0, lift]), scale,
                     object_materials(np.random.default_rng(0), "mug"))
    # The handle points along the object's +x = world +x; the camera looks from `azimuth_deg`, almost level.
    T_world_cam = camera_pose(np.array([0.0, 0.0, lift]), 0.6, 2.0, azimuth_deg)
    return SceneSpec(SMALL_CAMERA, [obj], T_world_cam,
                     [LightSpec("SUN", np.array([0.3, 0.2, 0.9]), 3.0, (1.0, 1.0, 1.0))],
                     {"kind": "plain", "color_a": (0.5, 0.5, 0.5), "color_b": (0.2, 0.2, 0.2), "scale": 1.0,
                      "roughness": 0.5, "rotation_deg": 0.0}, {"color": (1.0, 1.0, 1.0), "strength": 0.5})


@pytest.mark.parametrize("azimuth, visible", [(0.0, 1), (90.0, 1), (180.0, 0)])
def test_mug_handle_visibility_follows_the_render(renderer, tmp_path, azimuth, visible):
    """Camera on the handle side (or beside it) sees the handle; from behind the body it is hidden."""
    renderer.build(_mug_scene(azimuth))
    record = renderer.render_to_prefix(str(tmp_path / "0000"))
    label = nd.read_label(tmp_path / "0000_label.pkl")
    assert record["instances"] == [[6, 1, "mug_test_0001"]]
    assert int(label["handle_visibility"][0]) == visible
    handle_pixels = int((renderer.render_data().index == 1 + HANDLE_OFFSET).sum())
    assert (handle_pixels > 0) == bool(visible)
    # Handle pixels are part of the mug's instance mask.
    assert (nd.read_mask(tmp_path / "0000_mask.png") == 1).sum() > handle_pixels


def test_geometric_depth_and_index_match_cycles_passes(renderer):
    spec = sample_scene(np.random.default_rng(11), SceneConfig(intrinsics=SMALL_CAMERA), ShapeLibrary("train", 20))
    renderer.build(spec)
    data = renderer.render_data()
    depth, index = renderer.render_depth_index()
    np.testing.assert_array_equal(data.index, index)
    assert (index > 0).sum() > 200 and (index == 0).sum() > 200
    assert np.abs(data.depth - depth).max() < 1e-4
    # The NOCS of every object pixel lies in the object's normalised box.
    objects = data.index > 0
    assert np.abs(data.nocs[objects]).max() <= 0.5 + 1e-4


def test_sequence_end_to_end(tmp_path):
    from lapose.formats.poses import read_poses
    from pipeline.synth.sequence import SequenceConfig, render_sequence

    out = tmp_path / "seq"
    config = SequenceConfig(out=str(out), frames=3, seed=4, objects=3, workers=1, threads_per_worker=1,
                            render=RenderConfig(samples=1, denoise=False, min_label_pixels=16),
                            scene=SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0), progress=False)
    summary = render_sequence(config)
    assert summary["frames_completed"] == 3
    assert sorted(os.listdir(out / "frames")) == ["000000.png", "000001.png", "000002.png"]
    assert nd.read_camera(out) == SMALL_CAMERA
    scene = json.loads((out / "sequence.json").read_text())
    frames = read_poses(out / "poses_gt.jsonl")
    assert [f.frame for f in frames] == [0, 1, 2]
    for f in frames:
        image = nd.load_image(out / "nocs" / f"{f.frame:06d}")
        np.testing.assert_array_equal(image.color, nd.read_color(out / f.image))
        assert len(f.instances) == len(image.label["instance_ids"]) >= 1
        T_cam_world = invert_rigid(np.asarray(scene["T_world_cam"][f.frame]))
        for inst in f.instances:
            obj = next(o for o in scene["objects"] if o["inst_id"] == inst.track_id)
            T = T_cam_world @ np.asarray(obj["T_world_obj"])
            assert geodesic_angle_deg(T[:3, :3], inst.R) < 0.02  # float32 labels
            np.testing.assert_allclose(inst.t, T[:3, 3], atol=1e-5)
            assert inst.d == pytest.approx(obj["scale"], rel=1e-6)
    # A second call with the same settings finds nothing to do; other settings are refused.
    assert render_sequence(config)["rendered_now"] == 0
    with pytest.raises(ValueError, match="other settings"):
        render_sequence(SequenceConfig(**{**config.__dict__, "seed": 5}))


def test_jpeg_sequence_frames_and_nocs_colour(tmp_path):
    from lapose.formats.poses import read_poses
    from pipeline.detector.data import find_prefixes, load_targets
    from pipeline.synth.sequence import SequenceConfig, render_sequence

    out = tmp_path / "seq"
    config = SequenceConfig(out=str(out), frames=2, seed=4, objects=2, workers=1, threads_per_worker=1,
                            render=RenderConfig(samples=1, denoise=False, min_label_pixels=16),
                            scene=SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0), progress=False,
                            frame_format="jpg", jpeg_quality=90)
    assert render_sequence(config)["frames_completed"] == 2
    assert sorted(os.listdir(out / "frames")) == ["000000.jpg", "000001.jpg"]
    assert not list((out / "nocs").glob("*_color.png"))
    assert (out / "frames" / "000000.jpg").read_bytes()[:2] == b"\xff\xd8"  # a JPEG stream
    frames = read_poses(out / "poses_gt.jsonl")
    assert [f.image for f in frames] == ["frames/000000.jpg", "frames/000001.jpg"]
    image = nd.load_image(out / "nocs" / "000001")  # readers take <prefix>_color.jpg when there is no PNG
    np.testing.assert_array_equal(image.color, nd.read_color(out / "frames" / "000001.jpg"))
    assert image.color.shape == (SMALL_CAMERA.height, SMALL_CAMERA.width, 3)
    assert find_prefixes(out / "nocs") == [str(out / "nocs" / "000000"), str(out / "nocs" / "000001")]
    assert load_targets(str(out / "nocs" / "000000"))[1]
    with pytest.raises(ValueError, match="frame_format"):  # a PNG run may not resume a JPEG sequence
        render_sequence(SequenceConfig(**{**config.__dict__, "frame_format": "png"}))
    with pytest.raises(ValueError, match="jpeg-quality"):
        SequenceConfig(out=str(out), frames=2, frame_format="jpg", jpeg_quality=0)
