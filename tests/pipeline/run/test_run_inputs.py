"""Frame listing and decoding: natural sort, folders, globs, video, EXR/16-bit, corrupt files."""
import numpy as np
import pytest

from pipeline.run.inputs import FrameReader, FrameReadError, list_frames, natural_key, read_image


def _png(path, value=100, size=(12, 10), dtype=np.uint8):
    import cv2

    img = np.full((size[1], size[0], 3), value, dtype)
    assert cv2.imwrite(str(path), img)


def test_natural_sort_and_aux_files_skipped(tmp_path):
    for name in ("f10.png", "f2.png", "f1.png", "f2_depth.png", "f2_coord.png", "f3_mask.png", "notes.txt"):
        (tmp_path / name).write_bytes(b"") if name.endswith(".txt") else _png(tmp_path / name)
    frames = list_frames(tmp_path)
    assert [f.name for f in frames] == ["f1", "f2", "f10"]
    assert [f.index for f in frames] == [0, 1, 2]
    assert sorted(["a10", "a2", "a1"], key=natural_key) == ["a1", "a2", "a10"]


def test_glob_and_subfolder(tmp_path):
    (tmp_path / "rgb").mkdir()
    for i in (3, 1, 20):
        _png(tmp_path / "rgb" / f"{i:06d}.png")
    assert [f.name for f in list_frames(tmp_path)] == ["000001", "000003", "000020"]  # BOP rgb/ layout
    assert len(list_frames(str(tmp_path / "rgb" / "*.png"))) == 3


def test_errors_missing_and_empty(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_frames(tmp_path / "nope")
    with pytest.raises(ValueError, match="holds no image files"):
        list_frames(tmp_path)
    with pytest.raises(ValueError, match="matches no image files"):
        list_frames(str(tmp_path / "*.png"))


def test_corrupt_image_raises_frame_read_error(tmp_path):
    _png(tmp_path / "good.png")
    data = (tmp_path / "good.png").read_bytes()
    (tmp_path / "bad.png").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    assert read_image(str(tmp_path / "good.png")).shape == (10, 12, 3)
    for name in ("bad.png", "junk.png"):
        with pytest.raises(FrameReadError):
            read_image(str(tmp_path / name))


def test_exr_and_16bit_are_converted_to_uint8(tmp_path):
    import cv2
    import OpenImageIO as oiio

    _png(tmp_path / "deep.png", value=65535, dtype=np.uint16)
    assert read_image(str(tmp_path / "deep.png")).max() == 255
    linear = np.full((4, 5, 3), 0.214, np.float32)  # sRGB ≈ 0.5
    out = oiio.ImageOutput.create(str(tmp_path / "lin.exr"))
    out.open(str(tmp_path / "lin.exr"), oiio.ImageSpec(5, 4, 3, "half"))
    out.write_image(linear)
    out.close()
    rgb = read_image(str(tmp_path / "lin.exr"))
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 5, 3)
    assert abs(int(rgb[0, 0, 0]) - 128) <= 2
    gray = np.full((6, 7), 40, np.uint8)
    cv2.imwrite(str(tmp_path / "gray.png"), gray)
    assert read_image(str(tmp_path / "gray.png")).shape == (6, 7, 3)


def test_video_frames_in_order(tmp_path):
    import cv2

    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (32, 24))
    for i in range(7):
        writer.write(np.full((24, 32, 3), 30 * i, np.uint8))
    writer.release()
    frames = list_frames(path)
    assert len(frames) == 7 and frames[3].video_frame == 3 and frames[3].label.endswith("#3")
    with FrameReader() as reader:
        means = [reader.read(f).mean() for f in frames]
        again = reader.read(frames[2]).mean()  # backwards: reopens
    assert np.all(np.diff(means) > 0) and abs(again - means[2]) < 1e-6
