"""Add a missed object through the operator: box on one frame → `lapose add-object` subprocess → new proxy."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import submodule  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.formats.png import encode_png  # noqa: E402
from lapose.geometry import Intrinsics, rot_y  # noqa: E402

pytestmark = pytest.mark.blender

K = Intrinsics(fx=150.0, fy=150.0, cx=79.5, cy=59.5, width=160, height=120)
N_FRAMES = 6


def _object_box(frame: int) -> tuple[int, int, int, int]:
    """The textured object's box (x1, y1, x2, y2 exclusive) in ``frame``: 36x32 px moving 3 px right a frame."""
    return 40 + 3 * frame, 44, 76 + 3 * frame, 76


def _write_footage(folder: Path) -> str:
    """Frames with a textured object the (imaginary) detector missed, and poses.jsonl with one other track."""
    (folder / "frames").mkdir(parents=True)
    texture = np.random.default_rng(0).integers(0, 255, (32, 36, 3), dtype=np.uint8)
    records = []
    for f in range(N_FRAMES):
        img = np.full((K.height, K.width, 3), 70, np.uint8)
        img[::8] = 110  # faint stripes: some background structure
        x1, y1, x2, y2 = _object_box(f)
        img[y1:y2, x1:x2] = texture
        (folder / "frames" / f"{f:06d}.png").write_bytes(encode_png(img[..., ::-1].copy()))
        bottle = P.PoseInstance.from_metric(1, "bottle", rot_y(10.0 * f), [-0.2, 0.0, 1.0], [0.07, 0.2, 0.07],
                                            d=0.22, score=0.9, bbox=[10, 5, 60, 30],
                                            model=P.ModelInfo("lapose-small", "0.1.0"))
        records.append(P.FramePoses(f, f"frames/{f:06d}.png", K.K, K.width, K.height, [bottle]))
    return str(P.write_poses(folder / "poses.jsonl", records))


def _set_command(path: str) -> None:
    prefs = bpy.context.preferences.addons[submodule("blender_io").__package__].preferences
    prefs.lapose_command = path


def test_add_missed_object_through_the_operator(lp, tmp_path):
    poses = _write_footage(tmp_path / "run")
    assert bpy.ops.import_scene.lapose_poses(filepath=poses) == {"FINISHED"}
    scene = bpy.context.scene
    bio, mo = submodule("blender_io"), submodule("missed_object")
    scene.frame_set(2)

    # The placed rectangle projects back to the pixels it was placed on, also after moving it.
    assert bpy.ops.lapose.place_box() == {"FINISHED"}
    box_obj = mo.placed_box(scene)
    assert mo.box_pixels(scene, box_obj) == pytest.approx((40.0, 30.0, 120.0, 90.0), abs=1e-3)  # middle quarter
    mo.place_box(scene, _object_box(2))
    assert mo.box_pixels(scene, box_obj) == pytest.approx(_object_box(2), abs=1e-3)

    # A missing lapose command is reported; nothing is added.
    _set_command(str(tmp_path / "no" / "lapose"))
    with pytest.raises(RuntimeError, match="was not found"):
        bpy.ops.lapose.add_missed_object(category="mug")
    assert sorted(bio.proxies(scene)) == [1]

    _set_command(str(Path(sys.executable).with_name("lapose")))
    # A typed box outside the image: lapose's own error comes back, nothing is added.
    with pytest.raises(RuntimeError, match="outside the 160x120 frame"):
        bpy.ops.lapose.add_missed_object(category="mug", box=(100.0, 50.0, 200.0, 90.0))
    assert sorted(bio.proxies(scene)) == [1]

    # The placed box on frame 2: the object is followed to every frame, posed, and added as track 2.
    assert bpy.ops.lapose.add_missed_object(category="mug") == {"FINISHED"}
    proxies = bio.proxies(scene)
    assert sorted(proxies) == [1, 2] and proxies[2]["lapose_category"] == "mug"
    frames = bio.frames_data(proxies[2])
    assert sorted(frames) == list(range(N_FRAMES))
    for f, data in frames.items():
        y1, x1, y2, x2 = data["orig"]["bbox"]
        bx1, by1, bx2, by2 = _object_box(f)
        inter = max(0, min(x2, bx2) - max(x1, bx1)) * max(0, min(y2, by2) - max(y1, by1))
        iou = inter / ((x2 - x1) * (y2 - y1) + (bx2 - bx1) * (by2 - by1) - inter)
        assert iou > 0.6, (f, data["orig"]["bbox"])
        assert data["orig"]["track_id"] == 2
    # The review list holds the new track; the first track is untouched.
    assert {(i.track_id, i.frame) for i in scene.lapose.items} == {(t, f) for t in (1, 2) for f in range(N_FRAMES)}
    assert sorted(bio.frames_data(proxies[1])) == list(range(N_FRAMES))
    # What the command wrote lies beside the imported poses file.
    out = tmp_path / "run" / "added_objects" / "frame000002_mug_1"
    record = json.loads((out / "added_object.json").read_text())
    assert record["frame"] == 2 and record["followed_frames"] == list(range(N_FRAMES))
    assert (out / "poses.jsonl").is_file()
