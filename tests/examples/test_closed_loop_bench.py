"""bench/bench_closed_loop.py: the curves' bookkeeping, on run folders that already hold their results."""
from __future__ import annotations

import json
from pathlib import Path

import pytest


def _fake_run(folder, corrections, seconds, hits_after, hits_before=100, n=288):
    """A run.sh output folder as the bench reads it (result.json), without running anything."""
    folder.mkdir(parents=True)
    score = lambda hits: {"true_instances": n, "within_10deg_0.2d": hits / n}  # noqa: E731
    (folder / "result.json").write_text(json.dumps({
        "corrections": corrections, "labelled_instances": 12 * corrections, "samples": 60,
        "train": {"steps": 1000, "seconds": seconds}, "before": score(hits_before), "after": score(hits_after)}))


def test_the_curves_are_the_means_over_seeds_of_the_runs_it_finds(tmp_path, bench_script):
    bench = bench_script("bench_closed_loop")
    out, data = tmp_path / "bench", tmp_path / "data"
    data.mkdir()
    _fake_run(out / "c5_t15_s0", 5, 900.0, 110)
    _fake_run(out / "c5_t15_s1", 5, 880.0, 118)
    _fake_run(out / "c20_t15_s0", 20, 890.0, 130)
    _fake_run(out / "c20_t15_s1", 20, 910.0, 136)
    report_path, plot_path = tmp_path / "report.json", tmp_path / "curve.png"
    assert bench.main(["--data", str(data), "--replay", str(data), "--out", str(out), "--variants", "c5_t15,c20_t15",
                       "--seeds", "0,1", "--json", str(report_path), "--plot", str(plot_path)]) == 0
    summary = json.loads(report_path.read_text())["summary"]
    assert summary["base"] == {"heldout": pytest.approx(100 * 100 / 288)}
    c5, c20 = summary["variants"]["c5_t15"], summary["variants"]["c20_t15"]
    assert c5["seeds"] == [0, 1] and c5["corrected_instances"] == 5
    assert c5["heldout"]["runs"] == pytest.approx([100 * 110 / 288, 100 * 118 / 288])
    assert c20["heldout"]["mean"] == pytest.approx(100 * 133 / 288)
    assert c20["heldout"]["gain_points"] == pytest.approx(100 * 33 / 288)
    assert c20["train_minutes"] == pytest.approx(900.0 / 60)
    assert plot_path.stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (["--variants", "c7_t15"], "--variants: unknown c7_t15"),
    (["--seeds", "0,one"], "--seeds '0,one': expected whole numbers"),
    (["--second-set", "/nonexistent/val"], "--second-set /nonexistent/val: not a folder"),
    (["--forgetting", "c20_t16"], "--forgetting: unknown c20_t16"),
    (["--core", "-1"], "--core -1: this machine's CPUs are 0 to"),
    (["--core", "4096"], "--core 4096: this machine's CPUs are 0 to"),
    (["--variants", "c0_t15,c20_t15"], "--variants: c0_t15 corrects nothing"),
    (["--recipe", "self-teach"], "--recipe: invalid choice: 'self-teach'"),
    (["--recipe", "self-train", "--unseen-set", "/nonexistent/third"], "--unseen-set /nonexistent/third: not a folder"),
])
def test_bad_arguments_are_refused_before_any_run(tmp_path, bench_script, capsys, args, message):
    bench = bench_script("bench_closed_loop")
    out = tmp_path / "bench"
    with pytest.raises(SystemExit) as stop:
        bench.main(["--data", str(tmp_path), "--replay", str(tmp_path), "--out", str(out), *args])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_the_unseen_set_may_not_be_the_second_set(tmp_path, bench_script, capsys):
    bench = bench_script("bench_closed_loop")
    out, second = tmp_path / "bench", tmp_path / "val"
    second.mkdir()
    with pytest.raises(SystemExit) as stop:
        bench.main(["--data", str(tmp_path), "--replay", str(tmp_path), "--out", str(out), "--recipe", "self-train",
                    "--second-set", str(second), "--unseen-set", str(tmp_path / "." / "val")])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--unseen-set" in err and "the same folder as --second-set" in err
    assert "the self-training learns from" in err and not out.exists()


def test_the_self_training_recipe_runs_run_sh_with_it_and_scores_every_set(tmp_path, bench_script, monkeypatch):
    """--recipe self-train: run.sh gets SELF_TRAIN=on, the 1:2:9 mix and the second set to learn from, never the
    unseen set; the control without corrections is the curve's 0; --skip-missing runs nothing."""
    bench = bench_script("bench_closed_loop")
    out, data, second, unseen = (tmp_path / n for n in ("bench", "data", "val", "third"))
    for folder in (data, second, unseen):
        folder.mkdir()
    shares = {"second_set": 0.4, "unseen_set": 0.3}
    scored = []

    def fake_set_score(ckpt, scored_set, runs, args):
        scored.append((scored_set, runs.name))
        bump = 0.0 if "lapose_default" in ckpt else 0.1
        return {"true_instances": 288, "within_10deg_0.2d": shares[scored_set] + bump}

    envs = {}

    def fake_run_job(cmd, env, core):
        run = Path(cmd[-1])
        envs[run.name] = env
        corrections = int(env["K_PER_SEQ"]) * int(env["CORRECT_SEQS"])
        _fake_run(run, corrections, 60.0 * float(env["TIME_MIN"]), 150 + corrections)
        return "closed loop: before 34.7% after 52.1%\n"

    monkeypatch.setattr(bench, "set_score", fake_set_score)
    monkeypatch.setattr(bench, "run_job", fake_run_job)
    report_path, plot_path = tmp_path / "report.json", tmp_path / "curve.png"
    common = ["--data", str(data), "--replay", str(data), "--out", str(out), "--recipe", "self-train",
              "--second-set", str(second), "--unseen-set", str(unseen), "--seeds", "0"]
    assert bench.main([*common, "--variants", "c0_t15,c20_t15"]) == 0
    assert set(envs) == {"c0_t15_s0", "c20_t15_s0"}
    env = envs["c0_t15_s0"]
    assert (env["SELF_TRAIN"], env["SELF_TRAIN_MIX"], env["REPLAY_MIX"], env["K_PER_SEQ"]) == ("on", "2", "9", "0")
    assert env["SELF_TRAIN_EXTRA"] == str(second) and str(unseen) not in env.values()
    assert {"base_second", "base_unseen"} <= {name for _, name in scored}

    def refuse(*_):
        raise AssertionError("--skip-missing ran a job")

    monkeypatch.setattr(bench, "run_job", refuse)
    assert bench.main([*common, "--skip-missing", "--json", str(report_path), "--plot", str(plot_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["recipe_name"] == "self-train" and report["recipe"]["SELF_TRAIN"] == "on"
    summary = report["summary"]
    assert set(summary["variants"]) == {"c0_t15", "c20_t15"}   # the others have no run and are left out
    assert summary["base"]["unseen_set"] == pytest.approx(30.0)
    assert summary["variants"]["c0_t15"]["unseen_set"]["gain_points"] == pytest.approx(10.0)
    assert summary["variants"]["c20_t15"]["heldout"]["runs"] == pytest.approx([100 * 170 / 288])
    assert plot_path.stat().st_size > 10_000
