"""`lapose add-object`: follow a hand-placed box, cut masks, pose the one object; bad input stops first."""
import json

import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.formats import poses as P
from pipeline.run.box_track import box_mask, check_box, follow_box

W, H = 160, 120


def _frames(n=8, step=3):
    """Textured 36x32 object moving ``step`` px right per frame over a striped background; its boxes."""
    texture = np.random.default_rng(1).integers(0, 255, (32, 36, 3), dtype=np.uint8)
    frames, boxes = [], []
    for f in range(n):
        img = np.full((H, W, 3), 70, np.uint8)
        img[::8] = 110
        x1 = 30 + step * f
        img[40:72, x1:x1 + 36] = texture
        frames.append(img)
        boxes.append((x1, 40, x1 + 36, 72))
    return frames, boxes


def test_follow_box_both_ways_and_stop_when_lost():
    frames, boxes = _frames()
    got = follow_box(frames, 4, boxes[4])
    assert sorted(got) == list(range(8))
    for k, b in got.items():
        assert np.abs(np.asarray(b) - boxes[k]).max() < 2.0, (k, b, boxes[k])
    # The object vanishes after frame 5: the track stops there.
    frames[6][:] = 70
    frames[7][:] = 70
    assert sorted(follow_box(frames, 4, boxes[4])) == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match="outside the 160x120 frame"):
        check_box((100, 10, 170, 50), W, H)
    with pytest.raises(ValueError, match="smaller than 4x4"):
        check_box((10, 10, 12, 50), W, H)


def test_box_mask_cuts_the_object_from_its_box():
    img = np.full((H, W, 3), 40, np.uint8)
    yy, xx = np.mgrid[:H, :W]
    disc = (yy - 60) ** 2 + (xx - 80) ** 2 < 25 ** 2
    img[disc] = (220, 180, 40)
    mask = box_mask(img, (50, 30, 110, 90))
    iou = (mask & disc).sum() / (mask | disc).sum()
    assert iou > 0.85 and not mask[:, :50].any()
    flat = np.full((H, W, 3), 90, np.uint8)  # nothing to cut: the box is the mask
    assert box_mask(flat, (50, 30, 110, 90)).sum() == 60 * 60


def _run_folder(tmp_path):
    import cv2

    frames, boxes = _frames()
    folder = tmp_path / "run"
    (folder / "frames").mkdir(parents=True)
    K = [[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]]
    records = []
    for f, img in enumerate(frames):
        cv2.imwrite(str(folder / "frames" / f"{f:06d}.png"), img[..., ::-1])
        records.append(P.FramePoses(f, f"frames/{f:06d}.png", np.array(K), W, H, []))
    return str(P.write_poses(folder / "poses.jsonl", records)), boxes


def test_add_object_command(tmp_path, tiny_checkpoint, capsys):
    poses, boxes = _run_folder(tmp_path)
    out = tmp_path / "added"
    box = ",".join(str(v) for v in boxes[3])
    base = ["add-object", poses, "--ckpt", tiny_checkpoint, "--out", str(out), "--no-overlays", "--threads", "1"]
    for extra, message in [(["--frame", "3", "--box", box, "--category", "cup"], "is not one of"),
                           (["--frame", "30", "--box", box, "--category", "mug"], "--frame 30 is not a frame"),
                           (["--frame", "3", "--box", "1,2,3", "--category", "mug"], "X1,Y1,X2,Y2"),
                           (["--frame", "3", "--box", "0,0,500,50", "--category", "mug"], "outside the 160x120")]:
        assert main(base + extra) == 2
        assert message in capsys.readouterr().err and not out.exists()
    assert main(base + ["--frame", "3", "--box", box, "--category", "mug"]) == 0
    assert "followed from frame 3 over 8 frame(s) (0..7); 8 poses in 1 track(s)" in capsys.readouterr().out
    frames = P.read_poses(out / "poses.jsonl")
    assert [len(f.instances) for f in frames] == [1] * 8
    assert {i.track_id for f in frames for i in f.instances} == {1}
    assert all(f.instances[0].category == "mug" for f in frames)
    record = json.loads((out / "added_object.json").read_text())
    assert record["followed_frames"] == list(range(8)) and record["box"] == [float(v) for v in boxes[3]]
    assert len(record["detections"]["annotations"]) == 8
