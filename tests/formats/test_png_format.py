"""The numpy PNG encoder writes files OpenCV reads bit-exactly."""
import cv2
import numpy as np
import pytest

from lapose.formats.png import encode_png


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
