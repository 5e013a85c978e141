"""Built-in detector: data loading, evaluation maths, a short training run, checkpoints, and `lapose run --detector`."""
import json

import numpy as np
import pytest

from lapose.formats import nocs_dataset as nd
from pipeline.detector import Detector, DetectorConfig, build_maskrcnn
from pipeline.detector.data import DetectionDataset, find_prefixes, load_targets
from pipeline.detector.inference import load_detector_checkpoint, save_detector_checkpoint
from pipeline.detector.train import TrainConfig, evaluate_detector, train_detector
from pipeline.run.detections import InstanceDetection

SMALL = DetectorConfig(backbone="mobilenet_v3_small", fpn_channels=16, returned_stages=2, min_size=64, max_size=128,
                       box_head=32, mask_layers=(16,), anchor_sizes=((8, 16), (16, 32), (32, 64)))


def _dataset(root, n=6, w=80, h=64):
    """NOCS-layout images with two coloured rectangles (bottle, mug) and a distractor."""
    rng = np.random.default_rng(0)
    prefixes = []
    for i in range(n):
        prefix = root / "train" / "00000" / f"{i:04d}"
        prefix.parent.mkdir(parents=True, exist_ok=True)
        rgb = np.full((h, w, 3), 60, np.uint8)
        mask = np.full((h, w), nd.BACKGROUND_ID, np.uint8)
        for inst, (colour, x0) in enumerate([((220, 40, 40), 5), ((40, 220, 60), 45), ((200, 200, 200), 25)], 1):
            y0 = int(rng.integers(5, 30))
            rgb[y0:y0 + 20, x0:x0 + 18] = colour
            mask[y0:y0 + 20, x0:x0 + 18] = inst
        nd.write_color(str(prefix) + "_color.png", rgb)
        nd.write_mask(str(prefix) + "_mask.png", mask)
        nd.write_meta(str(prefix) + "_meta.txt", [nd.MetaRow(1, 1, "b"), nd.MetaRow(2, 6, "m"), nd.MetaRow(3, 0, "d")])
        prefixes.append(str(prefix))
    return prefixes


def test_targets_skip_distractors(tmp_path):
    prefixes = _dataset(tmp_path)
    assert find_prefixes(tmp_path) == prefixes
    rgb, inst = load_targets(prefixes[0])
    assert [c for c, _ in inst] == [1, 6] and rgb.shape == (64, 80, 3)
    image, target = DetectionDataset(prefixes, train=False)[0]
    assert image.shape == (3, 64, 80) and target["labels"].tolist() == [1, 6]
    assert target["boxes"][0, 2] - target["boxes"][0, 0] == 18  # exclusive x2
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no NOCS-layout images"):
        find_prefixes(tmp_path / "empty")


class _Oracle:
    """Returns the ground truth of the image it is given (optionally relabelled, or nothing)."""

    def __init__(self, prefixes, relabel=None, drop=False):
        self.truth = [load_targets(p) for p in prefixes]
        self.relabel, self.drop = relabel, drop

    def detect(self, images):
        (rgb,) = images
        inst = next(i for image, i in self.truth if np.array_equal(image, rgb))
        if self.drop:
            return [[]]
        return [[InstanceDetection(self.relabel or c, np.array([0, 0, 1, 1]), m, 0.9) for c, m in inst]]


def test_evaluation_maths(tmp_path):
    prefixes = _dataset(tmp_path, n=3)
    for det, ap, prec, rec in [(_Oracle(prefixes), 1.0, 1.0, 1.0), (_Oracle(prefixes, relabel=3), 0.0, 0.0, 0.0),
                               (_Oracle(prefixes, drop=True), 0.0, 0.0, 0.0)]:
        m = evaluate_detector(det, prefixes)
        assert m["mask_ap50"] == pytest.approx(ap) and m["precision"] == pytest.approx(prec)
        assert m["recall"] == pytest.approx(rec) and m["instances"] == 6


def test_short_training_checkpoint_and_inference(tmp_path):
    _dataset(tmp_path / "data", n=6)
    report = train_detector(TrainConfig(data=str(tmp_path / "data"), out=str(tmp_path / "det"), epochs=1,
                                        batch_size=2, lr=0.005, image_size=64, val_fraction=0.34, model=SMALL))
    assert report.steps == 2 and report.val_images == 2 and "mask_ap50" in report.metrics
    ckpt = tmp_path / "det" / "detector.pt"
    evaluation = json.loads((tmp_path / "det" / "eval.json").read_text())
    assert evaluation["train_images"] == 4 and "detector:" in report.text()
    det = Detector.from_checkpoint(ckpt)
    out = det.detect([np.zeros((64, 80, 3), np.uint8), np.full((50, 70, 3), 200, np.uint8)])
    assert len(out) == 2 and all(isinstance(x, InstanceDetection) for dets in out for x in dets)
    for dets, shape in zip(out, [(64, 80), (50, 70)]):
        assert all(d.mask.shape == shape and 1 <= d.class_id <= 6 for d in dets)


def test_checkpoint_round_trip_and_rejection(tmp_path):
    model = build_maskrcnn(SMALL).eval()
    save_detector_checkpoint(tmp_path / "d.pt", model, SMALL, {"mask_ap50": 0.5})
    loaded, cfg, obj = load_detector_checkpoint(tmp_path / "d.pt")
    assert cfg == SMALL and obj["metrics"]["mask_ap50"] == 0.5
    a = {k: v for k, v in model.state_dict().items()}
    b = loaded.state_dict()
    assert all(np.allclose(a[k].float().numpy(), b[k].float().numpy(), atol=2e-3, rtol=2e-3) for k in a)
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a lapose detector checkpoint"):
        load_detector_checkpoint(tmp_path / "junk.pt")


def test_lapose_run_with_detector(tmp_path, tiny_checkpoint, capsys):
    from lapose.cli.main import main

    model = build_maskrcnn(SMALL).eval()
    save_detector_checkpoint(tmp_path / "d.pt", model, SMALL)
    prefixes = _dataset(tmp_path / "seq", n=3)
    (tmp_path / "seq" / "train" / "00000" / "camera.json").write_text(json.dumps(
        {"K": [[80, 0, 39.5], [0, 80, 31.5], [0, 0, 1]], "width": 80, "height": 64}))
    rc = main(["run", str(tmp_path / "seq" / "train" / "00000"), "--out", str(tmp_path / "out"), "--ckpt",
               tiny_checkpoint, "--detector", str(tmp_path / "d.pt"), "--min-score", "0", "--progress", "none"])
    assert rc == 0 and "3/3 frames done" in capsys.readouterr().out
    assert len((tmp_path / "out" / "poses.jsonl").read_text().splitlines()) == len(prefixes)
