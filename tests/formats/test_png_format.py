"""The numpy PNG encoder writes files OpenCV reads bit-exactly."""
import struct
import zlib

import cv2
import numpy as np
import pytest

from lapose.formats.png import PngDecodeError, _chunk, decode_png, encode_png


@pytest.mark.parametrize("shape,dtype", [((5, 7), np.uint8), ((5, 7, 3), np.uint8), ((4, 3, 4), np.uint8),
                                         ((6, 5), np.uint16), ((2, 3, 3), np.uint16)])
def test_opencv_reads_exactly(tmp_path, shape, dtype):
    rng = np.random.default_rng(0)
    image = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    path = tmp_path / "x.png"
    path.write_bytes(encode_png(image))
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        back = back[..., [2, 1, 0, 3][: image.shape[2]]]  # file RGB(A) -> cv2 BGR(A)
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, image)


def test_bad_input():
    with pytest.raises(ValueError, match="uint8 or uint16"):
        encode_png(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="shape"):
        encode_png(np.zeros((2, 2, 2), np.uint8))


@pytest.mark.parametrize("shape,dtype", [((5, 7), np.uint8), ((5, 7, 3), np.uint8), ((4, 3, 4), np.uint8),
                                         ((6, 5), np.uint16), ((2, 3, 3), np.uint16)])
def test_decode_round_trip(shape, dtype):
    rng = np.random.default_rng(1)
    image = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    back = decode_png(encode_png(image))
    assert back.dtype == dtype and back.shape == image.shape
    np.testing.assert_array_equal(back, image)


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (3, np.uint8), (4, np.uint8), (1, np.uint16),
                                            (3, np.uint16)])
def test_decode_reads_what_opencv_writes(tmp_path, channels, dtype):
    """OpenCV picks row filters per row (Sub, Up, Average, Paeth on smooth and noisy content)."""
    rng = np.random.default_rng(2)
    h, w = 37, 41
    ramp = (np.add.outer(np.arange(h), np.arange(w)) * (np.iinfo(dtype).max // (h + w))).astype(dtype)
    noise = rng.integers(0, np.iinfo(dtype).max, size=(h, w), endpoint=True).astype(dtype)
    gray = np.where(np.arange(h)[:, None] < h // 2, ramp, noise).astype(dtype)   # smooth top, noisy bottom
    image = gray if channels == 1 else np.stack([np.roll(gray, k, axis=1) for k in range(channels)], axis=2)
    path = tmp_path / "cv.png"
    bgr = image if channels == 1 else image[..., [2, 1, 0, 3][:channels]]
    assert cv2.imwrite(str(path), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    data = path.read_bytes()
    back = decode_png(data)
    np.testing.assert_array_equal(back, image)


def test_decode_uses_every_filter():
    """Rows filtered by hand with each of the five filters decode to the original."""
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, size=(5, 6, 3), endpoint=False).astype(np.uint8)
    h, stride, bpp = 5, 18, 3
    raw = image.reshape(h, stride).astype(np.int32)
    lines = []
    for y in range(h):
        prior = raw[y - 1] if y else np.zeros(stride, np.int32)
        left = np.concatenate([np.zeros(bpp, np.int32), raw[y, :-bpp]])
        upper_left = np.concatenate([np.zeros(bpp, np.int32), prior[:-bpp]])
        p = left + prior - upper_left
        pa, pb, pc = np.abs(p - left), np.abs(p - prior), np.abs(p - upper_left)
        paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prior, upper_left))
        predictor = [0, left, prior, (left + prior) // 2, paeth][y]
        lines.append(np.concatenate([[y], (raw[y] - predictor) % 256]).astype(np.uint8))
    header = struct.pack(">IIBBBBB", 6, h, 8, 2, 0, 0, 0)
    idat = zlib.compress(np.concatenate(lines).tobytes())
    data = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")
    np.testing.assert_array_equal(decode_png(data), image)


def test_decode_bad_input():
    with pytest.raises(PngDecodeError, match="signature"):
        decode_png(b"GIF89a....")
    header = struct.pack(">IIBBBBB", 2, 2, 8, 3, 0, 0, 0)   # palette
    with pytest.raises(PngDecodeError, match="colour type 3"):
        decode_png(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(b"\0" * 6)))
    good = encode_png(np.zeros((3, 3), np.uint8))
    with pytest.raises(PngDecodeError):
        decode_png(good[:40])
