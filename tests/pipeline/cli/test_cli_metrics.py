"""``lapose metrics`` end to end on a small synthetic results folder."""
import json

import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.evaluation import evaluate_results
from lapose.evaluation.synthetic import synthetic_results
from lapose.formats.nocs_results import read_results, write_results_folder


@pytest.fixture(scope="module")
def results_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("results")
    write_results_folder(folder, synthetic_results(12, seed=4))
    return folder


def test_metrics_command_writes_json_curves_and_plots(results_folder, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["metrics", str(results_folder), "--out", str(out), "--plots"]) == 0
    printed = capsys.readouterr().out
    assert "NIoU25" in printed and "12 images" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == ["abs", "norm", "legacy_nocs"]
    assert list(metrics["abs"]["mAP"]) == ["IoU25", "IoU50", "IoU75", "5deg5cm", "10deg5cm", "10deg10cm", "10deg",
                                           "10cm"]
    assert list(metrics["norm"]["per_class"]["mug"]) == ["NIoU25", "NIoU50", "NIoU75", "5deg0.2d", "10deg0.2d",
                                                         "10deg0.5d", "10deg", "0.2d", "0.5d"]
    # The same numbers as the Python API, unrounded (JSON round-trips floats exactly).
    assert metrics == json.loads(json.dumps(evaluate_results(read_results(results_folder))))
    values = [v for v in metrics["norm"]["mAP"].values()]
    assert all(v is None or 0.0 <= v <= 100.0 for v in values) and any(0 < v < 100 for v in values if v)
    curves = json.loads((out / "curves.json").read_text())
    assert len(curves["norm"]["iou"]["thresholds"]) == 101
    assert curves["norm"]["translation"]["unit"] == "d" and curves["abs"]["translation"]["thresholds"][-1] == 25.0
    assert curves["counts"]["n_images"] == 12
    # The dense curve at a named threshold equals the named metric.
    assert curves["norm"]["iou"]["mean"][25] == pytest.approx(metrics["norm"]["mAP"]["NIoU25"], nan_ok=True)
    assert curves["abs"]["translation"]["per_class"]["can"][20] == pytest.approx(
        metrics["abs"]["per_class"]["can"]["10cm"])
    for name in ("ap_curves_norm.png", "ap_curves_abs.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_metrics_command_reports_bad_input(tmp_path, capsys):
    assert main(["metrics", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "results not found" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results_0.pkl").write_bytes(b"junk")
    assert main(["metrics", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lapose: error:") and "results_0.pkl" in err
    assert not (tmp_path / "o").exists()


def test_metrics_command_warns_about_metric_scales(tmp_path, capsys):
    records = synthetic_results(3, seed=1)
    for r in records:  # metric sizes with s = 1: the normalised metrics would be meaningless
        d = np.cbrt(np.linalg.det(r["pred_RTs"][:, :3, :3]))
        r["pred_scales"] = r["pred_scales"] * d[:, None]
        r["pred_RTs"][:, :3, :3] /= d[:, None, None]
    write_results_folder(tmp_path / "r", records)
    assert main(["metrics", str(tmp_path / "r"), "--out", str(tmp_path / "o"), "--quiet", "--no-legacy"]) == 0
    assert "pred_scales" in capsys.readouterr().err
    assert list(json.loads((tmp_path / "o" / "metrics.json").read_text())) == ["abs", "norm"]
