"""AR preview rendering: video output and the shadow catcher (the overlay accuracy check is in
test_generated_sequence.py)."""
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
