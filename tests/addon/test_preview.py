"""AR preview: the composited proxies land on the objects of a generated frame (silhouette IoU)."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import ADDON_MODULE, enable_from, submodule, write_sequence  # noqa: E402
from lapose.formats import nocs_dataset as layout  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import Intrinsics  # noqa: E402

pytestmark = pytest.mark.blender

#: Measured on this 256×192 frame (docs/blender_addon.md): category-mesh proxies 0.942, boxes 0.508;
#: the mesh loss is all anti-aliased edge pixels.  Thresholds leave a margin for render noise; a
#: pose off by a few pixels or a wrong K/axis convention drops the mesh IoU far below 0.9.
MESH_IOU_MIN = 0.90
BOX_IOU_MIN = 0.40


def _generate_frame(folder) -> str:
    """One generator frame (shape pool of 1, so the add-on's proxy meshes are its shapes)."""
    synth = pytest.importorskip("pipeline.synth.render")
    from pipeline.synth.generate import ShapeLibrary, image_rng
    from pipeline.synth.scene import SceneConfig, sample_scene

    intr = Intrinsics(240.0, 233.6, 133.1, 92.6, 256, 192)
    library = ShapeLibrary("test", 1, 0, None)
    (folder / "staging").mkdir(parents=True)
    renderer = synth.Renderer(synth.RenderConfig(samples=2, denoise=False), str(folder / "staging"))
    spec = sample_scene(image_rng(3, "test", 0), SceneConfig(intrinsics=intr, min_objects=3, max_objects=3,
                                                             max_distractors=0), library)
    renderer.build(spec)
    prefix = folder / "000000"
    renderer.render_to_prefix(str(prefix), cycles_seed=0)
    return str(prefix), intr


def _poses_from_label(prefix: str, intr: Intrinsics, out) -> str:
    """A ground-truth poses.jsonl (source gt) for one NOCS-layout frame."""
    label = layout.read_label(prefix + "_label.pkl")
    insts = []
    for k, inst_id in enumerate(label["instance_ids"]):
        R = np.asarray(label["rotations"][k], dtype=np.float64)
        u, _, vt = np.linalg.svd(R)
        cat = label["model_list"][k].split("_")[0]
        insts.append(P.PoseInstance(track_id=inst_id, category=cat, R=u @ vt, t_norm=np.asarray(label["translations"][k], dtype=np.float64) / float(label["scales"][k]),
                                    s_norm=label["size"][k], d=float(label["scales"][k]), source="gt",
                                    bbox=label["bboxes"][k], verified=True))
    frame = P.FramePoses(0, prefix.rsplit("/", 1)[-1] + "_color.png", intr.K, intr.width, intr.height, insts)
    return str(P.write_poses(out, [frame])), label


def _silhouette_iou(built, tmp_path, shape: str) -> dict:
    import cv2

    prefix, intr = _generate_frame(tmp_path / shape)
    poses_path, label = _poses_from_label(prefix, intr, tmp_path / shape / "poses.jsonl")
    enable_from(built.staging.parent)
    assert bpy.ops.import_scene.lapose_poses(filepath=poses_path, proxy_shape=shape) == {"FINISHED"}
    out = tmp_path / shape / "preview"
    assert bpy.ops.lapose.render_preview(filepath=str(out), kind="IMAGES", samples=4) == {"FINISHED"}
    composite = cv2.imread(str(out / "preview_0000.png")).astype(np.int16)
    footage = cv2.imread(prefix + "_color.png").astype(np.int16)
    assert composite.shape == footage.shape
    overlay = np.abs(composite - footage).max(axis=2) > 12
    mask = layout.read_mask(prefix + "_mask.png")
    gt_all = np.isin(mask, label["instance_ids"])
    result = {"all": float((overlay & gt_all).sum() / (overlay | gt_all).sum())}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return result


def test_ar_preview_matches_generated_masks(built, tmp_path):
    ious = {shape: _silhouette_iou(built, tmp_path, shape)["all"] for shape in ("MESH", "BOX")}
    print("silhouette IoU", ious)
    assert ious["MESH"] >= MESH_IOU_MIN, ious
    assert ious["BOX"] >= BOX_IOU_MIN, ious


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
