"""Corpus: `lapose run` writes only into a folder it created or that holds its own manifest.

A folder whose entries merely have output names is not a run; `--overwrite` deletes only the
files a manifest lists; a user's file where the run needs a path stops the run before work.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from reliability_kit import assert_clear_error, assert_untouched, copy_workspace, run_cli


def run_args(ws: Path, ckpt: str, out: Path, *extra) -> list:
    return ["run", ws / "seq", "--out", out, "--ckpt", ckpt, "--detections", ws / "detections.json",
            "--progress", "none", "--no-video", "--threads", "1", *extra]


def _fake_run_folder(out: Path) -> None:
    """The issue's reproduction: entries that merely have output names, and no manifest."""
    (out / "cache").mkdir(parents=True)
    (out / "overlays").mkdir()
    (out / "cache" / "important.txt").write_text("x")
    (out / "overlays" / "my.png").write_text("x")
    (out / "summary.json").write_text("{}")


FOREIGN = [
    ("out-is-a-file", lambda out: out.write_text("a file"), [], ["is a file, not a folder"]),
    ("out-parent-is-a-file", lambda out: out.write_text("a file"), ["sub"], ["is a file, not a folder"]),
    ("out-holds-user-files", lambda out: out.mkdir() or (out / "holiday.jpg").write_text("x"), [],
     ["not empty and holds no lapose run", "holiday.jpg"]),
    ("out-looks-like-a-run", _fake_run_folder, [], ["not empty and holds no lapose run"]),
    ("out-looks-like-a-run-overwrite", _fake_run_folder, ["--overwrite"], ["not empty and holds no lapose run"]),
    ("out-looks-like-a-run-resume", _fake_run_folder, ["--resume"], ["not empty and holds no lapose run"]),
    ("out-empty-manifest", lambda out: out.mkdir() or (out / "manifest.json").write_text("{}"), ["--overwrite"],
     ["not a lapose run manifest"]),
    ("out-garbage-manifest", lambda out: out.mkdir() or (out / "manifest.json").write_bytes(b"\xff\xfe\x00"),
     ["--resume"], ["not a lapose run manifest"]),
]


@pytest.mark.parametrize("case_id,setup,extra,needles", FOREIGN, ids=[f"error-{c[0]}" for c in FOREIGN])
def test_foreign_output_folder_is_refused_untouched(case_id, setup, extra, needles, ws, tiny_ckpt, hashes, capsys):
    out = ws / "out"
    setup(out)
    target = out / "sub" if extra[:1] == ["sub"] else out
    before = hashes(ws)
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, target, *[e for e in extra if e != "sub"]), capsys)
    assert_clear_error(rc, err, *needles)
    assert_untouched(before, hashes(ws))


@pytest.fixture(scope="module")
def finished_template(workspace_template, tiny_ckpt, tmp_path_factory):
    """A workspace with a complete run in out/ (tiny model, 6 frames, overlays on), made once per module."""
    from pipeline.cli.main import main

    ws = copy_workspace(workspace_template, tmp_path_factory.mktemp("finished") / "ws")
    assert main([str(a) for a in run_args(ws, tiny_ckpt, ws / "out")]) == 0
    return ws


@pytest.fixture()
def finished_run(ws, finished_template):
    """A copy of the finished run in this test's ws/out (its manifest names the template's input path)."""
    import shutil

    shutil.copytree(finished_template / "out", ws / "out")
    return ws / "out"


def test_error_existing_run_needs_resume_or_overwrite(finished_run, ws, tiny_ckpt, hashes, capsys):
    before = hashes(ws)
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, finished_run), capsys)
    assert_clear_error(rc, err, "already holds a run", "--resume", "--overwrite")
    assert_untouched(before, hashes(ws))


def test_error_user_file_where_the_run_needs_a_folder(finished_run, ws, tiny_ckpt, hashes, capsys):
    import shutil

    shutil.rmtree(finished_run / "exports")
    (finished_run / "exports").write_text("my notes")  # a user's file named like an output folder
    before = hashes(ws)
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, finished_run, "--resume", "--smooth", "1"), capsys)
    assert_clear_error(rc, err, "exports", "a file where the run needs a folder")
    assert_untouched(before, hashes(ws))
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, finished_run, "--overwrite"), capsys)
    assert_clear_error(rc, err, "a file where the run needs a folder")
    assert_untouched(before, hashes(ws))


def test_error_user_file_at_an_output_path(finished_run, ws, tiny_ckpt, hashes, capsys):
    (finished_run / "overlay.mp4").write_text("my own video")  # not written by this run (--no-video)
    before = hashes(ws)
    with_video = [a for a in run_args(ws, tiny_ckpt, finished_run, "--resume") if a != "--no-video"]
    rc, _, err = run_cli(with_video, capsys)
    assert_clear_error(rc, err, "overlay.mp4", "not written by lapose run")
    assert_untouched(before, hashes(ws))


def test_error_resume_with_another_model(finished_run, ws, tiny_ckpt, hashes, capsys, tmp_path):
    from lapose.model.inference import write_random_checkpoint

    other = write_random_checkpoint(str(tmp_path / "other.pt"), "tiny", with_scale_net=True, seed=1)
    before = hashes(ws)
    args = run_args(ws, tiny_ckpt, finished_run, "--resume")
    args[args.index("--ckpt") + 1] = other
    rc, _, err = run_cli(args, capsys)
    assert_clear_error(rc, err, "cannot resume", "model.path", "model.sha256")  # (and the copied input path)
    assert_untouched(before, hashes(ws))


def test_result_overwrite_removes_only_what_the_manifest_lists(finished_run, ws, tiny_ckpt, hashes, capsys):
    manifest = json.loads((finished_run / "manifest.json").read_text())
    assert "overlays/000000.png" in manifest["outputs"] and "cache/frames/000005.npz" in manifest["outputs"]
    (finished_run / "overlays" / "my.png").write_text("user drawing")
    (finished_run / "cache" / "important.txt").write_text("user notes")
    (finished_run / "notes.md").write_text("user notes")
    user = {p: (finished_run / p).read_text() for p in ("overlays/my.png", "cache/important.txt", "notes.md")}
    before = hashes(ws)
    rc, out, err = run_cli(run_args(ws, tiny_ckpt, finished_run, "--overwrite", "--no-overlays"), capsys)
    assert rc == 0, err
    for rel, text in user.items():
        assert (finished_run / rel).read_text() == text
    assert not (finished_run / "overlays" / "000000.png").exists()  # the run's own overlay went (now --no-overlays)
    assert_untouched({p: h for p, h in before.items() if not p.startswith("out/")}, hashes(ws), ("out/",))


def test_result_resume_of_a_finished_run_does_nothing(ws, tiny_ckpt, hashes, capsys):
    finished_run = ws / "out"
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, finished_run), capsys)
    assert rc == 0, err
    before = hashes(ws)
    rc, out, err = run_cli(run_args(ws, tiny_ckpt, finished_run, "--resume"), capsys)
    assert rc == 0 and "Traceback" not in err
    after = hashes(ws)
    assert {p: h for p, h in after.items() if p != "out/manifest.json"} == \
        {p: h for p, h in before.items() if p != "out/manifest.json"}


def test_error_disk_full_then_resume_recovers(ws, tiny_ckpt, hashes, capsys, monkeypatch, tmp_path):
    """ENOSPC while writing the third chunk's cache: exit 2 with a clear message, no torn file, --resume finishes."""
    import errno

    from lapose.formats import atomic
    from pipeline.run import cache

    reference = tmp_path / "reference"
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, reference, "--chunk-frames", "2"), capsys)
    assert rc == 0, err
    real = atomic.atomic_write_bytes
    calls = {"n": 0}

    def full_disk(path, data):
        if str(path).endswith(".npz"):
            calls["n"] += 1
            if calls["n"] == 5:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(cache, "atomic_write_bytes", full_disk)
    out = ws / "out"
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, out, "--chunk-frames", "2"), capsys)
    assert_clear_error(rc, err, "no space left on device", "000004.npz", "--resume")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "running" and len(manifest["frames"]) == 4
    assert not [p for p in out.rglob(".*.tmp")], "a torn temp file was left"
    monkeypatch.setattr(cache, "atomic_write_bytes", real)
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, out, "--chunk-frames", "2", "--resume"), capsys)
    assert rc == 0, err
    assert _same_poses(out, reference)


def _same_poses(out: Path, reference: Path) -> bool:
    """poses.jsonl equal up to the image paths (relative to each output folder)."""
    a = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    b = [json.loads(line) for line in (reference / "poses.jsonl").read_text().splitlines()]
    for rec in a + b:
        rec.pop("image")
    return a == b
