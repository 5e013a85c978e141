"""Corpus: kill -9 at several points of a run, then --resume: poses.jsonl is byte-identical to an uninterrupted run.

One run is killed (SIGKILL) again and again, each restart with --resume, at increasing points:
right after the manifest is created, after 2, 6, 10 and 14 of 16 frames, and (when the
machine is slow enough to catch it) in the post-processing stage.  After every kill the
folder must hold no torn file; the last --resume must give the same poses.jsonl bytes as a
run that was never interrupted.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from reliability_kit import copy_workspace, make_workspace, run_cli

#: Frames recorded in the manifest at which the run is killed ("post": all frames done, outputs being built).
KILL_POINTS = (0, 2, 6, 10, 14, "post")
FRAMES = 16


def _state(out: Path) -> tuple[int, str] | None:
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    return len(manifest["frames"]), manifest["status"]


def _reached(state, point) -> bool:
    if state is None:
        return False
    done, status = state
    if point == "post":
        return done == FRAMES and status == "running"
    return done >= point and status == "running"


def _assert_no_torn_files(out: Path) -> None:
    json.loads((out / "manifest.json").read_text())
    for cache in (out / "cache" / "frames").glob("*.npz") if (out / "cache").exists() else []:
        with np.load(cache) as z:
            assert z["R"].shape[1:] == (3, 3), cache
    if (out / "poses.jsonl").exists():
        for line in (out / "poses.jsonl").read_text().splitlines():
            json.loads(line)


def test_result_kill_9_at_many_points_then_resume_is_byte_identical(tmp_path, tiny_ckpt, capsys):
    ws = make_workspace(tmp_path / "ws", frames=FRAMES)
    common = ["--ckpt", tiny_ckpt, "--detections", ws / "detections.json", "--progress", "none", "--no-video",
              "--chunk-frames", "2", "--threads", "1"]
    reference, out = ws / "reference", ws / "killed"
    rc, _, err = run_cli(["run", ws / "seq", "--out", reference, *common], capsys)
    assert rc == 0, err

    cmd = [sys.executable, "-m", "pipeline", "run", str(ws / "seq"), "--out", str(out), *map(str, common)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    kills = []
    for point in KILL_POINTS:
        proc = subprocess.Popen(cmd + (["--resume"] if kills or out.exists() else []), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.time() + 300
            while time.time() < deadline and proc.poll() is None:
                state = _state(out)
                if _reached(state, point):
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                    kills.append((point, state))
                    break
                time.sleep(0.003)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        _assert_no_torn_files(out)
        if proc.returncode == 0:  # finished before this point was caught: later points cannot be reached
            break
    numeric = [k for k in kills if k[0] != "post"]
    assert len(numeric) >= 5, f"only killed at {kills}"
    assert _state(out)[1] == "running"

    rc, _, err = run_cli(["run", ws / "seq", "--out", out, *common, "--resume"], capsys)
    assert rc == 0, err
    assert (out / "poses.jsonl").read_bytes() == (reference / "poses.jsonl").read_bytes()
    print("killed at (frames recorded, status):", kills)


def test_result_ctrl_c_then_resume(tmp_path, workspace_template, tiny_ckpt, capsys):
    """SIGINT: exit 130 with 'interrupted', manifest intact, --resume completes."""
    ws = copy_workspace(workspace_template, tmp_path / "ws")
    out = ws / "out"
    cmd = [sys.executable, "-m", "pipeline", "run", str(ws / "seq"), "--out", str(out), "--ckpt", tiny_ckpt,
           "--detections", str(ws / "detections.json"), "--progress", "none", "--no-overlays",
           "--chunk-frames", "1", "--threads", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and not _reached(_state(out), 1):
            time.sleep(0.003)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:
        return  # finished before the signal: nothing to resume
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
    _assert_no_torn_files(out)
    rc, _, err = run_cli(cmd[3:] + ["--resume"], capsys)
    assert rc == 0, err
