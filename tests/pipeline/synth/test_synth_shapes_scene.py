"""Shape library and scene sampling (no Blender)."""
import numpy as np
import pytest
import trimesh

from lapose.categories import CATEGORIES
from lapose.geometry.axes import invert_rigid
from pipeline.synth.generate import ShapeLibrary
from pipeline.synth.scene import SceneConfig, _footprint, boxes_in_view, sample_scene
from pipeline.synth.sequence import SequenceConfig, build_scene
from pipeline.synth.shapes import load_user_mesh, make_shape, parse_shape_id

from synth_testkit import SMALL_CAMERA


@pytest.mark.parametrize("name", CATEGORIES)
def test_shapes_are_normalised_in_their_nocs_frame(name):
    for index in range(3):
        shape = make_shape(name, "train", index)
        v = shape.mesh().vertices
        assert np.linalg.norm(shape.size) == pytest.approx(1.0)
        # 2·max|x| per axis is the normalised size: the symmetric box has unit diagonal.
        np.testing.assert_allclose(2 * np.abs(v).max(axis=0), shape.size, atol=1e-9)
        if name != "mug":  # centred on the tight box
            np.testing.assert_allclose(v.min(axis=0) + v.max(axis=0), 0.0, atol=1e-9)
        assert shape.size[1] > 0.05


def test_mug_frame_is_body_centred_with_handle_at_plus_x():
    for index in range(5):
        shape = make_shape("mug", "test", index)
        body = next(p for p in shape.parts if p.role == "body").mesh.vertices
        handle = next(p for p in shape.parts if p.role == "handle").mesh.vertices
        np.testing.assert_allclose(body[:, [0, 2]].min(axis=0) + body[:, [0, 2]].max(axis=0), 0.0, atol=1e-6)
        assert handle[:, 0].min() > 0.5 * body[:, 0].max()
        assert abs(handle[:, 2]).max() < 0.2


def test_laptop_screen_faces_plus_z_and_camera_lens_points_plus_z():
    laptop = make_shape("laptop", "train", 0)
    lid = next(p for p in laptop.parts if p.name == "lid").mesh.vertices
    assert lid[:, 2].mean() < 0 and lid[:, 1].max() > 0.8 * laptop.size[1] / 2
    camera = make_shape("camera", "train", 0)
    lens = next(p for p in camera.parts if p.role == "lens").mesh.vertices
    assert lens[:, 2].max() == pytest.approx(camera.mesh().vertices[:, 2].max(), abs=0.02)


def test_shapes_are_deterministic_and_varied():
    a, b = make_shape("bottle", "train", 7), make_shape("bottle", "train", 7)
    assert a.fingerprint() == b.fingerprint()
    sizes = np.array([make_shape("bottle", "train", k).size for k in range(10)])
    assert sizes[:, 1].std() > 0.02  # real intra-class variation of proportions


def test_train_and_test_shape_sets_are_disjoint():
    for name in CATEGORIES:
        train = {make_shape(name, "train", k).fingerprint() for k in range(12)}
        test = {make_shape(name, "test", k).fingerprint() for k in range(12)}
        assert len(train) == 12 and len(test) == 12
        assert not train & test
    assert parse_shape_id("mug_test_0003") == ("mug", "test", 3)
    with pytest.raises(ValueError):
        parse_shape_id("mug_user_x")


def test_another_library_seed_draws_shapes_neither_bench_pool_holds():
    # a validation split (--library-seed 1) must not share shapes with the train or test pools of seed 0
    for name in CATEGORIES:
        bench = {make_shape(name, split, k).fingerprint() for split in ("train", "test") for k in range(12)}
        other = {make_shape(name, "test", k, library_seed=1).fingerprint() for k in range(12)}
        assert len(other) == 12 and not bench & other


def test_user_mesh_is_normalised(tmp_path):
    box = trimesh.creation.box(extents=[0.3, 0.6, 0.2])
    box.apply_translation([1.0, 2.0, 3.0])
    path = tmp_path / "tall box.obj"
    box.export(path)
    shape = load_user_mesh(path, "bottle", diagonal=0.25)
    v = shape.mesh().vertices
    np.testing.assert_allclose(v.min(axis=0) + v.max(axis=0), 0.0, atol=1e-9)
    assert np.linalg.norm(v.max(axis=0) - v.min(axis=0)) == pytest.approx(1.0)
    assert shape.shape_id == "bottle_user_tall_box" and shape.diagonal == 0.25
    with pytest.raises(ValueError, match="unsupported"):
        load_user_mesh(tmp_path / "x.fbx", "bottle")


def test_scenes_are_deterministic_non_overlapping_and_framed():
    library = ShapeLibrary("train", 50)
    config = SceneConfig(intrinsics=SMALL_CAMERA)
    for seed in range(8):
        a = sample_scene(np.random.default_rng(seed), config, library)
        b = sample_scene(np.random.default_rng(seed), config, library)
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        assert [o.model_name for o in a.objects] == [o.model_name for o in b.objects]
        assert boxes_in_view(a.objects, a.T_world_cam, SMALL_CAMERA, 0.0)
        for i, p in enumerate(a.objects):
            ri, lift = _footprint(p.shape, p.scale)
            # Upright on the table: object y axis is world z, lowest point at z = 0.
            np.testing.assert_allclose(p.T_world_obj[:3, 1], [0, 0, 1], atol=1e-12)
            lowest = (p.scale * p.shape.mesh().vertices @ p.T_world_obj[:3, :3].T + p.T_world_obj[:3, 3])[:, 2].min()
            assert lowest == pytest.approx(0.0, abs=1e-9)
            for q in a.objects[i + 1:]:
                rq, _ = _footprint(q.shape, q.scale)
                assert np.linalg.norm(p.T_world_obj[:2, 3] - q.T_world_obj[:2, 3]) > ri + rq
        # Camera is above the table and in front of every object.
        assert a.T_world_cam[2, 3] > 0
        for o in a.objects:
            assert (invert_rigid(a.T_world_cam) @ o.T_world_obj)[2, 3] > 0


@pytest.mark.parametrize("path", ["orbit", "handheld"])
def test_camera_paths_are_smooth_and_keep_objects_in_view(path):
    config = SequenceConfig(out="unused", frames=30, seed=2, path=path, objects=3,
                            scene=SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0))
    spec, poses = build_scene(config)
    assert len({o.shape.category for o in spec.objects}) == 3
    centres = np.array([T[:3, 3] for T in poses])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 3.0 * np.median(steps) + 1e-3
    assert steps.max() < 0.1 * np.linalg.norm(centres[0] - spec.extra["camera"]["target"])
    assert all(boxes_in_view(spec.objects, T, SMALL_CAMERA, 0.0) for T in poses)
    spec2, poses2 = build_scene(config)
    np.testing.assert_array_equal(poses[7], poses2[7])


def test_a_small_pool_makes_the_same_objects_recur_across_sequences():
    def models(seed, pool_size):
        config = SequenceConfig(out="unused", frames=4, seed=seed, objects=4, pool_size=pool_size,
                                scene=SceneConfig(intrinsics=SMALL_CAMERA, max_distractors=0))
        return {o.shape.shape_id: o.scale for o in build_scene(config)[0].objects}
    small = [models(seed, 2) for seed in range(8)]
    names = {n for m in small for n in m}
    assert {n.rsplit("_", 1)[1] for n in names} <= {"0000", "0001"}
    # an object keeps its own size wherever it recurs
    assert all(m[n] == pytest.approx(make_shape(*parse_shape_id(n)).diagonal) for m in small for n in m)
    whole = {n for seed in range(8) for n in models(seed, 0)}
    assert len(whole) > len(names)
    with pytest.raises(ValueError, match="--pool-size"):
        SequenceConfig(out="unused", frames=4, pool_size=-1)


def test_worker_core_sets_are_disjoint_and_only_when_they_fit(monkeypatch):
    import os

    from pipeline.synth.generate import worker_core_sets

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert worker_core_sets(2, 1) == [[0], [1]]
    assert worker_core_sets(2, 2) == [[0, 1], [2, 3]]
    assert worker_core_sets(4, 1) == [[0], [1], [2], [3]]
    assert worker_core_sets(3, 2) is None  # 6 threads do not fit 4 cores: leave scheduling to the OS
    assert worker_core_sets(1, 4) is None  # one worker has nothing to compete with
