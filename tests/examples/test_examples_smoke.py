"""The cheap examples run as documented and write what their READMEs promise (outputs in tmp_path)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def _run(cmd, **kw):
    env = {**os.environ, "LAPOSE": str(BIN / "lapose"), "PYTHON": sys.executable}
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=300, **kw)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.stdout


def test_metrics_example(tmp_path):
    out = _run([sys.executable, "examples/metrics/metrics.py", "--out", str(tmp_path)])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    # 6 cm along z and 7 degrees: outside 5deg5cm, inside 10deg10cm, for every class present.
    for name in ("bottle", "bowl", "camera", "mug"):
        row = metrics["abs"]["per_class"][name]
        assert row["5deg5cm"] == 0.0 and row["10deg10cm"] == 100.0, (name, row)
    assert metrics["abs"]["per_class"]["can"]["IoU25"] is None
    assert "abs (metric) APs" in out and (tmp_path / "results.pkl").is_file()


@pytest.mark.blender
def test_blender_review_example(tmp_path):
    pytest.importorskip("bpy")
    out = _run(["bash", "examples/blender_review/run.sh", "examples/sample_sequence/poses_gt.jsonl", str(tmp_path)])
    assert "size at frame 0" in out
    assert (tmp_path / "preview.blend").is_file() and (tmp_path / "addon" / "lapose_studio-0.1.0.zip").is_file()
    from pipeline import api

    frames = api.read_poses(tmp_path / "corrected_poses.jsonl")
    mug = [i for i in frames[5].instances if i.category == "mug"][0]
    assert mug.corrected and mug.size[1] == pytest.approx(0.10, abs=1e-6)
    listed = (tmp_path / "samples" / "train_list.txt").read_text().split()
    assert len(listed) == 3
