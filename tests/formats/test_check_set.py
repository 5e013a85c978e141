"""The real-photograph check set (examples/real_photos): its boxes file, photos, and the bench's scoring."""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from lapose.formats.check_set import read_check_set
from lapose.formats.detections import InstanceDetection
from lapose.formats.image import read_image

REPO = Path(__file__).resolve().parents[2]
CHECK_SET = REPO / "examples" / "real_photos" / "boxes.json"


def test_bundled_check_set_is_valid_small_and_documented():
    photos = read_check_set(CHECK_SET)
    assert len(photos) >= 5 and sum(len(p.objects) for p in photos) >= 6
    for photo in photos:
        rgb = read_image(photo.path)  # grayscale photos come back as RGB, as lapose run reads them
        assert rgb.shape == (photo.size[1], photo.size[0], 3) and rgb.dtype == np.uint8
        assert photo.licence and photo.source
    folder = CHECK_SET.parent
    assert sum(f.stat().st_size for f in folder.iterdir()) < 3_000_000
    readme = (folder / "README.md").read_text()
    assert all(Path(p.path).name in readme for p in photos)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="other"), "expected"),
    (lambda d: d["photos"][0].update(file="missing.png"), "does not exist"),
    (lambda d: d["photos"][0]["objects"][0].update(category="cup"), "not one of"),
    (lambda d: d["photos"][0]["objects"][0].update(box=[10, 10, 5, 20]), "empty or outside"),
    (lambda d: d["photos"][0]["objects"][0].update(box=[0, 0, 900, 20]), "empty or outside"),
    (lambda d: d["photos"][0].update(size=[600]), "'size' must be"),
    (lambda d: d["photos"][0].pop("licence"), "missing 'licence'"),
])
def test_malformed_check_set_is_rejected_with_the_photo_named(tmp_path, edit, message):
    data = json.loads(CHECK_SET.read_text())
    shutil.copy(CHECK_SET.parent / data["photos"][0]["file"], tmp_path)
    edit(data)
    (tmp_path / "boxes.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as info:
        read_check_set(tmp_path / "boxes.json")
    assert "boxes.json" in str(info.value)


def test_bench_scoring_needs_right_category_iou_and_score():
    sys.path.insert(0, str(REPO / "bench"))
    from bench_real_photos import score_photo

    photo = read_check_set(CHECK_SET)[0]  # coffee.png: one mug at x 172..414, y 17..300
    x1, y1, x2, y2 = (int(v) for v in photo.objects[0].box)
    mask = np.zeros((photo.size[1], photo.size[0]), bool)
    box = np.array([y1 + 10, x1 + 10, y2, x2])  # [y1, x1, y2, x2], IoU ~0.9

    def rows(class_id, score):
        return score_photo(photo, [InstanceDetection(class_id, box, mask, score)], min_score=0.3)

    assert rows(6, 0.8)[0]["found"] and rows(6, 0.8)[0]["best_same_category"]["iou"] > 0.85
    assert not rows(1, 0.8)[0]["found"] and rows(1, 0.8)[0]["best_any_category"]["category"] == "bottle"
    assert not rows(6, 0.2)[0]["found"]  # below --min-score


def test_bundled_detector_runs_on_every_photo():
    """The real photographs through the bundled detector: well-formed instances of the frame's size."""
    import torch

    from pipeline.detector import Detector

    torch.set_num_threads(1)
    detector = Detector.from_checkpoint(REPO / "models" / "detector_default.pt")
    photos = read_check_set(CHECK_SET)
    for photo, dets in zip(photos, detector.detect([read_image(p.path) for p in photos])):
        assert all(d.mask.shape == (photo.size[1], photo.size[0]) and 1 <= d.class_id <= 6 for d in dets)
