"""bench/bench_closed_loop.py: the curves' bookkeeping, on run folders that already hold their results."""
from __future__ import annotations

import json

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
])
def test_bad_arguments_are_refused_before_any_run(tmp_path, bench_script, capsys, args, message):
    bench = bench_script("bench_closed_loop")
    out = tmp_path / "bench"
    with pytest.raises(SystemExit) as stop:
        bench.main(["--data", str(tmp_path), "--replay", str(tmp_path), "--out", str(out), *args])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()
