"""Crop windows, DZI, the affine warp and the 2D-coordinate map."""
import numpy as np
import pytest

from lapose.data.crop import (box_wh, coord_2d_map, crop_and_resize, crop_coord_2d, dzi_crop, inference_crop,
                              square_window, window_cap)


@pytest.mark.parametrize("bbox,expected", [
    # box 100 (h) × 150 (w) → side (150//40+1)·40 = 160 centred on (225, 150)
    ([100, 150, 200, 300], (225.0, 150.0, 160)),
    # near the top-left corner: the 80-px window is shifted inside the frame
    ([0, 0, 50, 60], (40.0, 40.0, 80)),
    # bottom-right corner
    ([430, 600, 480, 640], (600.0, 440.0, 80)),
    # huge box: side capped at 440 for 640×480, shifted to fit
    ([0, 0, 480, 640], (320.0, 240.0, 440)),
    # exact multiple of 40 still rounds up (official rule)
    ([0, 0, 40, 40], (40.0, 40.0, 80)),
])
def test_square_window_matches_official_rule_at_640x480(bbox, expected):
    assert square_window(bbox, 640, 480) == expected


def test_window_cap_generalises_440():
    assert window_cap(640, 480) == 440
    assert window_cap(1920, 1080) == 1040
    assert window_cap(480, 640) == 440  # portrait
    assert window_cap(30, 30) == 40


def test_inference_crop_and_box_size():
    crop = inference_crop([100, 150, 200, 300], 640, 480)
    assert crop.center == (225.0, 150.0) and crop.size == 240.0 and crop.box_wh == (150.0, 100.0)
    assert inference_crop([0, 0, 480, 640], 640, 480).size == 640.0  # 1.5·440 capped at 640
    assert box_wh([-10, -5, 100, 700], 640, 480) == (640.0, 100.0)  # clipped to the frame
    with pytest.raises(ValueError, match="empty"):
        inference_crop([10, 10, 10, 20], 640, 480)
    with pytest.raises(ValueError, match=r"\[y1, x1, y2, x2\]"):
        inference_crop([1, 2, 3], 640, 480)


def test_dzi_ranges_and_reproducibility():
    bbox = [100, 150, 200, 300]
    cx, cy, side = square_window(bbox, 640, 480)
    crops = [dzi_crop(bbox, 640, 480, np.random.default_rng(s)) for s in range(300)]
    sizes = np.array([c.size for c in crops])
    centers = np.array([c.center for c in crops])
    assert sizes.min() >= 0.75 * 1.5 * side - 1e-9 and sizes.max() <= 1.25 * 1.5 * side + 1e-9
    assert sizes.max() - sizes.min() > 0.4 * 1.5 * side  # actually spread
    assert np.abs(centers - [cx, cy]).max() <= 0.25 * side + 1e-9
    assert np.abs(centers - [cx, cy]).max() > 0.2 * side
    a, b = dzi_crop(bbox, 640, 480, np.random.default_rng(5)), dzi_crop(bbox, 640, 480, np.random.default_rng(5))
    assert a == b


def test_crop_and_resize_is_the_expected_affine():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    # S = out: a pure shift by c − S/2
    out = crop_and_resize(img, (200.0, 150.0), 64, 64)
    np.testing.assert_array_equal(out, img[150 - 32:150 + 32, 200 - 32:200 + 32])
    # S = 2·out: every second pixel (nearest)
    out = crop_and_resize(img, (200.0, 150.0), 128, 64)
    np.testing.assert_array_equal(out, img[86:214:2, 136:264:2])
    # outside the frame is 0
    out = crop_and_resize(img, (10.0, 10.0), 64, 64)
    assert (out[:22, :22] == 0).all() and out.dtype == np.uint8
    mask = np.zeros((480, 640), bool)
    mask[100:200, 100:200] = True
    m = crop_and_resize(mask, (150.0, 150.0), 200, 50)
    # dst pixel u samples src 50 + 4u (nearest), so rows/cols 13..37 are inside the square
    assert m.dtype == bool and m.shape == (50, 50)
    np.testing.assert_array_equal(m, mask[50:250:4, 50:250:4])
    assert m[13:38, 13:38].all() and m.sum() == 25 * 25
    many = crop_and_resize(rng.random((480, 640, 6)).astype(np.float32), (300.0, 200.0), 90, 45)
    assert many.shape == (45, 45, 6) and many.dtype == np.float32


def test_coord_2d_map():
    c2d = coord_2d_map(640, 480)
    assert c2d.shape == (480, 640, 2) and c2d.dtype == np.float32
    np.testing.assert_allclose(c2d[0, 0], [-1, -1])
    np.testing.assert_allclose(c2d[-1, -1], [1, 1])
    np.testing.assert_allclose(c2d[240, 320], [(320 - 319.5) / 319.5, (240 - 239.5) / 239.5], rtol=1e-6)
    crop = crop_coord_2d(640, 480, (200.0, 150.0), 64, 64)
    np.testing.assert_array_equal(crop, c2d[118:182, 168:232])
    edge = crop_coord_2d(640, 480, (0.0, 0.0), 64, 64)
    assert (edge[:32, :32] == 0).all()


def test_instance_inputs_share_one_crop():
    from lapose.data.crop import instance_inputs

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    mask = np.zeros((480, 640), bool)
    mask[100:200, 150:300] = True
    crop = inference_crop([100, 150, 200, 300], 640, 480)
    out = instance_inputs(rgb, mask, crop, out_res=16, conv_size=64, dino_size=112, scale_size=32)
    shapes = {k: v.shape for k, v in out.items()}
    assert shapes == {"coord2d": (2, 16, 16), "mask": (1, 16, 16), "crop_center": (2,), "crop_size": (),
                      "box_wh": (2,), "rgb_conv": (3, 64, 64), "rgb_dino": (3, 112, 112), "scale_crop": (3, 32, 32)}
    assert all(v.dtype == np.float32 for v in out.values())
    # the C2D value at the map centre is the normalised crop centre (225, 150)
    np.testing.assert_allclose(out["coord2d"][:, 8, 8], [(225 - 319.5) / 319.5, (150 - 239.5) / 239.5], rtol=1e-6)
    # the crop is 240 px for a 150×100 box: mask covers 150/240 of the width
    assert out["mask"][0, 8].sum() == 10 and out["mask"][0, :, 8].sum() in (6, 7)
    # ImageNet normalisation of the RGB crop (pixel at the crop centre)
    centre = rgb[150, 225] / 255.0
    np.testing.assert_allclose(out["rgb_conv"][:, 32, 32], (centre - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225],
                               rtol=1e-5)
    assert "rgb_dino" not in instance_inputs(rgb, mask, crop, 16, 64, None)
