"""Appearance presets: the plain look is unchanged, the varied look keeps geometry and labels, camera effects."""
import dataclasses
import hashlib
import json
import os

import cv2
import numpy as np
import pytest
from synth_testkit import HAS_BPY, SMALL_CAMERA, small_config

from lapose.formats import nocs_dataset as nd
from pipeline.synth import appearance as looks
from pipeline.synth.generate import GenerateConfig, ShapeLibrary, draw_scene, image_prefix
from pipeline.synth.scene import SceneConfig

#: SHA-1 of the scene descriptions of images 0-7 (seed 5) drawn by the generator *before* the
#: appearance presets existed (commit a34762a): "plain" must keep drawing exactly these scenes.
PLAIN_SCENES_SHA1 = "9f1b7a44ed2548d25276782289f5ba811a27d6ec"


def _spec_json(spec) -> str:
    def plain(o):
        if isinstance(o, np.ndarray):
            return np.round(o, 9).tolist()
        if isinstance(o, float):
            return round(o, 9)
        if isinstance(o, dict):
            return {k: plain(v) for k, v in sorted(o.items())}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        return o
    return json.dumps(plain({
        "objects": [[o.inst_id, o.cls_id, o.model_name, o.T_world_obj, o.scale, o.materials] for o in spec.objects],
        "cam": spec.T_world_cam,
        "lights": [[li.kind, li.direction, li.strength, li.color, li.angle_deg] for li in spec.lights],
        "table": spec.table, "world": spec.world, "K": spec.intrinsics.K}), sort_keys=True)


def _config(appearance="plain"):
    scene = SceneConfig(intrinsics=SMALL_CAMERA, backgrounds=("a.png", "b.png"), appearance=appearance)
    return GenerateConfig(out="unused", images=8, seed=5, scene=scene)


def test_plain_scenes_are_the_ones_drawn_before_the_presets():
    library = ShapeLibrary("train", 200)
    digest = hashlib.sha1()
    for index in range(8):
        spec = draw_scene(_config(), library, index)
        assert spec.camera_effects is None
        digest.update(_spec_json(spec).encode())
    assert digest.hexdigest() == PLAIN_SCENES_SHA1


def test_plain_settings_record_is_unchanged_and_varied_is_recorded():
    plain, varied = _config().fingerprint(), _config("varied").fingerprint()
    assert "appearance" not in plain["scene"], "folders made before the presets must still resume"
    assert varied["scene"]["appearance"] == "varied"
    sources = varied["scene"]["appearance_sources"]
    assert "brick.png" in sources["photos"] and "coffee.png" not in sources["photos"]
    assert "forest.exr" in sources["hdris"]


def test_varied_keeps_objects_poses_and_camera_but_changes_every_look():
    library = ShapeLibrary("train", 200)
    kinds, prints, hdris, metals = set(), 0, 0, 0
    for index in range(24):
        a, b = draw_scene(_config(), library, index), draw_scene(_config("varied"), library, index)
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        assert [(o.model_name, o.scale) for o in a.objects] == [(o.model_name, o.scale) for o in b.objects]
        for oa, ob in zip(a.objects, b.objects):
            np.testing.assert_array_equal(oa.T_world_obj, ob.T_world_obj)
            assert oa.materials != ob.materials
            for look in ob.materials.values():
                prints += "print" in look
                metals += look["metallic"] == 1.0
                if look.get("print", {}).get("kind") == "photo":
                    assert os.path.isfile(look["print"]["image"])
        kinds.add(b.table["kind"])
        if b.table["kind"] == "image":
            assert os.path.isfile(b.table["image"]) or b.table["image"] in ("a.png", "b.png")
        if "hdri" in b.world:
            assert os.path.isfile(b.world["hdri"])
            hdris += 1
        assert set(b.camera_effects) >= {"blur", "wb_gains", "jpeg_quality", "shot_noise", "seed"}
    assert "image" in kinds and len(kinds) >= 3
    assert prints >= 10 and metals >= 3 and hdris >= 12


def test_camera_effects_blur_noise_white_balance_and_jpeg():
    rng = np.random.default_rng(0)
    image = np.zeros((96, 640, 3), np.uint8)  # 640 wide: blur sizes are used as given
    image[:, ::8] = 255  # sharp vertical lines
    image[48:, :, 1] = 120
    identity = {"seed": 1, "blur": {"kind": "none"}, "exposure": 1.0, "vignette": 0.0, "wb_gains": [1.0, 1.0, 1.0],
                "shot_noise": 0.0, "read_noise": 0.0, "jpeg_quality": 0}
    assert np.abs(looks.apply_camera_effects(image, identity).astype(int) - image).max() <= 1
    blurred = looks.apply_camera_effects(image, {**identity, "blur": {"kind": "defocus", "sigma_px": 4.0}})
    def sharpness(x):
        return np.abs(np.diff(x.astype(float), axis=1)).mean()
    assert sharpness(blurred) < 0.5 * sharpness(image)
    moved = looks.apply_camera_effects(image, {**identity, "blur": {"kind": "motion", "length_px": 12.0,
                                                                    "angle_deg": 0.0}})
    assert moved[:, 3].mean() > 10 and moved[:, 3].max() < 255  # lines smeared sideways
    noisy = {**identity, "shot_noise": 1e-2, "read_noise": 1e-4}
    a, b = looks.apply_camera_effects(image, noisy), looks.apply_camera_effects(image, noisy)
    np.testing.assert_array_equal(a, b)  # deterministic in the seed
    assert not np.array_equal(a, looks.apply_camera_effects(image, noisy, seed_offset=1))  # another frame
    assert 2 < np.abs(a.astype(float) - image).mean() < 40
    warm = looks.apply_camera_effects(np.full((8, 8, 3), 128, np.uint8), {**identity, "wb_gains": [1.2, 1.0, 0.8]})
    assert warm[..., 2].mean() > 140 and warm[..., 0].mean() < 115  # BGR: more red, less blue
    jpeg = looks.apply_camera_effects(image, {**identity, "jpeg_quality": 30})
    assert 0 < np.abs(jpeg.astype(int) - image).mean() < 30
    with pytest.raises(ValueError, match="uint8"):
        looks.apply_camera_effects(image.astype(np.float32), identity)
    effects = looks.sample_camera_effects(rng)
    assert looks.apply_camera_effects(image, effects).shape == image.shape


def test_kelvin_colours_run_from_warm_to_cool():
    warm, white, cool = looks.kelvin_rgb(2700), looks.kelvin_rgb(6600), looks.kelvin_rgb(10000)
    assert warm[0] == 1.0 and warm[2] < 0.35
    assert min(white) > 0.9
    assert cool[2] == 1.0 and cool[0] < 0.8


def test_appearance_is_checked():
    with pytest.raises(ValueError, match="appearance"):
        SceneConfig(appearance="fancy")
    looks.check_appearance("varied")  # the photos ship with scikit-image and bpy here


@pytest.mark.blender
@pytest.mark.skipif(not HAS_BPY, reason="bpy is not installed")
def test_varied_images_have_the_labels_of_the_plain_ones(small_dataset, tmp_path):
    """Same seed: coord, mask, depth, meta and label files are byte-identical; only the colour differs."""
    from pipeline.synth.generate import generate

    root, config = small_dataset
    out = tmp_path / "varied"
    varied = dataclasses.replace(small_config(out, images=2), scene=dataclasses.replace(config.scene,
                                                                                         appearance="varied"))
    generate(varied)
    for index in range(2):
        plain_files = nd.image_files(root / image_prefix("train", index))
        varied_files = nd.image_files(out / image_prefix("train", index))
        for kind in ("coord", "mask", "depth", "meta", "label"):
            assert open(plain_files[kind], "rb").read() == open(varied_files[kind], "rb").read(), kind
        a, b = cv2.imread(plain_files["color"]), cv2.imread(varied_files["color"])
        assert a.shape == b.shape and np.abs(a.astype(int) - b).mean() > 5
    with pytest.raises(ValueError, match="scene"):  # a plain folder is not resumed with the varied look
        import shutil

        copy = tmp_path / "copy"
        shutil.copytree(root, copy)
        generate(dataclasses.replace(varied, out=str(copy)))


def test_a_varied_sequence_has_the_scene_and_camera_path_of_the_plain_one():
    from pipeline.synth.sequence import SequenceConfig, build_scene

    plain = SequenceConfig(out="unused", frames=5, seed=3, scene=SceneConfig(intrinsics=SMALL_CAMERA))
    varied = dataclasses.replace(plain, scene=dataclasses.replace(plain.scene, appearance="varied"))
    (spec_a, path_a), (spec_b, path_b) = build_scene(plain), build_scene(varied)
    for Ta, Tb in zip(path_a, path_b):
        np.testing.assert_array_equal(Ta, Tb)
    assert [o.model_name for o in spec_a.objects] == [o.model_name for o in spec_b.objects]
    assert spec_a.camera_effects is None and spec_b.camera_effects is not None


def test_object_looks_keep_each_objects_look_across_sequences_and_leave_the_scene_alone():
    from pipeline.synth.sequence import SequenceConfig, build_scene

    def scenes(object_looks):
        scene = SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0, appearance="varied", object_looks=object_looks)
        return [build_scene(SequenceConfig(out="unused", frames=3, seed=seed, objects=4, pool_size=2,
                                           scene=scene))[0] for seed in range(6)]

    def looks_by_shape(specs):
        found: dict[str, list[str]] = {}
        for spec in specs:
            for obj in spec.objects:
                found.setdefault(obj.shape.shape_id, []).append(json.dumps(obj.materials, sort_keys=True))
        return found

    per_scene, per_object = scenes("scene"), scenes("object")
    recurring = {k: v for k, v in looks_by_shape(per_object).items() if len(v) > 1}
    assert recurring, "the small pool should make objects recur"
    assert all(len(set(v)) == 1 for v in recurring.values())  # one look per object
    assert all(len(set(looks_by_shape(per_scene)[k])) > 1 for k in recurring)  # the default draws anew
    for a, b in zip(per_scene, per_object):  # only the object looks differ
        assert _spec_json_without_materials(a) == _spec_json_without_materials(b)
        assert json.dumps(a.camera_effects, sort_keys=True, default=str) == \
            json.dumps(b.camera_effects, sort_keys=True, default=str)
    with pytest.raises(ValueError, match="--object-looks object needs --appearance varied"):
        SceneConfig(object_looks="object")
    with pytest.raises(ValueError, match="--object-looks must be one of scene, object"):
        SceneConfig(appearance="varied", object_looks="fixed")


def test_object_looks_are_recorded_and_a_sequence_does_not_resume_with_the_other_setting(tmp_path, monkeypatch):
    from pipeline.synth import sequence as seq

    monkeypatch.setattr(seq, "check_blender", lambda: None)  # the settings are checked before any rendering
    monkeypatch.setattr(seq, "_render_locked", lambda config, spec, path: {"frames_completed": 0})
    own = SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0, appearance="varied", object_looks="object")
    config = seq.SequenceConfig(out=str(tmp_path / "own"), frames=2, seed=1, objects=2, scene=own, progress=False)
    seq.render_sequence(config)
    record = tmp_path / "own" / ".progress" / "sequence.config.json"
    assert json.loads(record.read_text())["object_looks"] == "object"
    before = record.read_bytes()
    with pytest.raises(ValueError, match="other settings.*object_looks"):
        seq.render_sequence(dataclasses.replace(config, scene=dataclasses.replace(own, object_looks="scene")))
    assert record.read_bytes() == before
    # The default keeps the record of sequences made before the setting existed.
    default = dataclasses.replace(config, out=str(tmp_path / "scene"),
                                  scene=dataclasses.replace(own, object_looks="scene"))
    seq.render_sequence(default)
    assert "object_looks" not in json.loads((tmp_path / "scene" / ".progress" / "sequence.config.json").read_text())


def _spec_json_without_materials(spec) -> str:
    return _spec_json(dataclasses.replace(spec, objects=[dataclasses.replace(o, materials={}) for o in spec.objects]))


@pytest.mark.blender
@pytest.mark.skipif(not HAS_BPY, reason="bpy is not installed")
def test_varied_sequence_renders_with_the_labels_of_a_still_camera(tmp_path):
    import json as json_module

    from pipeline.synth.render import RenderConfig
    from pipeline.synth.sequence import SequenceConfig, render_sequence

    out = tmp_path / "seq"
    config = SequenceConfig(out=str(out), frames=2, seed=4, objects=2, workers=1, threads_per_worker=1, sweep_deg=0.0,
                            path="orbit", render=RenderConfig(samples=1, denoise=False, min_label_pixels=16),
                            scene=SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0, appearance="varied"),
                            progress=False)
    assert render_sequence(config)["frames_completed"] == 2
    settings = json_module.loads((out / ".progress" / "sequence.config.json").read_text())
    assert settings["appearance"] == "varied" and "forest.exr" in settings["appearance_sources"]["hdris"]
    # A still camera (orbit, no sweep): the same labels in both frames; the colour frames differ by noise
    # (Cycles' per-frame seed and the camera effects' per-frame noise, see apply_camera_effects' seed_offset).
    a, b = (cv2.imread(str(out / "frames" / f"00000{i}.png")).astype(int) for i in (0, 1))
    for kind in ("mask", "coord", "depth"):
        assert (out / "nocs" / f"000000_{kind}.png").read_bytes() == (out / "nocs" / f"000001_{kind}.png").read_bytes()
    assert a.shape == (SMALL_CAMERA.height, SMALL_CAMERA.width, 3) and np.abs(a - b).mean() > 0
