"""bench/closed_loop_ceiling.py: the label list it trains on, its resume, and bad arguments refused before any work."""
from __future__ import annotations

import json

import pytest

from lapose.formats import nocs_dataset as nd

CAMERA = {"K": [[591.0, 0.0, 322.5], [0.0, 590.2, 244.1], [0.0, 0.0, 1.0]], "width": 640, "height": 480}


def _sequences(folder, seeds, camera=CAMERA, frames=2):
    """``lapose data sequence``-shaped folders (list file and camera only: nothing is rendered)."""
    for seed in seeds:
        seq = folder / f"seq{seed}"
        (seq / "nocs").mkdir(parents=True)
        (seq / "test_list.txt").write_text("".join(f"nocs/{i:06d}\n" for i in range(frames)))
        (seq / "camera.json").write_text(json.dumps(camera))
    return folder


def _replay(folder):
    folder.mkdir()
    (folder / "train_list.txt").write_text("train/00000/0000\n")
    return folder


def test_the_label_list_names_every_frame_of_the_sequences_where_they_are(tmp_path, bench_script):
    bench = bench_script("closed_loop_ceiling")
    train_set = _sequences(tmp_path / "heldout", [201, 202], frames=3)
    sequences = bench.sequences_of(train_set, "--train-set")
    labels = tmp_path / "out" / "labels"
    assert bench.write_labels(sequences, bench.common_camera(sequences, "--train-set"), labels) == 6
    # the dataset reader resolves each listed prefix to the sequence's own frame, not a copy under OUT
    assert nd.dataset_prefixes(labels, "train") == [str((train_set / f"seq{s}" / "nocs" / f"{i:06d}").resolve())
                                                   for s in (201, 202) for i in range(3)]
    assert json.loads((labels / "camera.json").read_text()) == CAMERA
    assert sorted(p.name for p in (train_set / "seq201").iterdir()) == ["camera.json", "nocs", "test_list.txt"]


def test_a_written_model_is_not_trained_again_and_the_gains_are_ceiling_minus_base(tmp_path, bench_script,
                                                                                   monkeypatch):
    bench = bench_script("closed_loop_ceiling")
    train_set, other = _sequences(tmp_path / "heldout", [201]), _sequences(tmp_path / "val", [301])
    out = tmp_path / "out"
    (out / "train").mkdir(parents=True)
    (out / "train" / "model.pt").write_bytes(b"weights")
    (out / "train.json").write_text(json.dumps({"steps": 999, "seconds": 900.0}))
    hits = {("heldout", "base"): 138, ("heldout", "train"): 196, ("val", "base"): 99, ("val", "train"): 109}

    def fake_score(ckpt, sequences, runs, core):
        which = "base" if ckpt.endswith("lapose_default.pt") else "train"
        return {"true_instances": 288, "within_10deg_0.2d": hits[(runs.parent.name, which)] / 288}

    def no_training(*args, **kwargs):
        raise AssertionError("trained again although OUT/train/model.pt exists")

    monkeypatch.setattr(bench, "per_frame_score", fake_score)
    monkeypatch.setattr(bench, "run_job", no_training)
    assert bench.main(["--train-set", str(train_set), "--score-set", str(train_set), "--score-set", str(other),
                       "--replay", str(_replay(tmp_path / "bench")), "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["steps"] == 999 and result["frames"] == 2
    assert result["gains"]["heldout"]["gain_points"] == pytest.approx(100 * 58 / 288)
    assert result["gains"]["val"] == pytest.approx({"base": 100 * 99 / 288, "ceiling": 100 * 109 / 288,
                                                    "gain_points": 100 * 10 / 288})


def test_an_out_folder_of_another_run_is_refused_and_left_as_it_is(tmp_path, bench_script, capsys):
    bench = bench_script("closed_loop_ceiling")
    train_set, other = _sequences(tmp_path / "heldout", [201]), _sequences(tmp_path / "val", [301])
    out = tmp_path / "out"
    out.mkdir()
    request = {"train_set": str(other.resolve()), "replay": str((tmp_path / "bench").resolve()), "minutes": 15.0,
               "seed": 0}
    (out / "request.json").write_text(json.dumps(request) + "\n")
    with pytest.raises(SystemExit) as stop:
        bench.main(["--train-set", str(train_set), "--score-set", str(train_set),
                    "--replay", str(_replay(tmp_path / "bench")), "--out", str(out)])
    assert stop.value.code == 2 and "use another --out" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["request.json"]
    assert json.loads((out / "request.json").read_text()) == request


@pytest.mark.parametrize("case, message", [
    ("no_sequences", "--train-set {tmp}/empty: no seq* sequence folders in it"),
    ("no_camera", "--train-set {tmp}/heldout: seq202 has no camera.json"),
    ("other_camera", "--train-set: {tmp}/heldout/seq202/camera.json differs from"),
    ("bad_camera", "--train-set: {tmp}/heldout/seq202/camera.json: not JSON"),
    ("score_set", "--score-set {tmp}/nowhere: no seq* sequence folders in it"),
    ("same_names", "--score-set: two sets share a folder name"),
    ("minutes", "--minutes 0: expected a positive number of minutes"),
    ("core", "--core -1: this machine's CPUs are 0 to"),
    ("replay", "--replay {tmp}/heldout: no train_list.txt in it"),
])
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, bench_script, capsys, case, message):
    bench = bench_script("closed_loop_ceiling")
    train_set = _sequences(tmp_path / "heldout", [201, 202])
    replay, out = _replay(tmp_path / "bench"), tmp_path / "out"
    args = {"train": str(train_set), "score": [str(train_set)], "replay": str(replay), "extra": []}
    seq202 = train_set / "seq202"
    if case == "no_sequences":
        (tmp_path / "empty").mkdir()
        args["train"] = str(tmp_path / "empty")
    elif case == "no_camera":
        (seq202 / "camera.json").unlink()
    elif case == "other_camera":
        (seq202 / "camera.json").write_text(json.dumps({**CAMERA, "width": 1280}))
    elif case == "bad_camera":
        (seq202 / "camera.json").write_text("{not json")
    elif case == "score_set":
        args["score"].append(str(tmp_path / "nowhere"))
    elif case == "same_names":
        args["score"].append(str(_sequences(tmp_path / "other" / "heldout", [301])))
    elif case == "minutes":
        args["extra"] = ["--minutes", "0"]
    elif case == "core":
        args["extra"] = ["--core", "-1"]
    elif case == "replay":
        args["replay"] = str(train_set)
    argv = ["--train-set", args["train"], "--replay", args["replay"], "--out", str(out), *args["extra"]]
    for score_set in args["score"]:
        argv += ["--score-set", score_set]
    with pytest.raises(SystemExit) as stop:
        bench.main(argv)
    assert stop.value.code == 2 and message.format(tmp=tmp_path) in capsys.readouterr().err
    assert not out.exists()
