"""Corpus: inputs that are unusual but valid give the right result (not an error, not a silent wrong one)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from reliability_kit import (HEIGHT, K, WIDTH, assert_untouched, coco_detections, frame_image, run_cli, write_png)


def run_args(ws: Path, ckpt: str, *extra) -> list:
    return ["run", ws / "seq", "--out", ws / "out", "--ckpt", ckpt, "--detections", ws / "detections.json",
            "--progress", "none", "--no-overlays", "--threads", "1", *extra]


# ---------------------------------------------------------------------------- pixel formats
def test_result_rgba_is_composited_over_grey_not_darkened(tmp_path):
    """Straight alpha: opaque pixels keep their colour exactly, transparent ones become mid-grey."""
    from pipeline.run.inputs import read_image

    rgb = frame_image(0)
    alpha = np.full((HEIGHT, WIDTH, 1), 255, np.uint8)
    alpha[:, :20] = 0        # fully transparent strip
    alpha[:, 20:40] = 128    # half transparent strip
    write_png(tmp_path / "rgba.png", np.concatenate([rgb, alpha], axis=2))
    read = read_image(str(tmp_path / "rgba.png")).astype(int)
    np.testing.assert_array_equal(read[:, 40:], rgb[:, 40:])
    assert np.all(np.abs(read[:, :20] - 128) <= 1)
    expected = rgb[:, 20:40] * (128 / 255) + 127.5 * (1 - 128 / 255)
    assert np.abs(read[:, 20:40] - expected).max() <= 1.5


def test_result_rgba_frames_run_like_rgb_frames(ws, tiny_ckpt, capsys):
    """An opaque RGBA sequence gives the same poses as the RGB one (the issue: 3 objects -> 0 detections)."""
    rc, _, err = run_cli(["run", ws / "seq", "--out", ws / "rgb_out", *run_args(ws, tiny_ckpt)[4:]], capsys)
    assert rc == 0, err
    for png in sorted((ws / "seq").glob("*.png")):
        from pipeline.run.inputs import read_image

        rgb = read_image(str(png))
        write_png(png, np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2))
    rc, out, err = run_cli(run_args(ws, tiny_ckpt), capsys)
    assert rc == 0, err
    a = [json.loads(line)["instances"] for line in (ws / "out" / "poses.jsonl").read_text().splitlines()]
    b = [json.loads(line)["instances"] for line in (ws / "rgb_out" / "poses.jsonl").read_text().splitlines()]
    assert a == b and all(len(inst) == 2 for inst in a)


@pytest.mark.parametrize("kind", ["grey", "grey16", "rgb16", "grey_alpha"])
def test_result_grey_and_16_bit_frames_read_as_documented(tmp_path, kind):
    import cv2

    from pipeline.run.inputs import read_image

    grey8 = np.tile(np.arange(WIDTH, dtype=np.uint8), (HEIGHT, 1))
    path = tmp_path / f"{kind}.png"
    if kind == "grey":
        cv2.imwrite(str(path), grey8)
        expected = np.repeat(grey8[..., None], 3, axis=2)
    elif kind == "grey16":
        cv2.imwrite(str(path), grey8.astype(np.uint16) * 257)
        expected = np.repeat(grey8[..., None], 3, axis=2)
    elif kind == "rgb16":
        rgb = frame_image(1)
        cv2.imwrite(str(path), (rgb.astype(np.uint16) * 257)[..., ::-1])
        expected = rgb
    else:  # grey + opaque alpha (OpenCV cannot write 2 channels; OpenImageIO can)
        import OpenImageIO as oiio

        output = oiio.ImageOutput.create(str(path))
        spec = oiio.ImageSpec(WIDTH, HEIGHT, 2, "uint8")
        spec.alpha_channel = 1
        output.open(str(path), spec)
        output.write_image(np.stack([grey8, np.full_like(grey8, 255)], axis=2))
        output.close()
        expected = np.repeat(grey8[..., None], 3, axis=2)
    read = read_image(str(path))
    assert read.dtype == np.uint8 and read.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_array_equal(read, expected)


# ---------------------------------------------------------------------------- frames
def _mixed_sizes(ws: Path) -> None:
    """Frame 3 at 320x240 (boxes drawn at the same relative place), detections for each size."""
    names = [f"{i:06d}.png" for i in range(6)]
    sizes = [(WIDTH, HEIGHT)] * 6
    sizes[3] = (320, 240)
    write_png(ws / "seq" / names[3], frame_image(3, 320, 240))
    (ws / "detections.json").write_text(json.dumps(coco_detections(names, sizes)))
    (ws / "seq" / "camera.json").unlink()


def test_result_mixed_frame_sizes_with_fov_get_their_own_intrinsics(ws, tiny_ckpt, capsys):
    _mixed_sizes(ws)
    rc, out, err = run_cli(run_args(ws, tiny_ckpt, "--fov", "60"), capsys)
    assert rc == 0, err
    assert "6/6 frames done" in out
    frames = [json.loads(line) for line in (ws / "out" / "poses.jsonl").read_text().splitlines()]
    assert [(f["width"], f["height"]) for f in frames] == [(160, 120)] * 3 + [(320, 240)] + [(160, 120)] * 2
    assert frames[3]["K"][0][2] == pytest.approx(159.5) and frames[0]["K"][0][2] == pytest.approx(79.5)
    assert frames[3]["K"][0][0] == pytest.approx(2 * frames[0]["K"][0][0])


def test_result_mixed_frame_sizes_with_scene_camera(ws, tiny_ckpt, capsys):
    _mixed_sizes(ws)
    scene = {str(i): {"cam_K": sum(K, [])} for i in range(6)}
    scene["3"] = {"cam_K": [300.0, 0, 159.5, 0, 300.0, 119.5, 0, 0, 1]}
    (ws / "seq" / "scene_camera.json").write_text(json.dumps(scene))
    rc, out, err = run_cli(run_args(ws, tiny_ckpt), capsys)
    assert rc == 0, err
    frames = [json.loads(line) for line in (ws / "out" / "poses.jsonl").read_text().splitlines()]
    assert (frames[3]["width"], frames[3]["height"]) == (320, 240) and frames[3]["K"][0][0] == 300.0


def test_result_truncated_video_is_processed_with_a_warning(ws, tiny_ckpt, capsys, tmp_path):
    import cv2

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (WIDTH, HEIGHT))
    for i in range(8):
        writer.write(frame_image(i)[..., ::-1].copy())
    writer.release()
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # the index and the last frames are gone
    from lapose.formats.coco import rle_encode

    from reliability_kit import object_masks

    results = [{"image_id": i, "category_id": 1, "score": 0.9, "segmentation": rle_encode(object_masks(i)[0])}
               for i in range(8)]
    (tmp_path / "results.json").write_text(json.dumps(results))
    rc, out, err = run_cli(["run", cut, "--out", ws / "out", "--ckpt", tiny_ckpt, "--camera",
                            ws / "seq" / "camera.json", "--detections", tmp_path / "results.json",
                            "--progress", "none", "--no-overlays"], capsys)
    declared = cv2.VideoCapture(str(cut)).get(cv2.CAP_PROP_FRAME_COUNT)
    if declared <= 0:
        pytest.skip("this OpenCV build does not report a frame count for a cut AVI")
    assert rc == 0, err
    assert "Traceback" not in err
    assert "WARNING" in out and "truncated" in out and "cut.avi" in out
    assert "truncated" in err


def test_result_corrupt_frame_is_recorded_and_the_rest_processed(ws, tiny_ckpt, capsys, hashes):
    (ws / "seq" / "000002.png").write_bytes((ws / "seq" / "000002.png").read_bytes()[:80])
    before = hashes(ws)
    rc, out, err = run_cli(run_args(ws, tiny_ckpt), capsys)
    assert rc == 1 and "Traceback" not in err
    assert "FAILED" in out and "000002.png" in out and "5/6 frames done" in out
    assert_untouched(before, hashes(ws), ("out/",))


def test_result_resume_redoes_frames_whose_file_changed(ws, tiny_ckpt, capsys, tmp_path):
    """The issue's case 1: remove frame 1, add a frame at the end; --resume must not reuse frame 1's poses."""
    rc, _, err = run_cli(run_args(ws, tiny_ckpt, "--chunk-frames", "2"), capsys)
    assert rc == 0, err
    (ws / "seq" / "000001.png").unlink()
    shutil.copy(ws / "seq" / "000003.png", ws / "seq" / "000020.png")
    rc, out, err = run_cli(run_args(ws, tiny_ckpt, "--chunk-frames", "2", "--resume"), capsys)
    assert rc == 0, err
    assert "6 frames" in err or "resuming" in err
    fresh = tmp_path / "fresh"
    rc, _, err = run_cli(["run", ws / "seq", "--out", fresh, *run_args(ws, tiny_ckpt, "--chunk-frames", "2")[4:]],
                         capsys)
    assert rc == 0, err
    resumed = [json.loads(line) for line in (ws / "out" / "poses.jsonl").read_text().splitlines()]
    reference = [json.loads(line) for line in (fresh / "poses.jsonl").read_text().splitlines()]
    assert [Path(f["image"]).name for f in resumed] == [Path(f["image"]).name for f in reference] == \
        ["000000.png", "000002.png", "000003.png", "000004.png", "000005.png", "000020.png"]
    for a, b in zip(resumed, reference):
        assert a["instances"] == b["instances"], f"frame {a['frame']} kept stale poses"


def test_result_resume_redoes_an_edited_frame_only(ws, tiny_ckpt, capsys):
    import os

    rc, _, err = run_cli(run_args(ws, tiny_ckpt, "--chunk-frames", "2"), capsys)
    assert rc == 0, err
    manifest = json.loads((ws / "out" / "manifest.json").read_text())
    assert all(item["key"].startswith(f"{item['index']:06d}.png:") for item in manifest["inputs"])
    path = ws / "seq" / "000004.png"
    write_png(path, frame_image(1))  # another picture under the same name
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    rc, out, err = run_cli(run_args(ws, tiny_ckpt, "--chunk-frames", "2", "--resume"), capsys)
    assert rc == 0, err
    assert "this invocation: 2 frames" in out  # frame 4's chunk (frames 4 and 5), nothing else
