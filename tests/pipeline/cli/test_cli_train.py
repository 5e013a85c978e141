"""``lapose train`` / ``train-scale``: argument parsing (--mix, --precision, size-head and snapshot options) and a
tiny run through the command line."""
import json
from pathlib import Path

import pytest

from pipeline.cli.main import main
from pipeline.cli.train import parse_mix

FIXTURE = Path(__file__).parents[2] / "data" / "fixtures" / "nocs_tiny"


def test_parse_mix():
    assert parse_mix("3:1", 2) == [3.0, 1.0] and parse_mix("3", 2) == [3.0, 1.0] and parse_mix(None, 3) == [1, 1, 1]
    with pytest.raises(ValueError, match="2 weights for 3"):
        parse_mix("3:1", 3)


def test_cli_train_and_train_scale(tmp_path, capsys):
    rc = main(["train", "--preset", "tiny", "--data", str(FIXTURE), "--data", str(FIXTURE), "--mix", "3:1",
               "--category-weights", "camera=2, mug=0.5",
               "--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "4", "--samples-per-epoch", "8",
               "--workers", "0", "--device", "cpu", "--no-progress", "--warmup-steps", "1"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["steps"] == 2 and Path(report["final"]).exists()
    recorded = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert recorded["category_weights"] == [["camera", 2.0], ["mug", 0.5]]
    rc = main(["train-scale", "--preset", "tiny", "--data", str(FIXTURE), "--out", str(tmp_path / "scale"),
               "--epochs", "1", "--batch-size", "4", "--samples-per-epoch", "8", "--workers", "0", "--device", "cpu",
               "--no-progress"])
    assert rc == 0
    from lapose.model.checkpoint import load_scale_checkpoint

    net = load_scale_checkpoint(tmp_path / "scale" / "scale.pt")
    assert net.cfg.img_size == 64
    assert main(["train", "--data", str(FIXTURE), "--out", str(tmp_path / "r2"), "--mix", "1:2"]) == 2
    assert "--mix" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["train", "train-scale", "eval"])
def test_cli_refuses_an_unknown_precision_before_any_work(tmp_path, capsys, command):
    out = tmp_path / "out"
    argv = [command, "--data", str(FIXTURE), "--out", str(out), "--precision", "fp16"]
    if command == "eval":
        argv += ["--ckpt", str(tmp_path / "none.pt")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "--precision" in err and "fp16" in err
    assert not out.exists()


@pytest.mark.parametrize("argv, match", [
    (["--init-partial"], "--init-partial.*needs.*--init"),
    (["--snapshot-every", "0"], "--snapshot-every.*>= 1"),
    (["--size-head", "pooled"], "--size-head"),
    (["--train-only", "size_heads"], "--train-only.*no module 'size_heads'"),
    (["--coord-weight", "-1"], "--coord-weight.*finite number >= 0, got -1"),
    (["--coord-weight", "nan"], "--coord-weight.*finite number >= 0, got nan"),
    (["--coord-weight", "heavy"], "--coord-weight.*invalid float value"),
    (["--category-weights", "camera"], "--category-weights.*CATEGORY=WEIGHT"),
    (["--category-weights", "camera=lots"], "--category-weights.*CATEGORY=WEIGHT"),
    (["--category-weights", "cup=2"], "--category-weights.*unknown category 'cup'"),
    (["--category-weights", "camera=0"], "--category-weights.*'camera' must be a finite number > 0, got 0.0"),
    (["--category-weights", "mug=2,mug=3"], "--category-weights.*'mug' is given twice"),
    (["--anchor-weight", "1"], "--anchor-weight.*needs init"),
    (["--anchor-weight", "-1", "--init", "x.pt"], "--anchor-weight.*finite number >= 0, got -1"),
    (["--anchor-weight", "strong"], "--anchor-weight.*invalid float value"),
    (["--ema-decay", "1"], "--ema-decay.*between 0 and 1.*got 1.0"),
    (["--ema-decay", "slow"], "--ema-decay.*invalid float value"),
    (["--time-budget-min", "0"], "--time-budget-min.*finite time > 0"),
    (["--time-budget-min", "-5"], "--time-budget-min.*finite time > 0.*got -5 min"),
    (["--time-budget-min", "nan"], "--time-budget-min.*finite time > 0"),
])
def test_cli_refuses_bad_size_head_and_snapshot_options_before_any_work(tmp_path, capsys, argv, match):
    import re

    out = tmp_path / "out"
    try:  # argparse choices exit; config checks return the CLI's error code
        code = main(["train", "--preset", "tiny", "--data", str(FIXTURE), "--out", str(out), *argv])
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert "error:" in err and re.search(match, err), err
    assert not out.exists()

