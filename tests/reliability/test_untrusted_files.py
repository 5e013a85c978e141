"""Corpus: no file the user passes can run code (labels, results and detection pickles, checkpoints).

Each crafted file's payload would create a marker file; the marker must never appear, and the
command must name the file that was refused.
"""
from __future__ import annotations

import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from reliability_kit import assert_clear_error, assert_untouched, run_cli

SAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sample_sequence"


class Payload:
    """Unpickling this runs ``touch MARKER`` (what an attacker's file would do)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def crafted(marker: Path, **fields) -> bytes:
    return pickle.dumps({"class_ids": Payload(marker), **fields})


@pytest.fixture()
def sample_copy(tmp_path) -> Path:
    """The bundled sample (frames + NOCS ground truth), first 3 frames, copied so it can be tampered with."""
    dest = tmp_path / "sample"
    shutil.copytree(SAMPLE, dest, ignore=lambda d, names: [n for n in names if n[:6].isdigit() and int(n[:6]) > 2])
    (dest / "test_list.txt").write_text("".join(f"nocs/{i:06d}\n" for i in range(3)))
    return dest


def test_error_label_pkl_payload_is_refused_by_run_gt_masks(sample_copy, tmp_path, tiny_ckpt, hashes, capsys):
    marker = tmp_path / "PWNED"
    (sample_copy / "nocs" / "000001_label.pkl").write_bytes(crafted(marker))
    before = hashes(tmp_path)
    rc, _, err = run_cli(["run", sample_copy, "--out", tmp_path / "out", "--ckpt", tiny_ckpt,
                          "--gt-masks", "--progress", "none", "--no-overlays"], capsys)
    assert_clear_error(rc, err, "000001_label.pkl", "refusing to load", "system")
    assert not marker.exists(), "the label pickle ran code"
    assert not (tmp_path / "out").exists()
    assert_untouched(before, hashes(tmp_path))


def test_result_label_pkl_payload_is_skipped_by_eval(sample_copy, tmp_path, tiny_ckpt, capsys, caplog):
    marker = tmp_path / "PWNED"
    (sample_copy / "nocs" / "000001_label.pkl").write_bytes(crafted(marker))
    rc, out, err = run_cli(["eval", "--ckpt", tiny_ckpt, "--data", sample_copy, "--split", "test", "--out",
                            tmp_path / "eval", "--no-baseline", "--visualise", "0", "--no-progress", "--quiet",
                            "--device", "cpu", "--threads", "1"], capsys)
    assert not marker.exists(), "the label pickle ran code"
    assert "Traceback" not in err
    assert rc == 0, err
    assert "000001_label.pkl" in err + caplog.text and "refusing to load" in err + caplog.text


def test_error_results_pkl_payload_is_refused_by_metrics(tmp_path, hashes, capsys):
    marker = tmp_path / "PWNED"
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "results_0000.pkl").write_bytes(crafted(marker))
    before = hashes(tmp_path)
    rc, _, err = run_cli(["metrics", tmp_path / "results", "--out", tmp_path / "m"], capsys)
    assert_clear_error(rc, err, "results_0000.pkl", "refusing to load")
    assert not marker.exists()
    assert_untouched(before, hashes(tmp_path))


def test_error_detections_pkl_payload_is_refused_by_run(ws, tmp_path, tiny_ckpt, hashes, capsys):
    marker = tmp_path / "PWNED"
    (ws / "dets.pkl").write_bytes(pickle.dumps({"pred_class_ids": Payload(marker)}))
    before = hashes(ws)
    rc, _, err = run_cli(["run", ws / "seq", "--out", ws / "out", "--ckpt", tiny_ckpt, "--detections",
                          ws / "dets.pkl", "--progress", "none"], capsys)
    assert_clear_error(rc, err, "dets.pkl", "refusing to load")
    assert not marker.exists()
    assert_untouched(before, hashes(ws))


def test_error_train_resume_checkpoint_payload_is_refused(sample_copy, tmp_path, hashes, capsys):
    """`lapose train --resume` loads OUT/last.pt with weights_only=True: a crafted one is refused."""
    marker = tmp_path / "PWNED"
    run = tmp_path / "train"
    run.mkdir()
    import torch

    torch.save({"model": {}, "optimizer": {}, "torch_rng": Payload(marker), "epoch_done": 1, "step": 1,
                "kind": "pose"}, run / "last.pt")
    before = hashes(tmp_path)
    rc, _, err = run_cli(["train", "--data", sample_copy, "--split", "test", "--out", run, "--resume", "--preset",
                          "tiny", "--epochs", "2", "--workers", "0", "--device", "cpu", "--no-progress"], capsys)
    assert_clear_error(rc, err, "last.pt", "not a readable training checkpoint")
    assert not marker.exists(), "the checkpoint ran code"
    assert_untouched(before, hashes(tmp_path), ("train/",))


def test_result_official_style_label_pkl_still_reads(tmp_path):
    """A Python-2 style (protocol 2, latin-1 numpy) NOCS label is read by the restricted unpickler."""
    from lapose.formats import nocs_dataset as nd

    label = nd.read_label(SAMPLE / "nocs" / "000000_label.pkl")
    legacy = tmp_path / "legacy_label.pkl"
    legacy.write_bytes(pickle.dumps({k: (v.tolist() if k == "model_list" and isinstance(v, np.ndarray) else v)
                                     for k, v in label.items()}, protocol=2))
    again = nd.read_label(legacy)
    assert set(again) == set(label)
    np.testing.assert_array_equal(np.asarray(again["class_ids"]), np.asarray(label["class_ids"]))
