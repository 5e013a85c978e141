"""examples/closed_loop/run.sh --quick, plumbing only: a tiny 2-frame render, an untrained tiny model, 2 steps.

Every stage runs for real (render, `lapose run`, the scripted annotator in headless Blender with
the add-on installed from its zip, export, `lapose train --init`, re-run, scoring); the figures
mean nothing here (random weights), only that the loop is wired and prints its last line.
"""
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent

pytestmark = [pytest.mark.blender, pytest.mark.slow]


def test_quick_loop_plumbing_with_a_tiny_model(tmp_path):
    pytest.importorskip("bpy")
    from lapose.model.checkpoint import write_random_checkpoint

    base = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    digest = hashlib.sha256(Path(base).read_bytes()).hexdigest()
    out = tmp_path / "loop"
    env = {**os.environ, "LAPOSE": str(BIN / "lapose"), "PYTHON": sys.executable, "BASE": base, "PRESET": "tiny",
           "SCALE": "", "LOOP_DATA": str(tmp_path / "data"), "FRAMES": "2", "OBJECTS": "2",
           "INTRINSICS": "200,200,96,72,192,144", "K_PER_SEQ": "3", "STEPS": "2",
           "BATCH": "2", "REPLAY": str(REPO / "tests/data/fixtures/nocs_tiny"),
           "TRAIN_ONLY": "pnp_net size_head", "LR": "0.002", "COORD_WEIGHT": "0.05", "ANCHOR": "0.5",
           "TRAIN_SEED": "3", "DEPTH_FACTORS": "drop", "EMA": "0.9", "MASKS": "run"}
    proc = subprocess.run(["bash", "examples/closed_loop/run.sh", "--quick", str(out)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    last = proc.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"closed loop: before \d+\.\d% after \d+\.\d%", last), last
    result = json.loads((out / "result.json").read_text())
    notes = [json.loads(line) for line in (out / "annotations.jsonl").read_text().splitlines()]
    assert result["corrections"] >= 1 and result["samples"] >= 1
    assert notes[0]["reviewed_instances"] == result["corrections"]   # per frame: one correction, one instance
    assert result["train"]["steps"] == 2 and (out / "train" / "model.pt").is_file()
    train_config = json.loads((out / "train" / "train_config.json").read_text())
    assert train_config["train_only"] == ["pnp_net", "size_head"] and train_config["optim"]["lr"] == 0.002
    assert train_config["loss"]["coord"] == 0.05
    assert train_config["anchor_weight"] == 0.5 and train_config["seed"] == 3
    assert train_config["keep_depth_calibration"] is False     # DEPTH_FACTORS=drop
    assert train_config["ema_decay"] == 0.9
    assert result["before"]["true_instances"] == result["after"]["true_instances"] >= 1
    # Corrections only in the first half (frame 0); the held-out second half (frame 1) is what is scored.
    assert all(c["frame"] == 0 for n in notes for c in n["corrected"])
    assert all(int(p.rsplit("/", 1)[1]) == 0 for p in (out / "samples" / "train_list.txt").read_text().split())
    assert hashlib.sha256(Path(base).read_bytes()).hexdigest() == digest     # the base model is only read
    # A second run into the same OUT is refused before any work (the first run's model stays).
    again = subprocess.run(["bash", "examples/closed_loop/run.sh", "--quick", str(out)], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "already holds a run" in again.stderr
    # The exported labels against the generator's truth (bench/closed_loop_labels.py): every label the
    # annotator set is the true pose (it copies poses_gt.jsonl), so all of them are within 10°/0.2·d.
    labels = json.loads((out / "labels.json").read_text())
    assert labels["corrected_here"]["instances"] == labels["all"]["instances"] == result["corrections"]
    assert labels["corrected_here"]["within_10deg_0.2d"] == 1.0 and labels["corrected_here"]["median_t_norm"] < 0.01
    # MASKS=run: the samples carry the masks the base run gave the network (--gt-masks: the true ones).
    assert labels["all"]["median_mask_iou"] == 1.0 and labels["all"]["mask_iou_under_0.5"] == 0.0


def _refused(tmp_path, settings, quick=True):
    """run.sh with ``settings``: refused (exit 2) before any work, nothing written; returns its stderr."""
    base = tmp_path / "base.pt"
    base.write_bytes(b"only checked for existence before the settings")
    out = tmp_path / "loop"
    env = {**os.environ, "LAPOSE": str(BIN / "lapose"), "PYTHON": sys.executable, "BASE": str(base),
           "LOOP_DATA": str(tmp_path / "data"), **settings}
    args = ["bash", "examples/closed_loop/run.sh", *(["--quick"] if quick else []), str(out)]
    proc = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert not out.exists() and not (tmp_path / "data").exists()
    return proc.stderr


@pytest.mark.parametrize("var, value", [("COORD_WEIGHT", "heavy"), ("COORD_WEIGHT", "-1"), ("LR", "1e-3x"),
                                        ("ANCHOR", "strong")])
def test_a_setting_that_is_not_a_number_is_refused_before_any_work(tmp_path, var, value):
    assert f"closed loop: error: {var}={value} is not a number" in _refused(tmp_path, {var: value})


@pytest.mark.parametrize("var, value, message", [("PRECISION", "fp16", "PRECISION=fp16 is not one of auto, fp32, bf16"),
                                                 ("DEPTH_FACTORS", "kept", "DEPTH_FACTORS=kept is not keep or drop"),
                                                 ("MASKS", "silhouette", "MASKS=silhouette is not run or proxy"),
                                                 ("OBJECT_LOOKS", "fixed", "OBJECT_LOOKS=fixed is not scene or object"),
                                                 ("EMA", "1", "EMA=1 is not a number between 0 and 1"),
                                                 ("EMA", "0", "EMA=0 is not a number between 0 and 1"),
                                                 ("EMA", "slow", "EMA=slow is not a number between 0 and 1")])
def test_an_unknown_choice_is_refused_before_any_work(tmp_path, var, value, message):
    assert message in _refused(tmp_path, {var: value})


@pytest.mark.parametrize("var, value", [("POOL_SIZE", "-1"), ("POOL_SIZE", "two"), ("POOL_SIZE", "1.5"),
                                        ("TRAIN_SEED", "-1"), ("TRAIN_SEED", "x"), ("CORRECT_SEQS", "0"),
                                        ("CORRECT_SEQS", "100"), ("CORRECT_SEQS", "five")])
def test_a_setting_that_is_not_a_whole_number_is_refused_before_any_work(tmp_path, var, value):
    assert f"{var}={value} is not a whole number" in _refused(tmp_path, {var: value})


@pytest.mark.parametrize("settings, quick, message", [
    ({"SELF_TRAIN": "yes"}, True, "SELF_TRAIN=yes is not off or on"),
    ({"SELF_TRAIN": "on"}, True, "SELF_TRAIN=on needs the full run"),
    ({"SELF_TRAIN_MIX": "0"}, False, "SELF_TRAIN_MIX=0 is not a number > 0"),
    ({"SELF_TRAIN_MIX": "lots"}, False, "SELF_TRAIN_MIX=lots is not a number > 0"),
    ({"SELF_TRAIN_EXTRA": "{tmp}"}, False, "SELF_TRAIN_EXTRA is set but SELF_TRAIN=off"),
    ({"SELF_TRAIN": "on", "SELF_TRAIN_EXTRA": "{tmp}/nowhere"}, False, "nowhere has no seq*/frames"),
    ({"SELF_TRAIN": "on", "SELF_TRAIN_EXTRA": "{tmp}/a/footage {tmp}/b/footage"}, False,
     "two folders are named footage"),
    ({"SELF_TRAIN": "on", "SELF_TRAIN_EXTRA": "{tmp}/heldout"}, False, "named like the loop's own heldout set"),
    ({"K_PER_SEQ": "0"}, True, "K_PER_SEQ=0 leaves the fine-tune nothing to learn from"),
    ({"K_PER_SEQ": "four"}, True, "K_PER_SEQ=four is not a whole number"),
])
def test_a_bad_self_training_setting_is_refused_before_any_work(tmp_path, settings, quick, message):
    for folder in ("a/footage", "b/footage", "heldout"):
        (tmp_path / folder / "seq1" / "frames").mkdir(parents=True)
    settings = {k: v.replace("{tmp}", str(tmp_path)) for k, v in settings.items()}
    assert message in _refused(tmp_path, settings, quick)


def test_self_training_plumbing_with_a_tiny_model(tmp_path):
    """SELF_TRAIN=on in the full run (tiny renders): every held-out sequence is exported with the base's own
    fused poses (no truth read) into OUT/pseudo and mixed in; K_PER_SEQ=0 then trains on it and the replay alone."""
    pytest.importorskip("bpy")
    from lapose.formats import nocs_dataset as layout
    from lapose.model.checkpoint import write_random_checkpoint

    base = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    env = {**os.environ, "LAPOSE": str(BIN / "lapose"), "PYTHON": sys.executable, "BASE": base, "PRESET": "tiny",
           "SCALE": "", "LOOP_DATA": str(tmp_path / "data"), "FRAMES": "2", "OBJECTS": "2", "CORRECT_SEQS": "1",
           "INTRINSICS": "200,200,96,72,192,144", "K_PER_SEQ": "1", "STEPS": "2", "TIME_MIN": "2", "BATCH": "2",
           "REPLAY": str(REPO / "tests/data/fixtures/nocs_tiny"), "REPLAY_MIX": "3", "SELF_TRAIN": "on",
           "SELF_TRAIN_MIX": "2"}
    runs = {}
    for name, k in (("loop", "1"), ("control", "0")):
        out = tmp_path / name
        proc = subprocess.run(["bash", "examples/closed_loop/run.sh", str(out)], cwd=REPO,
                              env={**env, "K_PER_SEQ": k}, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert "self-training: the base's fused poses of 12 frames of 6 sequences" in proc.stdout
        runs[name] = out
    pseudo = layout.read_list(runs["loop"] / "pseudo" / "train_list.txt")
    assert sorted({p.split("/")[1] for p in pseudo}) == [f"heldout-seq{s}" for s in range(201, 207)]
    assert len(pseudo) == 12 and not any("seq101" in p for p in pseudo)      # the held-out frames, nothing else
    notes = [json.loads(line) for line in (runs["loop"] / "pseudo.jsonl").read_text().splitlines()]
    assert all(n["corrections"] == 0 for n in notes)
    config = json.loads((runs["loop"] / "train" / "train_config.json").read_text())
    sources = lambda c: [(Path(s["root"]).name, s["weight"]) for s in c["sources"]]  # noqa: E731
    assert sources(config) == [("samples", 1.0), ("pseudo", 2.0), ("nocs_tiny", 3.0)]
    control = json.loads((runs["control"] / "train" / "train_config.json").read_text())
    assert sources(control) == [("pseudo", 2.0), ("nocs_tiny", 3.0)]
    assert not (runs["control"] / "samples").exists()
