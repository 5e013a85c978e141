"""masks/NNNNNN.png: one 16-bit track-id image per frame, overlaps to the higher score."""
import cv2
import numpy as np
import pytest

from lapose.formats.instance_masks import (InstanceMaskError, mask_path, read_frame_masks, remove_frame_masks,
                                           write_frame_masks)


def _disc(h, w, cy, cx, r):
    yy, xx = np.mgrid[:h, :w]
    return (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r


def test_round_trip_and_overlap_goes_to_the_higher_score(tmp_path):
    a, b = _disc(40, 60, 20, 20, 12), _disc(40, 60, 20, 30, 12)
    path = write_frame_masks(tmp_path, 7, {3: a, 300: b}, {3: 0.9, 300: 0.4})
    assert path == tmp_path / "masks" / "000007.png" == mask_path(tmp_path, 7)
    ids = read_frame_masks(tmp_path, 7, size_hw=(40, 60))
    assert ids.dtype == np.uint16 and ids.shape == (40, 60)
    np.testing.assert_array_equal(ids == 3, a)                 # the higher score keeps all of its mask
    np.testing.assert_array_equal(ids == 300, b & ~a)          # the lower one the rest
    assert np.all(ids[~(a | b)] == 0)
    # An ordinary 16-bit PNG: OpenCV reads the same ids.
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), ids)


def test_empty_frame_and_missing_file(tmp_path):
    write_frame_masks(tmp_path, 0, {}, {}, size_hw=(5, 6))
    assert not read_frame_masks(tmp_path, 0).any()
    assert read_frame_masks(tmp_path, 1) is None


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="16-bit"):
        write_frame_masks(tmp_path, 0, {70000: np.ones((2, 2), bool)}, {})
    with pytest.raises(ValueError, match="one \\(H, W\\) size"):
        write_frame_masks(tmp_path, 0, {1: np.ones((2, 2), bool), 2: np.ones((3, 2), bool)}, {})
    with pytest.raises(ValueError, match="one \\(H, W\\) size"):
        write_frame_masks(tmp_path, 0, {}, {})
    assert not (tmp_path / "masks").exists()                   # nothing written
    write_frame_masks(tmp_path, 2, {1: np.ones((4, 4), bool)}, {})
    with pytest.raises(InstanceMaskError, match="000002.png: 4x4 pixels, the frame is 6x5"):
        read_frame_masks(tmp_path, 2, size_hw=(5, 6))
    cv2.imwrite(str(mask_path(tmp_path, 3)), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InstanceMaskError, match="000003.png: expected a one-channel 16-bit PNG"):
        read_frame_masks(tmp_path, 3)
    mask_path(tmp_path, 4).write_bytes(b"not a png")
    with pytest.raises(InstanceMaskError, match="000004.png: not a PNG"):
        read_frame_masks(tmp_path, 4)


def test_remove_frame_masks_removes_only_the_given_frames(tmp_path):
    for f in (0, 1, 2):
        write_frame_masks(tmp_path, f, {}, {}, size_hw=(2, 2))
    (tmp_path / "masks" / "notes.txt").write_text("mine")
    assert remove_frame_masks(tmp_path, [0, 2, 5]) == 2
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["000001.png", "notes.txt"]
