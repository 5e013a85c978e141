"""``lapose calibrate-depth``: fitted from ``lapose eval --split train``, applied by every later run; refusals."""
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.evaluation.calibration import apply_to_results, calibration_pairs, fit_from_results
from lapose.formats.nocs_results import make_record, read_results
from lapose.model.calibration import confidence_bins
from lapose.model.checkpoint import load_checkpoint

FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "nocs_tiny"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(checkpoint, its lapose eval on the fixture's train split)."""
    from lapose.model.checkpoint import write_random_checkpoint

    root = tmp_path_factory.mktemp("calib")
    ckpt = str(write_random_checkpoint(root / "tiny.pt", "tiny", with_scale_net=True))
    out = root / "eval_train"
    assert main(["eval", "--ckpt", ckpt, "--data", str(FIXTURE), "--split", "train", "--out", str(out),
                 "--device", "cpu", "--no-progress", "--quiet", "--visualise", "0", "--no-baseline"]) == 0
    return ckpt, out


def test_calibrated_checkpoint_removes_the_fitted_depth_bias(tiny, tmp_path, capsys):
    ckpt, eval_dir = tiny
    before = Path(ckpt).read_bytes()
    out = tmp_path / "cal.pt"
    assert main(["calibrate-depth", "--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(out),
                 "--min-instances", "1", "--confidence-bins", "2"]) == 0
    printed = capsys.readouterr().out
    assert "factors" in printed and f"wrote {out}" in printed
    assert Path(ckpt).read_bytes() == before                    # the input is only read
    cal = load_checkpoint(out).depth_calibration
    assert cal is not None and sum(cal.instances) > 0
    # Re-evaluated with the factors, the median z ratio of every fitted category is 1.
    again = tmp_path / "eval_again"
    assert main(["eval", "--ckpt", str(out), "--data", str(FIXTURE), "--split", "train", "--out", str(again),
                 "--device", "cpu", "--no-progress", "--quiet", "--visualise", "0", "--no-baseline"]) == 0
    calibrated = read_results(again / "results.pkl")
    # Applying the factors to the uncalibrated results offline gives the calibrated run's poses.
    offline = apply_to_results(read_results(eval_dir / "results.pkl"), cal)
    for a, b in zip(offline, calibrated):
        np.testing.assert_allclose(a["pred_RTs"], b["pred_RTs"], rtol=1e-5, atol=1e-6)
    cats, conf, pred, gt = calibration_pairs(calibrated)
    assert cal.bins == 2
    scale, edges = (np.asarray(cal.factors), np.asarray(cal.edges))
    for k, n in enumerate(cal.instances):
        if n:  # re-fitted on the calibrated poses, each bin's median ratio is 1 (its bias is gone)
            pick = cats == k
            bins = confidence_bins(edges, cats[pick], conf[pick])
            for j in set(bins.tolist()):
                ratio = gt[pick][bins == j, 2] / pred[pick][bins == j, 2]
                assert np.median(ratio) == pytest.approx(1.0, abs=1e-4)


def test_bad_requests_are_refused_before_anything_is_written(tiny, tmp_path, capsys):
    ckpt, eval_dir = tiny

    def refused(args, message):
        assert main(["calibrate-depth", *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("lapose: error:") and message in err, err

    refused(["--ckpt", ckpt, "--eval", str(eval_dir), "--out", ckpt, "--overwrite"], "is the input checkpoint")
    existing = tmp_path / "existing.pt"
    existing.write_bytes(b"keep me")
    refused(["--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(existing)], "--overwrite")
    assert existing.read_bytes() == b"keep me"
    refused(["--ckpt", ckpt, "--eval", str(tmp_path), "--out", str(tmp_path / "a.pt")], "no eval_summary.json")
    refused(["--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(tmp_path / "a.pt"), "--min-instances", "0"],
            "min_instances (--min-instances) must be >= 1, got 0")
    refused(["--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(tmp_path / "a.pt"), "--confidence-bins", "0"],
            "bins (--confidence-bins) must be >= 1, got 0")
    refused(["--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(tmp_path / "a.pt")], "no category has 90")

    other = tmp_path / "other.pt"
    shutil.copy(ckpt, other)
    refused(["--ckpt", str(other), "--eval", str(eval_dir), "--out", str(tmp_path / "a.pt")], "evaluate the checkpoint")

    on_test = tmp_path / "eval_test"
    shutil.copytree(eval_dir, on_test)
    summary = json.loads((on_test / "eval_summary.json").read_text())
    summary["config"]["split"] = "test"
    (on_test / "eval_summary.json").write_text(json.dumps(summary))
    refused(["--ckpt", ckpt, "--eval", str(on_test), "--out", str(tmp_path / "a.pt")], "never on the split")
    summary["config"].update(split="train", detections="dets.pkl")
    (on_test / "eval_summary.json").write_text(json.dumps(summary))
    refused(["--ckpt", ckpt, "--eval", str(on_test), "--out", str(tmp_path / "a.pt")], "with ground-truth masks")

    calibrated = tmp_path / "cal.pt"
    assert main(["calibrate-depth", "--ckpt", ckpt, "--eval", str(eval_dir), "--out", str(calibrated),
                 "--min-instances", "1"]) == 0
    capsys.readouterr()
    again = tmp_path / "eval_cal"
    assert main(["eval", "--ckpt", str(calibrated), "--data", str(FIXTURE), "--split", "train", "--out", str(again),
                 "--device", "cpu", "--no-progress", "--quiet", "--visualise", "0", "--no-baseline"]) == 0
    refused(["--ckpt", str(calibrated), "--eval", str(again), "--out", str(tmp_path / "b.pt"), "--min-instances",
             "1"], "already depth-calibrated")
    assert not (tmp_path / "a.pt").exists() and not (tmp_path / "b.pt").exists()


def _record(image_path, with_boxes=True):
    rt = np.eye(4)
    rt[:3, 3] = (0.1, 0.0, 1.0)
    rec = make_record(gt_class_ids=np.array([1]), gt_RTs=rt[None], gt_scales=np.ones((1, 3)),
                      pred_class_ids=np.array([1]), pred_scores=np.array([1.0]), pred_RTs=rt[None],
                      pred_scales=np.ones((1, 3)), gt_handle_visibility=np.array([1]),
                      pred_bboxes=np.array([[0, 0, 10, 10]]), gt_bboxes=np.array([[0, 0, 10, 10]]),
                      image_path=image_path)
    if not with_boxes:
        rec.pop("pred_bboxes")
    return rec


def test_pairs_refuse_held_out_images_and_records_without_boxes():
    cats, conf, pred, gt = calibration_pairs([_record("train/00000/0000")])
    assert cats.tolist() == [0] and conf.tolist() == [1.0] and np.allclose(pred, gt)
    with pytest.raises(ValueError, match="held-out image 'test/00000/0000'"):
        calibration_pairs([_record("test/00000/0000")])
    with pytest.raises(ValueError, match="no 'pred_bboxes'"):
        calibration_pairs([_record("train/00000/0000", with_boxes=False)])
    with pytest.raises(ValueError, match="no category has 90 matched instances"):
        fit_from_results([_record("train/00000/0000")])


def _biased_results(folder: Path, images=60, factor=0.8, seed=0) -> Path:
    """Training-image records whose mug depths are all 1/factor too far (everything else exact)."""
    from lapose.formats.nocs_results import write_results

    rng = np.random.default_rng(seed)
    records = []
    for i in range(images):
        gt = np.tile(np.eye(4), (6, 1, 1))
        gt[:, :3, :3] *= 0.2                                    # d = 0.2 m
        gt[:, :3, 3] = np.column_stack([rng.uniform(-0.2, 0.2, 6), rng.uniform(-0.2, 0.2, 6), rng.uniform(0.6, 1.2, 6)])
        pred = gt.copy()
        pred[5, :3, 3] /= factor
        boxes = np.array([[10 * k, 0, 10 * k + 8, 8] for k in range(6)])
        records.append(make_record(gt_class_ids=np.arange(1, 7), gt_RTs=gt, gt_scales=np.full((6, 3), 0.577),
                                   pred_class_ids=np.arange(1, 7), pred_scores=rng.uniform(0.2, 0.8, 6),
                                   pred_RTs=pred, pred_scales=np.full((6, 3), 0.577),
                                   gt_handle_visibility=np.ones(6, np.int64), pred_bboxes=boxes, gt_bboxes=boxes,
                                   image_path=f"train/{i:05d}/0000"))
    folder.mkdir()
    write_results(folder / "results.pkl", records)
    return folder


def test_bench_fits_on_the_first_images_and_scores_the_rest(tmp_path, capsys, bench_script):
    train = _biased_results(tmp_path / "train")
    assert bench_script("bench_depth_calibration").main(["--train-eval", str(train), "--fit-images", "40", "--bins", "1,2",
                          "--min-instances", "5"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["variant"] for r in rows] == ["uncalibrated", "1 bin(s)", "2 bin(s)"]
    assert rows[1]["fit_images"] == 40 and rows[1]["held_back_images"] == 20
    assert rows[1]["factors"]["mug"] == [pytest.approx(0.8)]
    assert rows[0]["held_back_train"]["0.2d"] < 100.0 and rows[1]["held_back_train"]["0.2d"] == pytest.approx(100.0)


@pytest.mark.parametrize("args, message", [
    (["--bins", "1,x"], "comma-separated integers"),
    (["--bins", "0"], "must be >= 1"),
    (["--fit-images", "60"], "--fit-images must be between 1 and 59"),
])
def test_bench_refuses_bad_options(tmp_path, args, message, capsys, bench_script):
    train = _biased_results(tmp_path / "train")
    with pytest.raises(SystemExit):
        bench_script("bench_depth_calibration").main(["--train-eval", str(train), *args])
    assert message in capsys.readouterr().err
