"""``lapose tune-detector``: the inference size is chosen on the held-out split, recorded, used, and refused inputs."""
import json

import pytest
import torch

from pipeline.detector import Detector, DetectorConfig, build_maskrcnn
from pipeline.detector.inference import load_detector_checkpoint, save_detector_checkpoint
from pipeline.detector.tune import InputSizeTuneConfig, choose, choose_size, parse_sizes, tune_input_size

from test_detector import SMALL, _dataset


def test_inference_sizes_follow_the_config():
    assert SMALL.inference_sizes() == (64, 128)  # untuned: the training size
    tuned = DetectorConfig(**{**SMALL.to_dict(), "inference_size": 96})
    assert tuned.inference_sizes() == (96, 192)  # the long-side cap scales with it
    model = build_maskrcnn(tuned)
    assert model.transform.min_size == (96,) and model.transform.max_size == 192
    assert DetectorConfig.from_dict(tuned.to_dict()) == tuned
    for bad in (8, 5000, 96.5, "96"):
        with pytest.raises(ValueError, match="inference_size must be an integer"):
            DetectorConfig(**{**SMALL.to_dict(), "inference_size": bad})


def test_choose_size_prefers_accuracy_within_the_time_limit():
    table = [{"size": 256, "mask_AP50": 0.70, "ms_per_image": 40.0},
             {"size": 320, "mask_AP50": 0.78, "ms_per_image": 60.0},
             {"size": 384, "mask_AP50": 0.78, "ms_per_image": 80.0},
             {"size": 448, "mask_AP50": 0.80, "ms_per_image": 110.0}]
    assert choose_size(table, None) == 448
    assert choose_size(table, 100.0) == 320  # 384 ties with 320: the smaller wins
    assert choose_size(table, 50.0) == 256
    assert choose_size(table, 10.0) is None
    # With proposals: an AP50 tie at one size goes to the faster row.
    pairs = [{"size": 256, "proposals": 300, "mask_AP50": 0.74, "ms_per_image": 70.0},
             {"size": 256, "proposals": 100, "mask_AP50": 0.74, "ms_per_image": 58.0},
             {"size": 256, "proposals": 50, "mask_AP50": 0.73, "ms_per_image": 55.0}]
    assert choose(pairs, None)["proposals"] == 100 and choose(pairs, 56.0)["proposals"] == 50
    assert choose(pairs, 50.0) is None
    assert parse_sizes("256, 320") == (256, 320)
    with pytest.raises(ValueError, match="comma-separated whole pixel counts"):
        parse_sizes("256,big")


def test_tune_writes_a_copy_with_the_chosen_size(tmp_path):
    _dataset(tmp_path / "data", n=4)
    model = build_maskrcnn(SMALL).eval()
    save_detector_checkpoint(tmp_path / "d.pt", model, SMALL, {"mask_ap50": 0.5})
    before = (tmp_path / "d.pt").read_bytes()
    report = tune_input_size(InputSizeTuneConfig(ckpt=str(tmp_path / "d.pt"), data=str(tmp_path / "data"),
                                                 out=str(tmp_path / "tuned.pt"), sizes=(64, 96), val_fraction=0.5,
                                                 timing_images=1, timing_rounds=2))
    assert (tmp_path / "d.pt").read_bytes() == before  # the input is only read
    assert [row["size"] for row in report["table"]] == [64, 96] and report["images"] == 2
    assert all(len(row["ms_rounds"]) == 2 and row["ms_per_image"] > 0 for row in report["table"])
    assert report["chosen"] == choose_size(report["table"], None)
    loaded, cfg, obj = load_detector_checkpoint(tmp_path / "tuned.pt")
    assert cfg.inference_size == report["chosen"] and cfg.min_size == SMALL.min_size
    assert loaded.transform.min_size == (report["chosen"],)
    assert obj["metrics"]["mask_ap50"] == 0.5 and obj["metrics"]["inference_size_tuning"]["chosen"] == report["chosen"]
    original = load_detector_checkpoint(tmp_path / "d.pt")[0].state_dict()
    assert all(torch.equal(original[k], v) for k, v in loaded.state_dict().items())  # same weights
    # The tuned size is what Detector uses on a frame (the working image is sized from it).
    det = Detector.from_checkpoint(tmp_path / "tuned.pt")
    assert det.config.inference_sizes()[0] == report["chosen"]


@pytest.mark.parametrize("tuning, message", [({"inference_size": 96}, "tuned inference size (96 px, 300 proposals) is dropped"),
                                             ({"test_proposals": 20}, "(None px, 20 proposals) is dropped")])
def test_train_detector_drops_a_tuned_size_and_proposals(tmp_path, caplog, tuning, message):
    from pipeline.detector.train import DetectorTrainConfig, train_detector

    _dataset(tmp_path / "data", n=4)
    tuned = DetectorConfig(**{**SMALL.to_dict(), **tuning})
    save_detector_checkpoint(tmp_path / "tuned.pt", build_maskrcnn(tuned).eval(), tuned)
    with caplog.at_level("WARNING", logger="lapose.detector"):
        train_detector(DetectorTrainConfig(data=str(tmp_path / "data"), out=str(tmp_path / "run"), epochs=1,
                                           batch_size=2, lr=0.001, image_size=64, val_fraction=0.5,
                                           init=str(tmp_path / "tuned.pt"), model=SMALL))
    assert message in caplog.text
    out_cfg = load_detector_checkpoint(tmp_path / "run" / "detector.pt")[1]
    assert out_cfg.inference_size is None and out_cfg.test_proposals == DetectorConfig().test_proposals


def test_tune_detector_command_and_refusals(tmp_path, capsys):
    from pipeline.cli.main import main

    _dataset(tmp_path / "data", n=4)
    save_detector_checkpoint(tmp_path / "d.pt", build_maskrcnn(SMALL).eval(), SMALL)
    common = ["--ckpt", str(tmp_path / "d.pt"), "--data", str(tmp_path / "data"), "--val-fraction", "0.5",
              "--timing-images", "1", "--timing-rounds", "1", "--threads", "1"]
    rc = main(["tune-detector", *common, "--sizes", "64,80", "--out", str(tmp_path / "t.pt")])
    out = capsys.readouterr().out
    assert rc == 0 and "<- chosen" in out and "64 px" in out and "80 px" in out
    tuned_bytes = (tmp_path / "t.pt").read_bytes()
    bad = [(["--sizes", "64,64"], "repeats a size"), (["--sizes", "16"], "must lie in"),
           (["--proposals", "100,100"], "--proposals must name distinct"), (["--proposals", "0"], "must lie in [1, 500]"),
           (["--proposals", "501"], "must lie in [1, 500]"), (["--proposals", "many"], "--proposals must be comma-separated"),
           (["--sizes", "64,x"], "comma-separated"), (["--max-ms", "0"], "--max-ms must be > 0"),
           (["--max-ms", "1e-9"], "nothing written (measured: 64 px/300: mask AP50"), (["--val-fraction", "1.5"], "--val-fraction must be"),
           (["--timing-rounds", "0"], "must be >= 1")]
    for argv, message in bad:
        rc = main(["tune-detector", *common, "--sizes", "64", *argv, "--out", str(tmp_path / "bad.pt")])
        err = capsys.readouterr().err
        assert rc == 2 and "lapose: error:" in err and message in err, (argv, err)
        assert not (tmp_path / "bad.pt").exists()
    for out, message in [(tmp_path / "d.pt", "must not be --ckpt"), (tmp_path / "t.pt", "pass --overwrite"),
                         (tmp_path, "is a folder")]:
        rc = main(["tune-detector", *common, "--out", str(out)])
        assert rc == 2 and message in capsys.readouterr().err
    assert (tmp_path / "t.pt").read_bytes() == tuned_bytes  # an existing output is never replaced unasked
    rc = main(["tune-detector", *common, "--ckpt", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "bad.pt")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    rc = main(["tune-detector", *common, "--ckpt", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "bad.pt")])
    assert rc == 2 and "not a lapose detector checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "bad.pt").exists()
    rc = main(["tune-detector", *common, "--sizes", "64", "--out", str(tmp_path / "t.pt"), "--overwrite"])
    assert rc == 0 and json.dumps(load_detector_checkpoint(tmp_path / "t.pt")[2]["metrics"]["inference_size_tuning"]
                                  ["table"][0]["size"]) == "64"


def test_bench_tracking_refuses_a_missing_detector(tmp_path, capsys, bench_script):
    with pytest.raises(SystemExit) as stop:
        bench_script("bench_tracking").main(["--detector", str(tmp_path / "nope.pt")])
    assert stop.value.code == 2 and "does not exist" in capsys.readouterr().err


def test_tune_with_proposals_writes_the_chosen_pair(tmp_path):
    _dataset(tmp_path / "data", n=4)
    save_detector_checkpoint(tmp_path / "d.pt", build_maskrcnn(SMALL).eval(), SMALL)
    report = tune_input_size(InputSizeTuneConfig(ckpt=str(tmp_path / "d.pt"), data=str(tmp_path / "data"),
                                                 out=str(tmp_path / "tuned.pt"), sizes=(64, 80), proposals=(300, 20),
                                                 val_fraction=0.5, timing_images=1, timing_rounds=2))
    assert [(row["size"], row["proposals"]) for row in report["table"]] == [(64, 300), (64, 20), (80, 300), (80, 20)]
    best = choose(report["table"], None)
    assert (report["chosen"], report["chosen_proposals"]) == (best["size"], best["proposals"])
    loaded, cfg, _ = load_detector_checkpoint(tmp_path / "tuned.pt")
    assert (cfg.inference_size, cfg.test_proposals) == (best["size"], best["proposals"])
    assert loaded.rpn._post_nms_top_n["testing"] == best["proposals"]

