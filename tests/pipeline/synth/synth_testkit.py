"""Helpers of the data-generator tests (imported by name: the tests folder is on sys.path)."""
import importlib.util

from lapose.geometry.camera import Intrinsics

#: Small camera with non-square pixels and an off-centre principal point (exercises the K → Blender mapping).
SMALL_CAMERA = Intrinsics(150.0, 148.0, 80.3, 59.6, 160, 120)
HAS_BPY = importlib.util.find_spec("bpy") is not None


def small_config(out, images=4, seed=5, split="train", workers=1, **kwargs):
    from pipeline.synth.generate import GenerateConfig
    from pipeline.synth.render import RenderConfig
    from pipeline.synth.scene import SceneConfig

    scene = SceneConfig(intrinsics=SMALL_CAMERA, min_objects=2, max_objects=4, max_distractors=1)
    render = RenderConfig(samples=1, denoise=False, min_label_pixels=16)
    return GenerateConfig(out=str(out), images=images, seed=seed, split=split, workers=workers,
                          threads_per_worker=1, render=render, scene=scene, progress=False, **kwargs)
