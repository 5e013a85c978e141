"""The add-on on a sequence rendered by the data generator (pipeline.synth.sequence).

* import builds camera, footage background and keyed proxies for the generated ``poses_gt.jsonl``;
* the AR preview composited over the generated frames lands on the objects (silhouette IoU vs the
  generator's ground-truth masks);
* training samples exported by the add-on pass the same NOCS/depth/pose consistency check as the
  generator's own NOCS-layout frames.
"""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import consistency, enable_from, submodule  # noqa: E402
from lapose.formats import nocs_dataset as layout  # noqa: E402
from lapose.formats import poses as P  # noqa: E402

pytestmark = pytest.mark.blender

#: Measured on this sequence (docs/blender_addon.md); the misses are anti-aliased edge pixels.
#: A pose a few pixels off, or a wrong K / axis convention, drops the mesh IoU far below 0.9.
MESH_IOU_MIN = 0.90
BOX_IOU_MIN = 0.40
#: NOCS/depth/pose check: p95 of |d·R·x + t − backproject(depth)| per instance, metres.
#: 8-bit NOCS (1/255 of d ≈ 1 mm) + 1 mm depth rounding.
CONSISTENCY_P95_MAX = 0.004
FRAMES = 2


GENERATE = """
import sys
from pipeline.synth.render import RenderConfig
from pipeline.synth.scene import SceneConfig
from pipeline.synth.sequence import SequenceConfig, render_sequence
from lapose.geometry import Intrinsics
if __name__ == "__main__":
    render_sequence(SequenceConfig(
        out=sys.argv[1], frames=int(sys.argv[2]), objects=3, workers=1, seed=5, pool_size=1, progress=False,
        scene=SceneConfig(intrinsics=Intrinsics(240.0, 233.6, 133.1, 92.6, 256, 192), max_distractors=0),
        render=RenderConfig(samples=2, denoise=False)))
"""


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A 2-frame generated sequence, 256×192, 3 objects, shape pool of 1 (= the add-on's proxies).

    Generated in a fresh interpreter: the generator's spawned render workers inherit this process's
    ``sys.path``, which after ``import bpy`` shadows the bpy module with Blender's scripts package.
    """
    pytest.importorskip("pipeline.synth.sequence")
    import os
    import subprocess
    import sys

    from pipeline.extension import repo_root

    folder = tmp_path_factory.mktemp("generated")
    script = folder / "generate_sequence.py"
    script.write_text(GENERATE)
    out = folder / "seq"
    proc = subprocess.run([sys.executable, str(script), str(out), str(FRAMES)], capture_output=True, text=True,
                          timeout=300, cwd=str(repo_root()), env={**os.environ, "PYTHONPATH": str(repo_root())})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return out


def _import(built, sequence, shape):
    enable_from(built.staging.parent)
    assert bpy.ops.import_scene.lapose_poses(filepath=str(sequence / "poses_gt.jsonl"), proxy_shape=shape) \
        == {"FINISHED"}
    return bpy.context.scene, submodule("blender_io")


def test_import_generated_sequence(built, sequence):
    scene, bio = _import(built, sequence, "MESH")
    frames = P.read_poses(sequence / "poses_gt.jsonl")
    cam = bio.lapose_camera(scene)
    bg = cam.data.background_images[0]
    assert bg.image.source == "SEQUENCE" and bg.frame_method == "CROP"
    proxies = bio.proxies(scene)
    assert sorted(proxies) == sorted({i.track_id for f in frames for i in f.instances})
    for f in frames:
        scene.frame_set(f.frame)
        assert bg.image.filepath_from_user(image_user=bg.image_user).endswith(f"frames/{f.frame:06d}.png")
        for inst in f.instances:
            R, t, size = bio.current_pose(proxies[inst.track_id], cam, f.frame)
            np.testing.assert_allclose(t, inst.t, atol=1e-6)
            np.testing.assert_allclose(R, inst.R, atol=1e-6)
            np.testing.assert_allclose(size, inst.size, atol=1e-6)
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _silhouette_ious(built, sequence, shape, out) -> list[float]:
    import cv2

    scene, _ = _import(built, sequence, shape)
    assert bpy.ops.lapose.render_preview(filepath=str(out), kind="IMAGES", samples=4) == {"FINISHED"}
    ious = []
    for f in range(FRAMES):
        composite = cv2.imread(str(out / f"preview_{f:04d}.png")).astype(np.int16)
        footage = cv2.imread(str(sequence / "frames" / f"{f:06d}.png")).astype(np.int16)
        overlay = np.abs(composite - footage).max(axis=2) > 12
        label = layout.read_label(sequence / "nocs" / f"{f:06d}_label.pkl")
        gt = np.isin(layout.read_mask(sequence / "nocs" / f"{f:06d}_mask.png"), label["instance_ids"])
        ious.append(float((overlay & gt).sum() / (overlay | gt).sum()))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return ious


def test_ar_preview_lands_on_objects(built, sequence, tmp_path):
    mesh = _silhouette_ious(built, sequence, "MESH", tmp_path / "mesh")
    box = _silhouette_ious(built, sequence, "BOX", tmp_path / "box")
    print(f"silhouette IoU per frame: mesh {np.round(mesh, 3).tolist()}, box {np.round(box, 3).tolist()}")
    assert min(mesh) >= MESH_IOU_MIN, mesh
    assert min(box) >= BOX_IOU_MIN, box


def test_exported_samples_pass_generator_consistency(built, sequence, tmp_path):
    intr = layout.read_camera(sequence)
    generated = [consistency(layout.load_image(sequence / p), intr.K)
                 for p in layout.read_list(layout.list_file(sequence, "test"))]
    scene, bio = _import(built, sequence, "MESH")
    for item in scene.lapose.items:
        item.verified = True
    root = tmp_path / "dataset"
    assert bpy.ops.lapose.export_training(directory=str(root)) == {"FINISHED"}
    exported = [consistency(layout.load_image(root / p), intr.K) for p in layout.read_list(layout.list_file(root, "train"))]
    print("consistency p95 (m): generated", [{k: round(v[1], 5) for k, v in g.items()} for g in generated],
          "exported", [{k: round(v[1], 5) for k, v in e.items()} for e in exported])
    assert len(exported) == FRAMES
    for per_frame in generated + exported:
        assert per_frame
        for pixels, p95 in per_frame.values():
            assert pixels > 20 and p95 < CONSISTENCY_P95_MAX, per_frame
    # Same objects, same visible pixels (to within edge pixels) as the generator's masks.
    for f, (g, e) in enumerate(zip(generated, exported)):
        assert sorted(g) == sorted(e), (f, g, e)
        for inst_id in g:
            assert abs(g[inst_id][0] - e[inst_id][0]) <= 0.1 * g[inst_id][0] + 10, (f, inst_id, g, e)
    bpy.ops.wm.read_factory_settings(use_empty=True)
