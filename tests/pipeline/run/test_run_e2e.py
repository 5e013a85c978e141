"""End to end: `lapose run` with a random tiny checkpoint and detections from the GT masks."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.formats.instance_masks import read_frame_masks
from lapose.formats.nocs_results import read_results
from lapose.formats.poses import read_poses, validate_with_jsonschema


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in Path(root).rglob("*") if p.is_file()}


def _args(seq, out, ckpt, *extra):
    return ["run", str(seq["frames"]), "--out", str(out), "--ckpt", ckpt, "--detections", str(seq["detections"]),
            "--progress", "log", "--threads", "1", *extra]


def test_end_to_end_outputs(tmp_path, sequence, tiny_checkpoint, capsys):
    before = _files(tmp_path)
    out = tmp_path / "out"
    assert main(_args(sequence, out, tiny_checkpoint, "--heatmap", "--smooth", "1.5",
                      "--object-size", "bottle.y=0.2")) == 0
    printed = capsys.readouterr().out
    assert "6/6 frames done, 12 objects in 2 tracks, 0 failed" in printed and "objects/s" in printed
    # nothing written outside OUT
    assert {f for f in _files(tmp_path) if not f.startswith("out/")} == before

    lines = (out / "poses.jsonl").read_text().splitlines()
    assert len(lines) == 6
    for line in lines:
        validate_with_jsonschema(json.loads(line))
    frames = read_poses(out / "poses.jsonl")
    assert [f.frame for f in frames] == list(range(6))
    for fp in frames:
        assert fp.width == 160 and fp.height == 120 and fp.image_path(out / "poses.jsonl").is_file()
        assert [i.track_id for i in fp.instances] == [1, 2] and [i.category for i in fp.instances] == ["bottle", "mug"]
        bottle, mug = fp.instances
        assert bottle.size[1] == pytest.approx(0.2)   # --object-size bottle.y=0.2
        assert bottle.extra["scale_source"] == "object_size" and mug.extra["scale_source"] == "scale_net"
        assert set(bottle.uncertainty) <= {"conv", "dino"} and bottle.model.id
        assert bottle.bbox.tolist() == [30, 10 + 2 * fp.frame, 69, 39 + 2 * fp.frame]  # y1 x1 y2 x2 (exclusive), cv2 fills inclusive
    # the network's input masks, per frame under the track ids (the detections' masks here)
    for fp in frames:
        ids = read_frame_masks(out, fp.frame, size_hw=(120, 160))
        for inst, mask in zip(fp.instances, sequence["masks"][fp.frame]):
            np.testing.assert_array_equal(ids == inst.track_id, mask)
        assert set(np.unique(ids)) == {0, 1, 2}
    # one metric scale per track: the size does not breathe
    assert len({tuple(np.round(f.instances[1].size, 12)) for f in frames}) == 1

    for name in (f"frame_{i}.png" for i in range(6)):
        assert (out / "overlays" / name).is_file() and (out / "heatmaps" / name).is_file()
    assert (out / "overlay.mp4").stat().st_size > 0
    assert len(read_results(out / "exports" / "nocs")) == 6
    assert len((out / "exports" / "bop_results.csv").read_text().splitlines()) == 13
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and len(manifest["frames"]) == 6
    assert manifest["inference"]["model"]["sha256"] and manifest["inputs"][0]["index"] == 0

    # a finished run is not redone silently
    assert main(_args(sequence, out, tiny_checkpoint)) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(_args(sequence, out, tiny_checkpoint, "--heatmap", "--smooth", "1.5", "--object-size",
                      "bottle.y=0.2", "--resume")) == 0
    assert "nothing to do" in capsys.readouterr().err


def test_corrupt_frame_is_reported_and_the_rest_processed(tmp_path, sequence, tiny_checkpoint, capsys):
    bad = sequence["frames"] / "frame_3.png"
    bad.write_bytes(bad.read_bytes()[:60])
    out = tmp_path / "out"
    assert main(_args(sequence, out, tiny_checkpoint, "--chunk-frames", "4")) == 1
    printed = capsys.readouterr().out
    assert "1 failed frame(s)" in printed and "FAILED" in printed and "frame_3.png" in printed
    frames = read_poses(out / "poses.jsonl")
    assert len(frames) == 6 and frames[3].instances == [] and frames[3].extra["status"] == "failed"
    assert all(len(f.instances) == 2 for i, f in enumerate(frames) if i != 3)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["frames"]["3"]["status"] == "failed" and manifest["status"] == "complete_with_failures"
    assert not (out / "overlays" / "frame_3.png").exists() and (out / "overlays" / "frame_4.png").exists()
    # --resume retries the failed frame; once it is fixed the run completes
    (sequence["frames"] / "frame_3.png").unlink()
    import shutil
    shutil.copy(sequence["frames"] / "frame_2.png", sequence["frames"] / "frame_3.png")
    assert main(_args(sequence, out, tiny_checkpoint, "--chunk-frames", "4", "--resume")) == 0
    assert len(read_poses(out / "poses.jsonl")[3].instances) == 2


def _outputs(out: Path) -> dict:
    """Everything a resumed run must reproduce (BOP 'time' is a measured runtime, so it is left out)."""
    bop = [",".join(line.split(",")[:6] + line.split(",")[7:])
           for line in (out / "exports" / "bop_results.csv").read_text().splitlines()]
    nocs = read_results(out / "exports" / "nocs")
    return {"poses": (out / "poses.jsonl").read_bytes(), "bop": bop,
            "nocs": [(r["pred_RTs"].tobytes(), r["pred_scales"].tobytes()) for r in nocs],
            "overlays": {p.name: p.read_bytes() for p in sorted((out / "overlays").iterdir())},
            "masks": {p.name: p.read_bytes() for p in sorted((out / "masks").iterdir())}}


def test_resume_after_kill_matches_uninterrupted_run(tmp_path, seq_factory, tiny_checkpoint):
    seq = seq_factory(tmp_path, frames=16, objects=2)
    ref_out, out = tmp_path / "ref", tmp_path / "killed"
    base = ["--chunk-frames", "2", "--no-video"]
    assert main(_args(seq, ref_out, tiny_checkpoint, *base)) == 0

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "pipeline", *_args(seq, out, tiny_checkpoint, *base)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed_with = None
    deadline = time.time() + 600  # generous: the shared 2-core machine can be very busy
    try:
        while time.time() < deadline and proc.poll() is None:
            try:
                frames = json.loads((out / "manifest.json").read_text())["frames"]
            except (OSError, ValueError):
                frames = {}
            if len(frames) >= 2:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                killed_with = len(frames)
                break
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert killed_with is not None, "the run finished before it could be killed"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "running" and len(manifest["frames"]) < 16
    assert not (out / "poses.jsonl").exists()
    for cache in (out / "cache" / "frames").glob("*.npz"):  # a kill never leaves a torn cache file
        with np.load(cache) as z:
            assert z["R"].shape[1:] == (3, 3)
    assert main(_args(seq, out, tiny_checkpoint, *base, "--resume")) == 0
    resumed, reference = _outputs(out), _outputs(ref_out)
    for key in reference:
        assert resumed[key] == reference[key], f"{key} differs after resume"


@pytest.mark.parametrize("case", ["empty", "missing", "bad_ckpt", "scale_as_pose", "category", "bad_dets",
                                  "no_detector", "no_camera", "size_mismatch"])
def test_bad_input_fails_before_work(tmp_path, sequence, tiny_checkpoint, case, capsys, monkeypatch):
    from pipeline.run import models

    out = tmp_path / "out"
    args = _args(sequence, out, tiny_checkpoint)
    expected = {
        "empty": "holds no image files", "missing": "does not exist", "bad_ckpt": "cannot use pose checkpoint",
        "scale_as_pose": "cannot use pose checkpoint", "category": "unknown category 'cup'",
        "bad_dets": "not valid JSON", "no_detector": "train-detector", "no_camera": "--fov",
        "size_mismatch": "320x240 images but the frames are 160x120"}[case]
    if case == "empty":
        (tmp_path / "empty").mkdir()
        args[1] = str(tmp_path / "empty")
    elif case == "missing":
        args[1] = str(tmp_path / "nothing_here")
    elif case == "bad_ckpt":
        (tmp_path / "junk.pt").write_bytes(b"definitely not a checkpoint")
        args[args.index("--ckpt") + 1] = str(tmp_path / "junk.pt")
    elif case == "scale_as_pose":
        args[args.index("--ckpt") + 1] = str(sequence["detections"])
    elif case == "category":
        args += ["--object-size", "cup=0.1"]
    elif case == "bad_dets":
        (tmp_path / "bad.json").write_text("{oops")
        args[args.index("--detections") + 1] = str(tmp_path / "bad.json")
    elif case == "no_detector":
        monkeypatch.setattr(models, "DEFAULT_DETECTOR_CHECKPOINTS", ())
        i = args.index("--detections")
        del args[i:i + 2]
    elif case == "no_camera":
        (sequence["frames"] / "camera.json").unlink()
    elif case == "size_mismatch":
        (sequence["frames"] / "camera.json").write_text(json.dumps(
            {"K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]], "width": 320, "height": 240}))
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("lapose: error:") and expected in err
    assert not out.exists()


def test_video_input_and_results_list(tmp_path, sequence, tiny_checkpoint, capsys):
    import cv2

    from lapose.formats.coco import rle_encode

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (160, 120))
    for i in range(6):
        writer.write(cv2.imread(str(sequence["frames"] / f"frame_{i}.png")))
    writer.release()
    results = [{"image_id": i, "category_id": 6, "score": 0.8, "segmentation": rle_encode(masks[1])}
               for i, masks in enumerate(sequence["masks"])]
    (tmp_path / "results.json").write_text(json.dumps(results))
    out = tmp_path / "out"
    rc = main(["run", str(video), "--out", str(out), "--ckpt", tiny_checkpoint, "--camera",
               str(sequence["frames"] / "camera.json"), "--detections", str(tmp_path / "results.json"),
               "--progress", "none", "--no-overlays"])
    assert rc == 0 and "6/6 frames done, 6 objects in 1 tracks" in capsys.readouterr().out
    frames = read_poses(out / "poses.jsonl")
    assert [f.video_frame for f in frames] == list(range(6)) and frames[0].image_path(out / "poses.jsonl") == video


@pytest.mark.blender
@pytest.mark.slow
def test_blend_scene_is_written_inside_out(tmp_path, sequence, tiny_checkpoint, capsys):
    pytest.importorskip("bpy")
    before = _files(tmp_path)
    out = tmp_path / "out"
    assert main(_args(sequence, out, tiny_checkpoint, "--no-overlays", "--blend")) == 0
    assert "AR-preview scene" in capsys.readouterr().out
    assert (out / "scene.blend").stat().st_size > 0
    assert {f for f in _files(tmp_path) if not f.startswith("out/")} == before
