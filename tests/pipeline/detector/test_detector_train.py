"""Detector training: resuming from ``last.pt`` gives the uninterrupted run's result, and bad resumes are refused."""
import json

import pytest
import torch

import pipeline.detector.train as train_module
from pipeline.cli.main import main
from pipeline.detector.train import DetectorTrainConfig, train_detector

from test_detector import SMALL, _dataset


def _config(tmp_path, out, **overrides):
    base = dict(data=str(tmp_path / "data"), out=str(tmp_path / out), epochs=3, batch_size=2, lr=0.005,
                image_size=64, val_fraction=0.0, model=SMALL, augment="domain", seed=3)
    return DetectorTrainConfig(**{**base, **overrides})


def _weights(run_dir):
    """float32 weights of the final training state (detector.pt holds them rounded to float16)."""
    return torch.load(run_dir / "last.pt", map_location="cpu", weights_only=True)["model"]


def test_resume_after_an_interruption_matches_the_uninterrupted_run(tmp_path, monkeypatch):
    _dataset(tmp_path / "data", n=6)
    whole = train_detector(_config(tmp_path, "whole"))

    real_write = train_module.atomic_write
    saved = []

    def write_then_stop(path, write):  # the session ends right after epoch 1 was saved
        real_write(path, write)
        saved.append(path)
        if len(saved) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "atomic_write", write_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_detector(_config(tmp_path, "cut"))
    assert not (tmp_path / "cut" / "detector.pt").exists()
    monkeypatch.setattr(train_module, "atomic_write", real_write)
    resumed = train_detector(_config(tmp_path, "cut", resume=True))

    assert resumed.steps == whole.steps == 9
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    log = lambda run: [{k: v for k, v in json.loads(line).items() if k != "minutes"}  # noqa: E731
                       for line in (tmp_path / run / "train_log.jsonl").read_text().splitlines() if line]
    assert log("whole") == log("cut") and [e["step"] for e in log("cut")] == [1]  # logged at step 1, then every 20
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["epoch_done"] == 3


def test_resume_without_a_run_is_refused_before_any_work(tmp_path, capsys):
    _dataset(tmp_path / "data", n=6)
    out = tmp_path / "run"
    code = main(["train-detector", "--data", str(tmp_path / "data"), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert code == 2 and "lapose: error: --resume:" in err and "last.pt does not exist" in err
    assert not out.exists()


def test_an_existing_run_is_not_overwritten_without_resume(tmp_path, capsys):
    _dataset(tmp_path / "data", n=6)
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.pt").write_bytes(b"an earlier run")
    code = main(["train-detector", "--data", str(tmp_path / "data"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "already holds a detector run" in err and "--resume" in err
    assert (out / "last.pt").read_bytes() == b"an earlier run" and sorted(p.name for p in out.iterdir()) == ["last.pt"]


def test_a_foreign_last_pt_is_refused(tmp_path, capsys):
    _dataset(tmp_path / "data", n=6)
    out = tmp_path / "run"
    out.mkdir()
    torch.save({k: 0 for k in train_module._STATE_KEYS} | {"kind": "pose"}, out / "last.pt")
    code = main(["train-detector", "--data", str(tmp_path / "data"), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert code == 2 and "is a 'pose' run, not 'detector'" in err
    (out / "last.pt").write_bytes(b"junk")
    code = main(["train-detector", "--data", str(tmp_path / "data"), "--out", str(out), "--resume"])
    assert code == 2 and "not a readable training checkpoint" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["last.pt"]
