"""Bounding boxes (lapose.geometry.boxes)."""
import numpy as np

from lapose import geometry as g


def test_boxes():
    corners = g.box_corners([1, 2, 3])
    assert corners.shape == (8, 3) and np.allclose(corners.max(0), [0.5, 1, 1.5])
    assert len(g.BOX_EDGES) == 12
    for i, j in g.BOX_EDGES:
        assert np.count_nonzero(corners[i] - corners[j]) == 1
    uv = g.project_box(np.eye(3), [0, 0, 2], [0.2, 0.2, 0.2], g.CAMERA25.K)
    assert np.allclose(uv.mean(0), [319.5, 239.5], atol=1e-6)
    mask = np.zeros((10, 10), bool); mask[2:5, 3:7] = True
    assert g.mask_to_bbox(mask).tolist() == [2, 3, 5, 7]
    assert g.mask_to_bbox(np.zeros((3, 3))) is None
