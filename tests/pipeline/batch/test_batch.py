"""``lapose batch``: local and Ray engines give the same outputs as ``lapose run``; re-runs skip and
resume; a killed worker is retried; failures stay with their sequence; bad input stops before work."""
from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import shutil
import signal
import socket
from pathlib import Path

import pytest

from pipeline.cli.main import build_parser, main

from batch_testdata import cut_sequence

RUN_OPTIONS = ["--gt-masks", "--no-overlays", "--progress", "none", "--chunk-frames", "2"]


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One torch thread in this process, as each Ray worker has: faster on a shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def lapose(*argv: str) -> tuple[int, str, str]:
    """``lapose ARGV`` in this process: (exit code, stdout, stderr).  The log handler the command adds
    (bound to the redirected stderr) is removed again, so later tests' capsys still sees the logs."""
    logger = logging.getLogger("lapose")
    handlers = list(logger.handlers)
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(list(argv))
    finally:
        for h in logger.handlers[:]:
            if h not in handlers:
                logger.removeHandler(h)
    return rc, out.getvalue(), err.getvalue()


def batch_json(out: Path) -> dict:
    return json.loads((out / "batch.json").read_text())["sequences"]


def forget_frames(run_dir: Path, indices: list[int]) -> None:
    """Make a finished run half-finished: its manifest no longer records ``indices`` as done."""
    manifest = json.loads((run_dir / "manifest.json").read_text())
    for i in indices:
        manifest["frames"].pop(str(i))
    manifest["status"] = "running"
    (run_dir / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory, sequences, batch_checkpoint):
    """Sequences a and b through ``--engine local``, and a through plain ``lapose run``."""
    root = tmp_path_factory.mktemp("local")
    rc, stdout, _ = lapose("batch", str(sequences["a"]), f"b={sequences['b']}", "--out", str(root / "out"),
                           "--ckpt", batch_checkpoint, *RUN_OPTIONS)
    rc_run, _, _ = lapose("run", str(sequences["a"]), "--out", str(root / "single" / "a"), "--ckpt", batch_checkpoint,
                          *RUN_OPTIONS)
    assert rc_run == 0
    return {"rc": rc, "stdout": stdout, "out": root / "out", "single": root / "single" / "a"}  # same depth: same relative image paths


def test_local_batch_runs_each_sequence_like_lapose_run(local_run):
    out = local_run["out"]
    assert local_run["rc"] == 0
    seqs = batch_json(out)
    assert {n: s["status"] for n, s in seqs.items()} == {"a": "complete", "b": "complete"}
    assert all(s["done"] == s["frames"] == 4 and s["objects"] > 0 for s in seqs.values())
    table = local_run["stdout"]
    assert "sequence" in table and "2/2 sequences complete" in table
    assert [line.split()[:3] for line in table.splitlines()[2:4]] == [["a", "complete", "4/4"], ["b", "complete", "4/4"]]
    # the same bytes as `lapose run` of the same sequence
    assert (out / "a" / "poses.jsonl").read_bytes() == (local_run["single"] / "poses.jsonl").read_bytes()


def test_local_rerun_skips_finished_and_resumes_half_finished(local_run, sequences, batch_checkpoint, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(local_run["out"], out)
    forget_frames(out / "b", [2, 3])
    rc, stdout, _ = lapose("batch", str(sequences["a"]), f"b={sequences['b']}", "--out", str(out),
                           "--ckpt", batch_checkpoint, *RUN_OPTIONS)
    assert rc == 0
    assert {n: s["status"] for n, s in batch_json(out).items()} == {"a": "skipped", "b": "complete"}
    assert json.loads((out / "b" / "summary.json").read_text())["processed_frames"] == 2
    for name in ("a", "b"):
        assert (out / name / "poses.jsonl").read_bytes() == (local_run["out"] / name / "poses.jsonl").read_bytes()


def test_local_sequence_failure_is_recorded_and_the_others_run(local_run, sequences, batch_checkpoint, tmp_path):
    bad = cut_sequence(tmp_path / "bad", range(0, 4))
    (bad / "nocs" / "000003_mask.png").write_bytes(b"not a png")  # found only while running
    out = tmp_path / "out"
    rc, stdout, _ = lapose("batch", str(bad), f"b={sequences['b']}", "--out", str(out), "--ckpt", batch_checkpoint,
                           *RUN_OPTIONS)
    assert rc == 1
    seqs = batch_json(out)
    assert seqs["bad"]["status"] == "failed" and "000003_mask.png" in seqs["bad"]["error"]
    assert seqs["b"]["status"] == "complete"
    assert "FAILED bad" in stdout
    assert (out / "b" / "poses.jsonl").read_bytes() == (local_run["out"] / "b" / "poses.jsonl").read_bytes()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("case, message", [
    ("duplicate", "duplicate sequence names: 'a'"),
    ("missing", "cannot run, nothing was started"),
    ("address", "cannot reach the Ray cluster"),
    ("foreign_out", "holds no lapose batch"),
    ("local_workers", "options of --engine ray"),
    ("empty_list", "names no sequences"),
    ("other_settings", "holds a run made with other inputs or model settings"),
])
def test_bad_input_stops_before_any_work(local_run, sequences, batch_checkpoint, tmp_path, case, message):
    out = tmp_path / "out"
    seqs = [str(sequences["a"]), str(sequences["b"])]
    extra: list[str] = []
    if case == "duplicate":
        seqs.append(str(cut_sequence(tmp_path / "other" / "a", range(2))))
    elif case == "missing":
        seqs.append(str(tmp_path / "nowhere"))
    elif case == "address":
        extra = ["--engine", "ray", "--address", f"127.0.0.1:{_free_port()}"]
    elif case == "foreign_out":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    elif case == "local_workers":
        extra = ["--workers", "2"]
    elif case == "other_settings":  # OUT/a holds a run of other frames
        out.mkdir()
        shutil.copytree(local_run["out"] / "a", out / "a")
        seqs = [f"a={sequences['b']}"]
    elif case == "empty_list":
        (tmp_path / "list.txt").write_text("# nothing yet\n\n")
        seqs, extra = [], ["--list", str(tmp_path / "list.txt")]
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    rc, _, err = lapose("batch", *seqs, "--out", str(out), "--ckpt", batch_checkpoint, *RUN_OPTIONS, *extra)
    assert rc == 2
    assert err.startswith("lapose: error:") and message in err, err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing written, nothing lost
    if case == "missing":
        assert "nowhere" in err


def test_list_file_names_and_relative_paths(sequences, tmp_path):
    from pipeline.batch import read_sequence_list

    shutil.copytree(sequences["a"], tmp_path / "shots" / "a")
    (tmp_path / "list.txt").write_text("# shot list\nshots/a\nhero = shots/a   # the same frames, another name\n")
    assert read_sequence_list(tmp_path / "list.txt") == [("a", str(tmp_path / "shots/a")),
                                                         ("hero", str(tmp_path / "shots/a"))]


# ------------------------------------------------------------------------------------ Ray
def _descends_from_us(pid: int) -> bool:
    """True when ``pid`` is a descendant of this test process (our Ray instance's workers are children
    of its raylet, a child of this process): other Ray jobs on the machine are never touched."""
    for _ in range(6):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        pid = int(stat.rsplit(")", 1)[1].split()[1])
        if pid == os.getpid():
            return True
        if pid <= 1:
            return False
    return False


def _kill_one_worker() -> list[int]:
    """SIGKILL one Ray Data worker of this batch (found by its process title); returns the pids killed."""
    for pid in sorted(int(p) for p in os.listdir("/proc") if p.isdigit()):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "MapWorker(MapBatches(FramePoser))" in cmd and _descends_from_us(pid):
            os.kill(pid, signal.SIGKILL)
            return [pid]
    return []


def _ray_batch(argv: list[str], **engine_options):
    from pipeline.cli.batch import batch_config_from_args
    from pipeline.batch import run_batch

    return run_batch(batch_config_from_args(build_parser().parse_args(["batch", *argv])), progress="none",
                     **engine_options)


@pytest.fixture(scope="module")
def ray_run(ray_instance, tmp_path_factory, sequences, batch_checkpoint, local_run):
    """On 2 Ray workers: a half-finished a (two of its frames forgotten), b from scratch, and a sequence
    with a broken mask that only a worker finds; one worker is killed as soon as the first frames are back."""
    root = tmp_path_factory.mktemp("ray")
    out = root / "out"
    out.mkdir()
    shutil.copytree(local_run["out"] / "a", out / "a")
    forget_frames(out / "a", [0, 3])
    bad = cut_sequence(root / "bad", range(4, 8))
    (bad / "nocs" / "000007_mask.png").write_bytes(b"not a png")
    killed: list[int] = []

    def kill_once(frames_back: int) -> None:
        if not killed:
            killed.extend(_kill_one_worker() or [-1])

    argv = [str(sequences["a"]), f"b={sequences['b']}", str(bad), "--out", str(out), "--engine", "ray",
            "--workers", "2", "--ckpt", batch_checkpoint, *RUN_OPTIONS]
    report = _ray_batch(argv, on_rows=kill_once)
    return {"report": report, "out": out, "killed": killed, "argv": argv}


@pytest.mark.slow
def test_ray_matches_local_despite_a_killed_worker(ray_run, local_run):
    assert ray_run["killed"] and ray_run["killed"][0] > 0  # a worker really died mid-job
    seqs = batch_json(ray_run["out"])
    assert seqs["a"]["status"] == seqs["b"]["status"] == "complete"
    for name in ("a", "b"):
        assert (ray_run["out"] / name / "poses.jsonl").read_bytes() == \
            (local_run["out"] / name / "poses.jsonl").read_bytes()
    assert json.loads((ray_run["out"] / "batch.json").read_text())["workers"] == 2
    # a was half-finished: its forgotten frames 0 and 3 lie in both chunks (of 2), and a chunk with a frame
    # to redo is redone whole (the same batches as an uninterrupted run), so 4 frames were inferred again
    assert json.loads((ray_run["out"] / "a" / "summary.json").read_text())["processed_frames"] == 4


@pytest.mark.slow
def test_ray_failure_inside_a_worker_stays_with_its_frames(ray_run):
    report = ray_run["report"]
    assert not report.ok
    bad = batch_json(ray_run["out"])["bad"]
    assert bad["status"] == "complete_with_failures" and bad["failed_frames"] == 2 and bad["done"] == 2
    manifest = json.loads((ray_run["out"] / "bad" / "manifest.json").read_text())
    assert "worker error" in manifest["frames"]["3"]["error"] and "000007_mask.png" in manifest["frames"]["3"]["error"]
    assert manifest["frames"]["0"]["status"] == "done"  # the other chunk of the same sequence finished
    assert "complete_with_failures" in report.table()


@pytest.mark.slow
def test_ray_rerun_skips_finished_sequences(ray_run):
    a_poses = (ray_run["out"] / "a" / "poses.jsonl").read_bytes()
    argv = [x for x in ray_run["argv"] if "bad" not in x]  # a and b are finished
    report = _ray_batch(argv)
    assert report.ok
    assert {n: s["status"] for n, s in batch_json(ray_run["out"]).items()} == {"a": "skipped", "b": "skipped"}
    assert (ray_run["out"] / "a" / "poses.jsonl").read_bytes() == a_poses
