"""Category table (lapose.categories): lookup, symmetry flags, mean sizes."""
import numpy as np
import pytest

from lapose import categories as cats


def test_categories():
    assert cats.category(1).name == "bottle" and cats.category("mug").class_id == 6
    assert cats.category("MUG").index == 5
    with pytest.raises(ValueError, match="bottle, bowl"):
        cats.category("chair")
    with pytest.raises(ValueError):
        cats.category(0)
    assert cats.is_symmetric("can") and not cats.is_symmetric("camera")
    assert cats.is_symmetric("mug", handle_visible=False) and not cats.is_symmetric("mug")
    assert abs(cats.mean_diagonal("bottle") - 0.2528) < 1e-3
    assert np.allclose(np.linalg.norm(cats.mean_size_table(normalised=True), axis=1), 1)
