"""Fixtures for the ``lapose run`` tests: a tiny synthetic sequence and a random tiny checkpoint."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lapose.categories import CATEGORIES
from lapose.formats.coco import rle_encode

WIDTH, HEIGHT = 160, 120
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]


def make_sequence(root: Path, frames: int = 6, objects: int = 2, name: str = "frame_{i}.png") -> dict:
    """Frames with moving coloured boxes (one per object), camera.json, and COCO detections from their masks.

    Returns {"frames": folder, "detections": COCO json path, "masks": [[mask per object] per frame]}.
    """
    import cv2

    folder = root / "seq"
    folder.mkdir(parents=True)
    (folder / "camera.json").write_text(json.dumps({"K": K, "width": WIDTH, "height": HEIGHT}))
    specs = [(1, 10, 30, (200, 50, 50)), (6, 85, 40, (50, 200, 80)), (4, 50, 10, (60, 60, 220))][:objects]
    images, anns, all_masks = [], [], []
    for i in range(frames):
        img = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
        masks = []
        for cid, x0, y0, colour in specs:
            m = np.zeros((HEIGHT, WIDTH), np.uint8)
            cv2.rectangle(m, (x0 + 2 * i, y0), (x0 + 2 * i + 28, y0 + 38), 1, -1)
            mask = m.astype(bool)
            img[mask] = colour
            masks.append(mask)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": cid, "score": 0.9,
                         "segmentation": rle_encode(mask)})
        cv2.imwrite(str(folder / name.format(i=i)), img[..., ::-1])
        images.append({"id": i + 1, "file_name": name.format(i=i), "width": WIDTH, "height": HEIGHT})
        all_masks.append(masks)
    cats = [{"id": k + 1, "name": n} for k, n in enumerate(CATEGORIES)]
    det_path = root / "detections.json"
    det_path.write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))
    return {"frames": folder, "detections": det_path, "masks": all_masks}


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> str:
    """A randomly initialised ``tiny`` LaPose checkpoint with a scale net (untrained)."""
    from lapose.model.inference import write_random_checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return write_random_checkpoint(str(path), "tiny", with_scale_net=True, seed=0)


@pytest.fixture()
def sequence(tmp_path) -> dict:
    return make_sequence(tmp_path)


@pytest.fixture()
def seq_factory():
    """The :func:`make_sequence` function, for tests that need other sizes or names."""
    return make_sequence


@pytest.fixture()
def make_seq():
    """:func:`make_sequence` itself, for tests that need other frame counts."""
    return make_sequence
