"""The bundled sample with the bundled default model: poses agree with the sequence's ground truth.

Tolerances come from the measured accuracy of the default model (stage 11, conv stream only,
depth-calibrated) on this sample with its GT masks (docs/benchmarks.md, "Pose accuracy of the
default model on the sample"): median rotation error 6.3°, translation error 6.8 cm, ‖t/d error‖
0.096, relative scale error 7.7 % and 54.2 % of objects within 10° and 0.2·d.  A random ``tiny``
model measured 82°, 22 cm, 0.74 and a 37 % scale error on a generated sequence, so this test fails
if the checkpoint were untrained.  Skipped when the sample or the default model is not in the
checkout.
"""
import json
from pathlib import Path

import pytest

from pipeline.cli.main import main
from lapose.formats.poses import read_poses
from pipeline.run.accuracy import pose_errors, summarise
from pipeline.run.inputs import list_frames
from pipeline.run.models import DEFAULT_POSE_CHECKPOINTS

SAMPLE = Path(__file__).resolve().parents[3] / "examples" / "sample_sequence"
DEFAULT = next((p for p in DEFAULT_POSE_CHECKPOINTS if p.is_file()), None)

#: Measured on the sample with the default model (see docs/benchmarks.md) plus a ~10-20 % margin
#: (22 Dec 2026, stage 11 with its depth calibration: 6.3°, 6.8 cm, 0.096, 7.7 %; stage 8 + calibration
#: 5.0°, 8.1 cm, 0.10, 7.8 %; stage 7 + calibration 8.6°, 8.8 cm, 0.12, 7.8 %; stage 6 11.1°, 7.9 cm,
#: 0.35, 7.7 %; stage 3 13.2°, 9.5 cm, 0.32, 7.7 %).
MAX_MEDIAN_ROT_DEG = 7.2
MAX_MEDIAN_T_CM = 7.8
MAX_MEDIAN_T_NORM = 0.11
MAX_MEDIAN_D_REL = 0.088
#: Share of the 96 objects within 10° and 0.2·d (measured 54.2 %: 52 objects; stage 8: 59.4 %, stage 7:
#: 42.7 %, stage 6: 30.2 %, stage 3: 7.3 %); at least 46.
MIN_SHARE_10DEG_02D = 0.47


@pytest.mark.slow
@pytest.mark.skipif(not SAMPLE.is_dir() or DEFAULT is None, reason="bundled sample or default model missing")
def test_sample_poses_agree_with_ground_truth(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(SAMPLE), "--out", str(out), "--gt-masks", "--no-overlays", "--no-video", "--progress",
                 "none", "--threads", "1", "--fuse", "off"]) == 0   # per-frame accuracy; fusion: bench_fusion.py
    capsys.readouterr()
    frames = read_poses(out / "poses.jsonl")
    assert len(frames) == len(list_frames(SAMPLE))
    stats = summarise(pose_errors(frames, list_frames(SAMPLE)))
    (tmp_path / "stats.json").write_text(json.dumps(stats))
    assert stats["instances"] == stats["predicted"] > 0
    assert stats["median_rot_deg"] <= MAX_MEDIAN_ROT_DEG, stats
    assert stats["median_t_cm"] <= MAX_MEDIAN_T_CM, stats
    assert stats["median_t_norm"] <= MAX_MEDIAN_T_NORM, stats
    assert stats["median_d_rel"] <= MAX_MEDIAN_D_REL, stats
    assert stats["frac_10deg_0.2d"] >= MIN_SHARE_10DEG_02D, stats
