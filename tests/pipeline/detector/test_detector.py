"""Built-in detector: data loading, evaluation maths, a short training run, checkpoints, and `lapose run --detector`."""
import json

import numpy as np
import pytest

from lapose.formats import nocs_dataset as nd
from pipeline.detector import Detector, DetectorConfig, build_maskrcnn
from pipeline.detector.data import DetectionDataset, find_prefixes, load_targets
from pipeline.detector.inference import load_detector_checkpoint, save_detector_checkpoint
from pipeline.detector.evaluate import evaluate_detector
from pipeline.detector.train import DetectorTrainConfig as TrainConfig, train_detector
from lapose.formats.detections import InstanceDetection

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
    """Returns the ground truth of the image it is given (optionally relabelled, shifted, or nothing)."""

    def __init__(self, prefixes, relabel=None, drop=False, shift=0, score=0.9):
        self.truth = [load_targets(p) for p in prefixes]
        self.relabel, self.drop, self.shift, self.score = relabel, drop, shift, score

    def detect(self, images):
        (rgb,) = images
        inst = next(i for image, i in self.truth if np.array_equal(image, rgb))
        if self.drop:
            return [[]]
        return [[InstanceDetection(self.relabel or c, np.array([0, 0, 1, 1]), np.roll(m, self.shift, axis=1),
                                   self.score) for c, m in inst]]


def test_coco_evaluation(tmp_path):
    """pycocotools' figures for perfect, wrong-class, missing, shifted and low-score detections."""
    prefixes = _dataset(tmp_path, n=3)
    perfect = evaluate_detector(_Oracle(prefixes), prefixes)
    assert perfect["instances"] == 6 and perfect["detections"] == 6
    for kind in ("box", "mask"):
        m = perfect[kind]
        assert (m["AP"], m["AP50"], m["AP75"]) == (pytest.approx(1.0), pytest.approx(1.0), pytest.approx(1.0))
        assert set(m["per_class"]) == {"bottle", "mug"} and m["per_class"]["mug"]["AP50"] == pytest.approx(1.0)
        assert m["at_min_score"]["precision"] == 1.0 and m["at_min_score"]["recall"] == 1.0
    wrong = evaluate_detector(_Oracle(prefixes, relabel=3), prefixes)
    assert wrong["mask"]["AP50"] == 0.0 and wrong["mask"]["at_min_score"]["precision"] == 0.0
    assert set(wrong["mask"]["per_class"]) == {"bottle", "mug"}  # camera has no ground truth: not averaged
    missing = evaluate_detector(_Oracle(prefixes, drop=True), prefixes)
    assert missing["box"]["AP"] == 0.0 and missing["box"]["at_min_score"]["recall"] == 0.0
    # 18-px-wide boxes shifted by 6 px: IoU 12/24 = 0.5, a hit at AP50 but not at AP75.
    shifted = evaluate_detector(_Oracle(prefixes, shift=6), prefixes)
    assert shifted["mask"]["AP50"] == pytest.approx(1.0) and shifted["mask"]["AP75"] == 0.0
    assert 0.0 < shifted["mask"]["AP"] < 0.2
    # Below --min-score the detections still count for AP, but not for precision/recall at the threshold.
    faint = evaluate_detector(_Oracle(prefixes, score=0.1), prefixes, min_score=0.3)
    assert faint["mask"]["AP50"] == pytest.approx(1.0) and faint["mask"]["at_min_score"]["recall"] == 0.0


def test_eval_detector_command(tmp_path, capsys):
    from pipeline.cli.main import main

    _dataset(tmp_path / "data", n=4)
    save_detector_checkpoint(tmp_path / "d.pt", build_maskrcnn(SMALL).eval(), SMALL)
    rc = main(["eval-detector", "--ckpt", str(tmp_path / "d.pt"), "--data", str(tmp_path / "data"),
               "--out", str(tmp_path / "ev"), "--val-fraction", "0.5", "--threads", "1"])
    assert rc == 0 and "box : AP" in capsys.readouterr().out
    report = json.loads((tmp_path / "ev" / "detector_metrics.json").read_text())
    assert report["images"] == 2 and report["split"] == {"val_fraction": 0.5, "seed": 0}
    for kind in ("box", "mask"):
        assert set(report[kind]) >= {"AP", "AP50", "AP75", "per_class", "at_min_score"}
        assert report[kind]["at_min_score"]["min_score"] == 0.3
        assert all(v is None or 0.0 <= v <= 1.0 for v in (report[kind]["AP"], report[kind]["AP50"]))
    # Bad input: a clear error and nothing written.
    for argv, message in [(["--ckpt", str(tmp_path / "nope.pt")], "does not exist"),
                          (["--ckpt", str(tmp_path / "d.pt"), "--min-score", "2"], "--min-score must be in"),
                          (["--ckpt", str(tmp_path / "d.pt"), "--val-fraction", "1.5"], "--val-fraction must be")]:
        rc = main(["eval-detector", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "bad"), *argv])
        assert rc == 2 and message in capsys.readouterr().err and not (tmp_path / "bad").exists()
    (tmp_path / "junk.pt").write_bytes(b"junk")
    rc = main(["eval-detector", "--ckpt", str(tmp_path / "junk.pt"), "--data", str(tmp_path / "data"),
               "--out", str(tmp_path / "bad")])
    assert rc == 2 and "not a lapose detector checkpoint" in capsys.readouterr().err


def test_short_training_checkpoint_and_inference(tmp_path):
    _dataset(tmp_path / "data", n=6)
    report = train_detector(TrainConfig(data=str(tmp_path / "data"), out=str(tmp_path / "det"), epochs=1,
                                        batch_size=2, lr=0.005, image_size=64, val_fraction=0.34, model=SMALL))
    assert report.steps == 2 and report.val_images == 2 and "AP50" in report.metrics["mask"]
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
    from pipeline.cli.main import main

    model = build_maskrcnn(SMALL).eval()
    save_detector_checkpoint(tmp_path / "d.pt", model, SMALL)
    prefixes = _dataset(tmp_path / "seq", n=3)
    (tmp_path / "seq" / "train" / "00000" / "camera.json").write_text(json.dumps(
        {"K": [[80, 0, 39.5], [0, 80, 31.5], [0, 0, 1]], "width": 80, "height": 64}))
    rc = main(["run", str(tmp_path / "seq" / "train" / "00000"), "--out", str(tmp_path / "out"), "--ckpt",
               tiny_checkpoint, "--detector", str(tmp_path / "d.pt"), "--min-score", "0", "--progress", "none"])
    assert rc == 0 and "3/3 frames done" in capsys.readouterr().out
    assert len((tmp_path / "out" / "poses.jsonl").read_text().splitlines()) == len(prefixes)


def _randomise_norms(model, seed=0):
    """Non-trivial BatchNorm statistics and affine terms, so a wrong fold shows in the outputs."""
    import torch

    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)
    return model


def test_fold_batchnorm_keeps_outputs_and_skips_training_norms():
    import copy

    import torch

    from pipeline.detector.inference import fold_batchnorm

    model = _randomise_norms(build_maskrcnn(SMALL)).eval()
    folded = copy.deepcopy(model)
    n = fold_batchnorm(folded.backbone)
    assert n > 10 and not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.backbone.modules())
    x = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = model.backbone(x), folded.backbone(x)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4), k
    training = build_maskrcnn(SMALL).train()
    assert fold_batchnorm(training.backbone) == 0   # a training model is left alone


def test_detector_from_checkpoint_is_folded_channels_last_and_agrees(tmp_path):
    import torch

    model = _randomise_norms(build_maskrcnn(SMALL)).eval()
    save_detector_checkpoint(tmp_path / "d.pt", model, SMALL, half=False)
    det = Detector.from_checkpoint(tmp_path / "d.pt")
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in det.model.backbone.modules())
    convs = [m for m in det.model.backbone.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
    assert convs and all(m.weight.is_contiguous(memory_format=torch.channels_last) for m in convs)
    import pickle

    pickle.loads(pickle.dumps(det.model))   # a prepared model still pickles (no lambda hook)
    unfolded, cfg, _ = load_detector_checkpoint(tmp_path / "d.pt")
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in unfolded.backbone.modules())
    image = np.random.default_rng(2).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    for m in (unfolded, det.model):
        m.roi_heads.score_thresh = 0.0   # an untrained model's scores are low: keep every candidate
    with torch.no_grad():
        x = [torch.as_tensor(image).permute(2, 0, 1).float() / 255.0]
        a, b = unfolded(x)[0], det.model(x)[0]
    assert len(a["scores"]) > 0 and len(a["scores"]) == len(b["scores"])
    assert torch.allclose(a["scores"], b["scores"], atol=1e-4) and torch.allclose(a["boxes"], b["boxes"], atol=1e-2)


def test_test_proposals_config():
    cfg = DetectorConfig.from_dict({**SMALL.to_dict(), "test_proposals": 100})
    model = build_maskrcnn(cfg)
    assert model.rpn._post_nms_top_n["testing"] == 100 and model.rpn._post_nms_top_n["training"] == 500
    legacy = SMALL.to_dict()
    legacy.pop("test_proposals")   # checkpoints written before the field existed
    assert DetectorConfig.from_dict(legacy).test_proposals == DetectorConfig().test_proposals
    for bad in (0, 501, 2.5, "100", None):
        with pytest.raises(ValueError, match="test_proposals must be an integer in \\[1, 500\\]"):
            DetectorConfig(test_proposals=bad)
