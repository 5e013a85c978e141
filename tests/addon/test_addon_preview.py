"""AR preview rendering: video output and the shadow catcher (the overlay accuracy check is in
test_addon_generated_sequence.py)."""
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import submodule, write_sequence  # noqa: E402

pytestmark = pytest.mark.blender


def test_preview_video_and_shadow_catcher(lp, tmp_path):
    path = write_sequence(tmp_path / "seq", n_frames=3)
    bpy.ops.import_scene.lapose_poses(filepath=path)
    video = tmp_path / "preview.mp4"
    assert bpy.ops.lapose.render_preview(filepath=str(video), kind="VIDEO", samples=1, shadow_catcher=True) \
        == {"FINISHED"}
    assert video.stat().st_size > 1000
    root = submodule("blender_io").find_root(bpy.context.scene)
    plane = [o for o in root.all_objects if o.get("lapose_role") == "shadow_catcher"]
    assert len(plane) == 1 and plane[0].is_shadow_catcher
    import cv2
    cap = cv2.VideoCapture(str(video))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 3


def test_movie_footage_frames_line_up(lp, tmp_path):
    """A movie as footage: scene frame f shows movie frame ``video_frame`` (checked in the render)."""
    import cv2
    import numpy as np

    from addon_testdata import SMALL_K
    from lapose.formats import poses as P

    colours = [(30, 60, 200), (200, 40, 40), (40, 200, 60), (220, 220, 30)]
    movie = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(movie), cv2.VideoWriter_fourcc(*"MJPG"), 10, (SMALL_K.width, SMALL_K.height))
    for c in colours:
        writer.write(np.full((SMALL_K.height, SMALL_K.width, 3), c, np.uint8))
    writer.release()
    # Records for frames 5..7 showing movie frames 1..3 (the pipeline's video_frame).
    frames = [P.FramePoses(5 + k, "clip.avi", SMALL_K.K, SMALL_K.width, SMALL_K.height, [], video_frame=1 + k)
              for k in range(3)]
    path = P.write_poses(tmp_path / "poses.jsonl", frames)
    assert bpy.ops.import_scene.lapose_poses(filepath=str(path)) == {"FINISHED"}
    cam = bpy.context.scene.camera
    assert cam.data.background_images[0].image.source == "MOVIE"
    out = tmp_path / "preview"
    assert bpy.ops.lapose.render_preview(filepath=str(out), samples=1) == {"FINISHED"}
    for k in range(3):
        mean = cv2.imread(str(out / f"preview_{5 + k:04d}.png")).reshape(-1, 3).mean(axis=0)
        assert np.abs(mean - colours[1 + k]).max() < 12, (k, mean)
