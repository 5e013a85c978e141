"""The NOCS instance loader: shapes, value ranges, geometry, symmetric GT, DZI bounds, mixing, layouts."""
import pickle

import numpy as np
import pytest
import torch

from lapose.data.augment import color_augment, mask_boundary_noise
from lapose.data.crop import square_window
from lapose.data.dataset import (MixedSampler, NocsInstanceDataset, NocsSource, SampleConfig, SourceSpec, collate,
                                 iter_test_images, load_frame)
from lapose.evaluation.baseline_pnp import solve_pnp_ransac
from lapose.formats import nocs_dataset as nd
from lapose.geometry.camera import CAMERA25, REAL275
from lapose.geometry.rotation import geodesic_angle_deg, rot_y
from lapose.losses import closest_symmetric_rotation, rotate_nocs

TINY = SampleConfig(conv_size=64, dino_size=112, out_res=16, n_points=32)


def test_sample_shapes_and_value_ranges(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny))], TINY, seed=0)
    assert len(ds) == sum(len(nd.read_label(p + "_label.pkl")["class_ids"]) for p in ds.sources[0].prefixes)
    intr = nd.read_camera(nocs_tiny)
    for i in range(len(ds)):
        s = ds[i]
        assert s["rgb_conv"].shape == (3, 64, 64) and s["rgb_dino"].shape == (3, 112, 112)
        assert s["coord2d"].shape == (2, 16, 16) and np.abs(s["coord2d"]).max() <= 1.0
        assert s["mask"].shape == s["mask_gt"].shape == (1, 16, 16)
        assert set(np.unique(s["mask"])) <= {0.0, 1.0} and set(np.unique(s["mask_gt"])) <= {0.0, 1.0}
        assert s["nocs"].shape == (3, 16, 16) and np.abs(s["nocs"]).max() <= 0.5 + 1e-6
        assert np.all(s["nocs"][:, s["mask_gt"][0] == 0] == 0)        # zero outside the visible mask
        assert s["points"].shape == (32, 3) and np.abs(s["points"]).max() <= 0.5 + 1e-6
        R = s["R"].astype(np.float64)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
        assert abs(np.linalg.norm(s["size"]) - 1.0) < 1e-3               # SAP: size/d has unit diagonal
        assert s["t"][2] > 0 and s["d"] > 0
        assert np.allclose(s["K"], intr.K)
        assert 0 <= int(s["cat_index"]) <= 5 and int(s["class_id"]) == int(s["cat_index"]) + 1
    batch = collate([ds[0], ds[1]])
    assert batch["rgb_conv"].shape == (2, 3, 64, 64) and batch["symmetric"].dtype == torch.bool


@pytest.mark.parametrize("frame_size", [None, (320, 240)])
def test_gt_nocs_and_pose_agree_through_the_crop(nocs_tiny, frame_size):
    """PnP on the GT NOCS map at its crop pixels recovers the label pose (crop + resampling geometry)."""
    cfg = SampleConfig(conv_size=None, dino_size=None, out_res=32, train=False, augment=False)
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny), frame_size=frame_size)], cfg)
    rot, trans = [], []
    for i in range(len(ds)):
        s = ds[i]
        sol = solve_pnp_ransac(s["nocs"], s["mask_gt"], s["crop_center"], float(s["crop_size"]), s["K"], float(s["d"]))
        if sol is None or s["mask_gt"].sum() < 40:
            continue
        rot.append(geodesic_angle_deg(sol[0], s["R"].astype(np.float64)))
        trans.append(np.linalg.norm(sol[1] - s["t"] * s["d"]) / s["d"])
    assert len(rot) >= 5
    assert np.median(rot) < 3.0 and np.median(trans) < 0.03


def test_dzi_bounds_and_test_crop(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny))], SampleConfig(conv_size=None, dino_size=None, out_res=16))
    intr = ds.sources[0].intrinsics
    ref = ds.refs[0]
    bbox = ds.sources[0].labels[ref.image]["bboxes"][ref.row]
    cx, cy, side = square_window(bbox, intr.width, intr.height)
    centres, sizes = [], []
    for epoch in range(40):
        ds.set_epoch(epoch)
        s = ds.sample(0)
        centres.append(s["crop_center"])
        sizes.append(float(s["crop_size"]))
    centres, sizes = np.array(centres), np.array(sizes)
    assert np.all(np.abs(centres - [cx, cy]) <= 0.25 * side + 1e-4)
    assert np.all(sizes >= 0.75 * 1.5 * side - 1e-4)
    assert np.all(sizes <= min(1.25 * 1.5 * side, max(intr.width, intr.height)) + 1e-4)
    assert np.std(sizes) > 0 and np.std(centres[:, 0]) > 0             # it does vary
    test = NocsInstanceDataset([SourceSpec(str(nocs_tiny))], SampleConfig(conv_size=None, dino_size=None, out_res=16,
                                                                          train=False, augment=False))
    s = test[0]
    assert np.allclose(s["crop_center"], [cx, cy]) and np.isclose(s["crop_size"], min(1.5 * side, intr.width))


def test_symmetric_flags_and_consistent_gt_choice(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny), split="test")], TINY)
    samples = [ds[i] for i in range(len(ds))]
    names = ("bottle", "bowl", "camera", "can", "laptop", "mug")
    for s in samples:
        name = names[int(s["cat_index"])]
        expected = name in ("bottle", "bowl", "can") or (name == "mug" and not bool(s["handle_visible"]))
        assert bool(s["symmetric"]) == expected
    batch = collate(samples)
    # A prediction 40° about the object's y axis away from the GT: symmetric samples take that
    # rotation as their target, the others keep the GT; the rotated NOCS target keeps R·x fixed.
    Ry = torch.as_tensor(rot_y(40.0), dtype=torch.float32)
    R_pred = batch["R"] @ Ry
    R_target, R_k = closest_symmetric_rotation(batch["R"], R_pred, batch["symmetric"])
    err = torch.as_tensor(geodesic_angle_deg(R_target.double().numpy(), R_pred.double().numpy()))
    assert torch.all(err[batch["symmetric"]] < 0.6)
    assert torch.allclose(R_target[~batch["symmetric"]], batch["R"][~batch["symmetric"]])
    nocs_new = rotate_nocs(batch["nocs"], R_k)
    cam_old = torch.einsum("bij,bjhw->bihw", batch["R"], batch["nocs"])
    cam_new = torch.einsum("bij,bjhw->bihw", R_target, nocs_new)
    assert torch.allclose(cam_old, cam_new, atol=1e-5)


def test_augmentation_is_a_function_of_seed_epoch_index(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny))], TINY, seed=3)
    a, b = ds.sample(2), ds.sample(2)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    ds.set_epoch(1)
    c = ds.sample(2)
    assert not np.array_equal(a["rgb_conv"], c["rgb_conv"])
    # Worker processes draw exactly what the main process draws (the imgaug quirk is gone).
    loader = torch.utils.data.DataLoader(ds, batch_size=2, sampler=[2, 5, 2, 5], num_workers=2, collate_fn=collate)
    batches = list(loader)
    assert torch.equal(batches[0]["rgb_conv"][0], torch.from_numpy(c["rgb_conv"]))
    assert torch.equal(batches[0]["rgb_conv"], batches[1]["rgb_conv"])


def test_color_augment_and_mask_noise():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    outs = [color_augment(img, np.random.default_rng(i)) for i in range(20)]
    assert sum(not np.array_equal(o, img) for o in outs) >= 10          # p = 0.8 of changing something
    assert all(o.shape == img.shape and o.dtype == np.uint8 for o in outs)
    with pytest.raises(ValueError, match="uint8"):
        color_augment(img.astype(np.float32), rng)
    mask = np.zeros((20, 20), np.uint8)
    mask[5:15, 5:15] = 1
    noisy = [mask_boundary_noise(mask, np.random.default_rng(i)) for i in range(10)]
    for n in noisy:
        changed = n != mask
        assert not changed[7:13, 7:13].any() and not changed[:3].any()   # only the boundary band moves
    assert any((n != mask).any() for n in noisy)


def test_mixed_sampler_exact_shares_without_drift():
    sampler = MixedSampler([100, 3], [3, 1], samples_per_epoch=40, seed=0)
    idx = sampler.indices()
    assert len(idx) == 40 and (idx < 100).sum() == 30 and (idx >= 100).sum() == 10  # 3:1 even for 3 Real images
    assert set(idx[idx >= 100].tolist()) == {100, 101, 102}
    assert np.array_equal(idx, sampler.indices())
    sampler.set_epoch(1)
    assert not np.array_equal(idx, sampler.indices())
    with pytest.raises(ValueError, match="weights"):
        MixedSampler([10, 10], [1.0], 5)


def test_mixed_sampler_instance_weights_shift_the_draw_but_keep_source_shares():
    # source 0: instances 0-49 weight 1, 50-99 weight 3; source 1 keeps its exact share
    weights = np.r_[np.ones(50), np.full(50, 3.0), np.ones(3)]
    sampler = MixedSampler([100, 3], [3, 1], samples_per_epoch=4000, seed=0, instance_weights=weights)
    idx = sampler.indices()
    assert (idx < 100).sum() == 3000 and (idx >= 100).sum() == 1000
    heavy = ((idx >= 50) & (idx < 100)).sum() / 3000
    assert 0.72 < heavy < 0.78  # 3/4 expected
    assert np.array_equal(idx, sampler.indices())
    plain = MixedSampler([100, 3], [3, 1], samples_per_epoch=4000, seed=0).indices()
    assert 0.45 < ((plain >= 50) & (plain < 100)).sum() / 3000 < 0.55
    with pytest.raises(ValueError, match="instance_weights"):
        MixedSampler([100, 3], [3, 1], 40, instance_weights=np.ones(50))
    with pytest.raises(ValueError, match="instance_weights"):
        MixedSampler([2], [1], 4, instance_weights=np.array([1.0, 0.0]))


def test_class_ids_follow_the_instance_index(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny))], TINY, seed=0)
    ids = ds.class_ids()
    assert ids.shape == (len(ds),) and ids.min() >= 1 and ids.max() <= 6
    for i in (0, len(ds) - 1):
        assert int(ds.sample(i)["class_id"]) == ids[i]


def test_mixing_two_roots(nocs_tiny):
    ds = NocsInstanceDataset([SourceSpec(str(nocs_tiny), weight=3), SourceSpec(str(nocs_tiny), split="test")], TINY)
    assert ds.source_lengths[0] > 0 and ds.source_lengths[1] > 0 and len(ds) == sum(ds.source_lengths)
    s = ds[ds.source_lengths[0]]                                          # the first test-split instance
    assert s["rgb_conv"].shape == (3, 64, 64)


# -- official CAMERA / Real trees -----------------------------------------------------------
def _write_official_image(prefix, kind: str, model: str, cls: int = 6):
    h, w = 480, 640
    rng = np.random.default_rng(0)
    nd.write_color(prefix + "_color.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    mask = np.full((h, w), 255, np.uint8)
    mask[200:280, 300:380] = 1
    yy, xx = np.mgrid[0:h, 0:w]
    nocs = np.stack([(xx - 340) / 200.0, (yy - 240) / 200.0, np.full((h, w), 0.1)], -1)
    nd.write_coord(prefix + "_coord.png", nocs, mask == 1)
    nd.write_mask(prefix + "_mask.png", mask)
    if kind == "camera":  # 3-channel CAMERA depth encoding: G·256 + B, 32001 = none
        depth = np.zeros((h, w, 3), np.uint8)
        depth[..., 1], depth[..., 2] = 700 // 256, 700 % 256
        nd.atomic_write_bytes(prefix + "_depth.png", nd.encode_png(depth))
        rows = [nd.MetaRow(1, cls, model, synset="03797390")]
    else:
        nd.write_depth(prefix + "_depth.png", np.full((h, w), 0.7))
        rows = [nd.MetaRow(1, cls, model)]
    nd.write_meta(prefix + "_meta.txt", rows)
    label = {"class_ids": [cls], "bboxes": np.array([[200, 300, 280, 380]]), "scales": np.array([0.2], np.float32),
             "rotations": np.eye(3, dtype=np.float32)[None], "translations": np.array([[0.0, 0.0, 0.7]], np.float32),
             "instance_ids": [1], "model_list": [model]}
    with open(prefix + "_label.pkl", "wb") as handle:
        pickle.dump(label, handle)


def test_reads_official_camera_and_real_trees(tmp_path):
    root = tmp_path / "NOCS"
    cam = root / "CAMERA"
    (cam / "train" / "00000").mkdir(parents=True)
    _write_official_image(str(cam / "train" / "00000" / "0000"), "camera", "mugA")
    nd.write_list(cam / "train_list.txt", ["train/00000/0000"])
    real = root / "Real"
    (real / "train" / "scene_2").mkdir(parents=True)
    _write_official_image(str(real / "train" / "scene_2" / "0003"), "real", "mug_brown")
    nd.write_list(real / "train_list.txt", ["train/scene_2/0003"])
    with open(real / "mug_handle.pkl", "wb") as handle:
        pickle.dump({"scene_2_res": {3: 0}}, handle)
    (root / "obj_models").mkdir()
    nd.write_mug_meta(root / "obj_models" / "mug_meta.pkl", {"mugA": (np.array([0.1, 0.0, 0.0]), 0.5)})
    pts = np.random.default_rng(1).uniform(-0.3, 0.3, (1024, 3)).astype(np.float32)
    with open(root / "obj_models" / "camera_train.pkl", "wb") as handle:
        pickle.dump({"mugA": pts}, handle)

    camera, realsrc = NocsSource(SourceSpec(str(cam))), NocsSource(SourceSpec(str(real)))
    assert camera.kind == "camera" and camera.intrinsics == CAMERA25
    assert realsrc.kind == "real" and realsrc.intrinsics == REAL275
    assert camera.handle_visible(0, 0) and not realsrc.handle_visible(0, 0)   # mug_handle.pkl: 0 → symmetric
    assert nd.read_depth(camera.prefixes[0] + "_depth.png")[240, 340] == pytest.approx(0.7)
    cfg = SampleConfig(conv_size=None, dino_size=None, out_res=16, train=False, augment=False)
    ds = NocsInstanceDataset([SourceSpec(str(cam)), SourceSpec(str(real))], cfg)
    s_cam, s_real = ds[0], ds[1]
    assert not bool(s_cam["symmetric"]) and bool(s_real["symmetric"])
    # CAMERA mug: NOCS re-centred with mug_meta (x ← 0.5·(x + T0)); Real mug: no entry, unchanged.
    frame = load_frame(camera, 0)
    raw = frame.nocs[240, 340]
    m = s_cam["mask_gt"][0] > 0
    assert np.abs(s_cam["nocs"][2][m]).max() == pytest.approx(0.5 * abs(raw[2]), abs=0.01)
    # Size target from the model points (FS-Net extents), unit-diagonal model → the label's d.
    assert np.allclose(s_cam["size_norm"][0], 2 * np.abs(pts[:, 0]).max())
    test = list(iter_test_images(SourceSpec(str(real))))
    assert len(test) == 1 and test[0].masks.shape == (1, 480, 640) and test[0].handle_visibility.tolist() == [0]


def test_bad_sources_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        NocsSource(SourceSpec(str(tmp_path / "missing")))
    with pytest.raises(FileNotFoundError, match="train_list.txt"):
        NocsSource(SourceSpec(str(tmp_path)))
    with pytest.raises(ValueError, match="kind"):
        SourceSpec(str(tmp_path), kind="nope")
