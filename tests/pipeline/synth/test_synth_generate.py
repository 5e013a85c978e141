"""Rendered datasets: coord/depth/K/label agreement, masks and boxes, determinism, resume, CLI errors."""
import json
import os
import shutil

import cv2
import numpy as np
import pytest
from synth_testkit import SMALL_CAMERA, small_config

from lapose.categories import category
from lapose.formats import nocs_dataset as nd
from lapose.geometry.boxes import mask_to_bbox
from lapose.geometry.camera import depth_to_points
from lapose.geometry.nocs import camera_to_nocs
from lapose.geometry.rotation import geodesic_angle_deg

pytestmark = pytest.mark.blender


def _prefixes(root, split="train"):
    return nd.dataset_prefixes(root, split)


def test_coord_depth_intrinsics_and_label_agree(small_dataset):
    """For every object pixel away from edges: coord = Rᵀ(X − t)/d + 0.5 within 2/255 (X from depth and K)."""
    root, _ = small_dataset
    K = nd.read_camera(root).K
    checked = 0
    for prefix in _prefixes(root):
        image = nd.load_image(prefix)
        points = depth_to_points(image.depth, K)
        for k, inst in enumerate(image.label["instance_ids"]):
            mask = image.mask == inst
            interior = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & (image.depth > 0)
            predicted = camera_to_nocs(points[interior], image.label["rotations"][k], image.label["translations"][k],
                                       float(image.label["scales"][k]))
            error = np.abs(predicted - image.coord[interior])
            assert error.max() <= 2.0 / 255, f"{prefix} instance {inst}: max error {error.max() * 255:.2f}/255"
            checked += int(interior.sum())
    assert checked > 500


def test_masks_boxes_meta_and_visibility_agree(small_dataset):
    root, config = small_dataset
    for prefix in _prefixes(root):
        image = nd.load_image(prefix)
        label, meta = image.label, {row.inst_id: row for row in image.meta}
        ids = set(np.unique(image.mask)) - {nd.BACKGROUND_ID}
        assert ids == set(meta), "every meta instance is in the mask and vice versa"
        coord_rgb = nd.read_coord_rgb(nd.image_files(prefix)["coord"])
        category_pixels = np.isin(image.mask, [i for i, r in meta.items() if r.cls_id > 0])
        assert (coord_rgb[~category_pixels] == 0).all(), "coord is zero outside category instances"
        for k, inst in enumerate(label["instance_ids"]):
            row = meta[inst]
            assert row.cls_id == label["class_ids"][k] and row.model_name == label["model_list"][k]
            assert category(row.cls_id).name == row.model_name.split("_")[0]
            mask = image.mask == inst
            assert mask.sum() >= config.render.min_label_pixels, "every listed instance is visible"
            np.testing.assert_array_equal(label["bboxes"][k], mask_to_bbox(mask))
            np.testing.assert_allclose(np.linalg.norm(label["size"][k]), 1.0, atol=1e-5)
            R = label["rotations"][k].astype(np.float64)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert image.color.shape == (SMALL_CAMERA.height, SMALL_CAMERA.width, 3)
        assert image.color.std() > 5  # a real picture, not a blank frame


def test_manifest_lists_and_object_models(small_dataset):
    root, config = small_dataset
    manifest = json.loads((root / "manifest.json").read_text())
    split = manifest["splits"]["train"]
    assert split["images_completed"] == config.images and split["seed"] == config.seed
    assert nd.read_camera(root) == SMALL_CAMERA
    models, counts = set(), {}
    for prefix in _prefixes(root):
        label = nd.read_label(nd.image_files(prefix)["label"])
        models |= set(label["model_list"])
        for c in label["class_ids"]:
            counts[category(c).name] = counts.get(category(c).name, 0) + 1
    assert set(split["shape_ids"]) == models and all("_train_" in m for m in models)
    assert {k: v for k, v in split["instances_per_category"].items() if v} == counts
    import pickle

    with open(root / "obj_models" / "synth_train.pkl", "rb") as handle:
        points = pickle.load(handle)
    assert set(points) == models and all(p.shape == (1024, 3) for p in points.values())
    mug_meta = nd.read_mug_meta(nd.mug_meta_path(root))
    assert set(mug_meta) == {m for m in models if m.startswith("mug_")}


def test_resume_is_deterministic_and_complete(small_dataset, tmp_path):
    """A run stopped after 2 images (with debris of a killed write) resumes to the same bytes."""
    from pipeline.synth.generate import PROGRESS_DIR, generate, image_prefix, read_records

    root, config = small_dataset
    out = tmp_path / "resumed"
    generate(small_config(out, images=config.images, workers=2, limit=2))
    first = read_records(str(out), "train")
    assert len(first) == 2
    if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) >= 2:
        # Two one-thread workers are pinned to different single cores.
        assert all(len(r["cpus"]) == 1 for r in first.values())
    # Debris of a killed run: a half-written line in the record and a truncated file of image 2.
    record = next((out / PROGRESS_DIR).glob("train.*.jsonl"))
    with open(record, "a") as handle:
        handle.write('{"index": 2, "pref')
    half = nd.image_files(out / image_prefix("train", 2))
    os.makedirs(os.path.dirname(half["color"]), exist_ok=True)
    with open(half["label"], "wb") as handle:
        handle.write(b"\x80\x04garbage")
    generate(small_config(out, images=config.images, workers=1))
    records = read_records(str(out), "train")
    assert sorted(records) == list(range(config.images))
    lines = [json.loads(line)["index"] for p in (out / PROGRESS_DIR).glob("train.*.jsonl")
             for line in p.read_text().splitlines() if line.endswith("}")]
    assert sorted(lines) == list(range(config.images)), "no duplicate and no missing image"
    assert nd.read_list(out / "train_list.txt") == [image_prefix("train", i) for i in range(config.images)]
    for i in range(config.images):
        a = nd.image_files(root / image_prefix("train", i))["label"]
        b = nd.image_files(out / image_prefix("train", i))["label"]
        assert open(a, "rb").read() == open(b, "rb").read(), f"label {i} differs between runs"
    assert not list(out.rglob(".tmp-*"))


def test_other_settings_in_the_same_folder_are_refused(small_dataset, tmp_path):
    from pipeline.synth.generate import generate

    root, config = small_dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    with pytest.raises(ValueError, match="seed"):
        generate(small_config(copy, images=2, seed=config.seed + 1))


def test_prepare_recovers_generator_poses(small_dataset, tmp_path):
    from pipeline.synth.prepare import prepare_dataset

    root, _ = small_dataset
    copy = tmp_path / "raw"
    shutil.copytree(root, copy)
    for path in copy.rglob("*_label.pkl"):
        path.unlink()
    summary = prepare_dataset(str(copy), progress=False)
    assert summary["written"] == summary["images"] and summary["failed"] == 0
    compared = 0
    for prefix in _prefixes(root):
        truth = nd.read_label(nd.image_files(prefix)["label"])
        rel = os.path.relpath(prefix, root)
        got = nd.read_label(nd.image_files(copy / rel)["label"])
        common = [i for i in truth["instance_ids"] if i in got["instance_ids"]]
        for inst in common:
            a, b = truth["instance_ids"].index(inst), got["instance_ids"].index(inst)
            angle = geodesic_angle_deg(truth["rotations"][a].astype(float), got["rotations"][b].astype(float))
            shift = np.linalg.norm(truth["translations"][a] - got["translations"][b])
            assert angle < 0.5 and shift < 1e-3, f"{rel} instance {inst}: {angle:.3f} deg, {shift * 1000:.2f} mm"
            assert got["scales"][b] == pytest.approx(truth["scales"][a], rel=5e-3)
            np.testing.assert_array_equal(got["bboxes"][b], truth["bboxes"][a])
            compared += 1
        # Instances below the official 64-pixel rule are the only ones prepare may leave out.
        for inst in set(truth["instance_ids"]) - set(common):
            assert (nd.read_mask(nd.image_files(prefix)["mask"]) == inst).sum() < 64
    assert compared >= 4


@pytest.mark.slow
def test_killed_run_resumes_without_duplicates_or_gaps(tmp_path):
    """SIGKILL the whole `lapose data generate` process group mid-run, then rerun the same command."""
    import signal
    import subprocess
    import sys
    import time

    from pipeline.synth.generate import PROGRESS_DIR, read_records

    out = tmp_path / "killed"
    command = [sys.executable, "-m", "pipeline", "data", "generate", "--out", str(out), "--images", "6",
               "--seed", "3", "--workers", "2", "--samples", "1", "--no-denoise", "--no-progress",
               "--intrinsics", "150,148,80.3,59.6,160,120"]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:
        if (out / PROGRESS_DIR).exists() and 1 <= len(read_records(str(out), "train")) < 6:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the run finished before it could be killed"
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    before = set(read_records(str(out), "train"))
    assert 1 <= len(before) < 6
    result = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["images_completed"] == 6 and summary["rendered_now"] == 6 - len(before)
    lines = [json.loads(line)["index"] for p in (out / PROGRESS_DIR).glob("train.*.jsonl")
             for line in p.read_text().splitlines() if line.endswith("}")]
    assert sorted(lines) == list(range(6))
    for prefix in nd.dataset_prefixes(out, "train"):
        image = nd.load_image(prefix)
        assert image.label is not None and image.color.shape == (120, 160, 3)


def test_a_second_live_run_on_the_same_split_is_refused(tmp_path):
    from pipeline.synth.generate import GeneratorError, RunLock, generate, remove_stale_temporaries

    out = tmp_path / "locked"
    config = small_config(out, images=1)
    os.makedirs(out / ".progress")
    with RunLock(str(out), "train"):
        (out / ".progress" / "train.lock").write_text("1")  # pid 1 is alive: another run
        with pytest.raises(GeneratorError, match="another run"):
            generate(config)
    (out / "train" / "00000").mkdir(parents=True)
    (out / "train" / "00000" / ".tmp-abc0000_color.png").write_bytes(b"half")
    assert remove_stale_temporaries([str(out / "train")]) == 1


def test_test_split_beside_train_uses_unseen_shapes(small_dataset, tmp_path):
    from pipeline.synth.generate import generate

    root, config = small_dataset
    copy = tmp_path / "both"
    shutil.copytree(root, copy)
    generate(small_config(copy, images=2, seed=9, split="test"))
    manifest = json.loads((copy / "manifest.json").read_text())
    train_ids = set(manifest["splits"]["train"]["shape_ids"])
    test_ids = set(manifest["splits"]["test"]["shape_ids"])
    assert test_ids and all("_test_" in m for m in test_ids) and not train_ids & test_ids
    assert len(nd.read_list(copy / "test_list.txt")) == 2 and len(nd.read_list(copy / "train_list.txt")) == 4
    assert (copy / "obj_models" / "synth_test.pkl").exists() and (copy / "obj_models" / "synth_train.pkl").exists()
    label = nd.read_label(nd.image_files(copy / "test/00000/0001")["label"])
    assert set(label) >= set(nd.TEST_LABEL_FIELDS)
