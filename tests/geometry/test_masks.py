"""extend_values: a NOCS map carried to the mask pixels its silhouette does not cover."""
import numpy as np
import pytest

from lapose.geometry import extend_values


def test_fills_from_the_nearest_known_pixels():
    values = np.zeros((9, 12, 3), np.float32)
    known = np.zeros((9, 12), bool)
    known[:, :4] = True
    values[:, :4] = np.arange(9, dtype=np.float32)[:, None, None]   # each row its own value
    values[:, 4:] = -7.0                                             # garbage outside the known part
    region = np.zeros_like(known)
    region[2:7, 2:10] = True
    out = extend_values(values, known, region)
    assert out.dtype == np.float32
    # Rows far from the top and bottom of the known block get exactly their row's value.
    np.testing.assert_allclose(out[2:7, 4:10, 0], np.repeat(np.arange(2, 7, dtype=np.float32)[:, None], 6, 1),
                               atol=1.0)
    np.testing.assert_array_equal(out[known], values[known])            # known pixels untouched
    np.testing.assert_array_equal(out[~region & ~known], values[~region & ~known])   # outside the region too


def test_constant_known_value_is_copied_exactly_even_across_a_gap():
    values = np.zeros((10, 10, 3))
    known = np.zeros((10, 10), bool)
    known[0:3, 0:3] = True
    values[known] = [0.1, -0.2, 0.3]
    region = np.zeros_like(known)
    region[7:10, 7:10] = True            # does not touch the known pixels
    out = extend_values(values, known, region)
    np.testing.assert_allclose(out[region], np.tile([0.1, -0.2, 0.3], (9, 1)))
    assert np.all(out[3:7, 3:7] == 0.0)  # the gap is outside the region: unchanged


def test_nothing_known_or_nothing_to_do():
    values = np.random.default_rng(0).random((4, 5, 3))
    region = np.ones((4, 5), bool)
    np.testing.assert_array_equal(extend_values(values, np.zeros((4, 5), bool), region), values)
    np.testing.assert_array_equal(extend_values(values, region, region), values)


def test_bad_shapes():
    with pytest.raises(ValueError, match="one size"):
        extend_values(np.zeros((4, 5)), np.zeros((4, 5), bool), np.zeros((4, 5), bool))
    with pytest.raises(ValueError, match="one size"):
        extend_values(np.zeros((4, 5, 3)), np.zeros((4, 6), bool), np.zeros((4, 5), bool))
