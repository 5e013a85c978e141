"""``lapose eval`` end to end on the tiny fixture, the detections-file path and the PnP-RANSAC baseline."""
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.data.dataset import SampleConfig, SourceSpec, iter_test_images, make_sample, NocsSource
from lapose.evaluation.baseline_pnp import crop_pixel_coords, solve_pnp_ransac
from lapose.evaluation.metrics import METRIC_KEYS, evaluate_results
from lapose.formats.nocs_results import read_results
from lapose.geometry.rotation import geodesic_angle_deg

FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "nocs_tiny"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> str:
    from lapose.model.checkpoint import write_random_checkpoint

    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", "tiny", with_scale_net=True)


@pytest.fixture(scope="module")
def gt_eval(tiny_ckpt, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "gt"
    assert main(["eval", "--ckpt", tiny_ckpt, "--data", str(FIXTURE), "--out", str(out), "--device", "cpu",
                 "--no-progress", "--quiet", "--visualise", "3"]) == 0
    return out


def test_eval_writes_wellformed_results_and_metrics(gt_eval):
    records = read_results(gt_eval / "results.pkl")
    tests = list(iter_test_images(SourceSpec(str(FIXTURE), split="test")))
    assert len(records) == len(tests) == 4
    for rec, test in zip(records, tests):
        assert np.array_equal(rec["gt_class_ids"], test.class_ids)
        assert np.array_equal(rec["pred_class_ids"], test.class_ids)               # one prediction per GT box
        assert rec["pred_RTs"].shape == (len(test.class_ids), 4, 4)
        assert np.allclose(np.linalg.norm(rec["pred_scales"], axis=1), 1.0, atol=1e-5)
        assert np.allclose(np.linalg.norm(rec["gt_scales"], axis=1), 1.0, atol=1e-3)
    metrics = json.loads((gt_eval / "metrics.json").read_text())
    for pass_name in ("abs", "norm"):
        assert list(metrics[pass_name]["mAP"]) == list(METRIC_KEYS[pass_name])
        assert set(metrics[pass_name]["per_class"]) == {"bottle", "bowl", "camera", "can", "laptop", "mug"}
    for name in ("ap_curves_norm.png", "ap_curves_abs.png", "curves.json", "uncertainty_00.png",
                 "baseline_pnp/metrics.json", "baseline_pnp/results.pkl", "eval_summary.json"):
        assert (gt_eval / name).exists(), name
    assert (gt_eval / "uncertainty_00.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((gt_eval / "eval_summary.json").read_text())
    assert summary["objects"] == sum(len(t.class_ids) for t in tests) and summary["objects_per_s_model"] > 0


def test_perfect_predictions_of_the_eval_records_score_100(gt_eval):
    records = read_results(gt_eval / "results.pkl")
    perfect = [dict(r, pred_RTs=r["gt_RTs"], pred_scales=r["gt_scales"], pred_class_ids=r["gt_class_ids"],
                    pred_scores=np.ones(len(r["gt_class_ids"]))) for r in records]
    metrics = evaluate_results(perfect, legacy=False)
    present = {("bottle", "bowl", "camera", "can", "laptop", "mug")[c - 1] for r in records for c in r["gt_class_ids"]}
    for pass_name in ("abs", "norm"):
        for key, value in metrics[pass_name]["mAP"].items():
            assert value == pytest.approx(100.0), (pass_name, key)
        for name in present:
            assert all(v == pytest.approx(100.0) for v in metrics[pass_name]["per_class"][name].values())


def test_detections_file_gives_the_same_results_as_gt_mode(gt_eval, tiny_ckpt, tmp_path):
    folder = tmp_path / "dets"
    folder.mkdir()
    for i, test in enumerate(iter_test_images(SourceSpec(str(FIXTURE), split="test"))):
        rec = {"image_path": f"data/{Path(test.frame.prefix).relative_to(FIXTURE)}",
               "pred_class_ids": test.class_ids, "pred_bboxes": test.bboxes,
               "pred_scores": np.linspace(0.9, 0.5, len(test.class_ids)),
               "pred_masks": np.moveaxis(test.masks, 0, -1)}
        with open(folder / f"results_test_{i:04d}.pkl", "wb") as handle:
            pickle.dump(rec, handle)
    out = tmp_path / "eval"
    assert main(["eval", "--ckpt", tiny_ckpt, "--data", str(FIXTURE), "--out", str(out), "--device", "cpu",
                 "--detections", str(folder), "--no-progress", "--quiet", "--no-baseline", "--visualise", "0"]) == 0
    ours, ref = read_results(out / "results.pkl"), read_results(gt_eval / "results.pkl")
    for a, b in zip(ours, ref):
        assert np.allclose(a["pred_RTs"], b["pred_RTs"], atol=1e-5)
        assert not np.allclose(a["pred_scores"], 1.0)
    assert main(["eval", "--ckpt", tiny_ckpt, "--data", str(FIXTURE), "--out", str(tmp_path / "x"),
                 "--detections", str(tmp_path / "missing.pkl"), "--no-progress"]) == 2


def test_eval_bad_input_is_named(tiny_ckpt, tmp_path, capsys):
    assert main(["eval", "--ckpt", str(tmp_path / "nope.pt"), "--data", str(FIXTURE), "--out", str(tmp_path)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert main(["eval", "--ckpt", tiny_ckpt, "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "test_list.txt" in capsys.readouterr().err


def test_pnp_ransac_recovers_the_pose_from_gt_nocs():
    source = NocsSource(SourceSpec(str(FIXTURE), split="test", frame_size=(640, 480)))
    cfg = SampleConfig(conv_size=None, dino_size=None, out_res=32, train=False, augment=False)
    errors = []
    for test in iter_test_images(source):
        for row in test.rows:
            s = make_sample(test.frame, row, cfg, None, source)
            sol = solve_pnp_ransac(s["nocs"], s["mask_gt"], s["crop_center"], float(s["crop_size"]), s["K"],
                                   float(s["d"]))
            if sol is not None and s["mask_gt"].sum() >= 40:
                errors.append((geodesic_angle_deg(sol[0], s["R"].astype(np.float64)),
                               np.linalg.norm(sol[1] - s["t"] * s["d"]) / s["d"]))
    errors = np.array(errors)
    assert len(errors) >= 5 and np.median(errors[:, 0]) < 3.0 and np.median(errors[:, 1]) < 0.03
    assert solve_pnp_ransac(np.zeros((3, 8, 8)), np.zeros((8, 8)), (10, 10), 20.0, np.eye(3), 0.2) is None


def test_crop_pixel_coords_invert_the_crop_warp():
    from lapose.data.crop import crop_and_resize

    u, v = np.meshgrid(np.arange(200, dtype=np.float32), np.arange(150, dtype=np.float32))
    image = np.stack([u, v], -1)
    warped = crop_and_resize(image, (90.3, 70.8), 57.0, 16)
    assert np.allclose(np.rint(crop_pixel_coords((90.3, 70.8), 57.0, 16)), warped, atol=1.0)
