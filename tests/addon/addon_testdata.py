"""Test data and helpers for the Blender extension tests (no fixtures here)."""
from __future__ import annotations

import importlib
import json
import sys

import numpy as np

from pipeline.extension import EXTENSION_DIR
from lapose.formats import poses as P
from lapose.formats.png import encode_png
from lapose.geometry import Intrinsics, depth_to_points, nocs_to_camera, rot_x, rot_y, rot_z

REPO_MODULE = "lapose_test"
ADDON_MODULE = f"bl_ext.{REPO_MODULE}.{EXTENSION_DIR}"


def enable_from(folder) -> object:
    """Factory-reset Blender, register ``folder`` as a local extension repo and enable the add-on."""
    import addon_utils
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE,
                                                 custom_directory=str(folder), source="USER")
    addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=None)
    return importlib.import_module(ADDON_MODULE)


def submodule(name: str):
    return sys.modules[f"{ADDON_MODULE}.{name}"]


# --------------------------------------------------------------------------------------
# A small synthetic sequence: footage PNGs + poses.jsonl
# --------------------------------------------------------------------------------------
SMALL_K = Intrinsics(fx=110.0, fy=104.0, cx=41.3, cy=36.2, width=96, height=72)


def make_instances(frame: int) -> list[P.PoseInstance]:
    """Three tracks: bottle (symmetric, all frames), mug (frames 0-3), laptop (frames 1-4)."""
    insts = []
    specs = [(0, "bottle", [-0.12, 0.03, 0.9], [0.07, 0.2, 0.07], 0), (1, "mug", [0.05, 0.05, 0.8],
             [0.12, 0.09, 0.1], 1), (2, "laptop", [0.1, -0.05, 1.3], [0.3, 0.2, 0.3], 2)]
    for track, cat, t, size, k in specs:
        if (cat == "mug" and frame > 3) or (cat == "laptop" and frame < 1):
            continue
        R = rot_y(20.0 * frame + 40 * k) @ rot_x(-25.0 + 3 * k) @ rot_z(5.0 * k)
        t = np.asarray(t) + [0.01 * frame, 0.0, 0.005 * frame]
        unc = {"conv": 1e-3 * (1 + ((frame * 7 + track * 3) % 5)), "dino": 2e-3 * (1 + ((frame + track) % 3))}
        insts.append(P.PoseInstance.from_metric(
            track, cat, R, t, size, d=float(np.linalg.norm(size)) * 1.02, score=0.8, bbox=[1, 2, 30, 40],
            uncertainty=unc, model=P.ModelInfo("lapose-tiny", "0.1.0"),
            handle_visible=True if cat == "mug" else None))
    return insts


def write_sequence(folder, n_frames: int = 5, K: Intrinsics = SMALL_K, footage: bool = True) -> str:
    """Write ``frames/000000.png ...`` (distinct flat colours) and ``poses.jsonl``; returns its path."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "frames").mkdir(exist_ok=True)
    frames = []
    for f in range(n_frames):
        if footage:
            img = np.zeros((K.height, K.width, 3), np.uint8)
            img[:] = (40 + 30 * f, 90, 160 - 20 * f)
            img[:, : K.width // 3] = (200, 200 - 30 * f, 50)
            # numpy PNG writer (no OpenCV): the same helper runs under other bpy versions' Pythons.
            (folder / "frames" / f"{f:06d}.png").write_bytes(encode_png(img[..., ::-1].copy()))
        frames.append(P.FramePoses(f, f"frames/{f:06d}.png", K.K, K.width, K.height, make_instances(f)))
    return str(P.write_poses(folder / "poses.jsonl", frames))


def jsonl(path) -> list[dict]:
    return [json.loads(line) for line in open(path, encoding="utf-8") if line.strip()]


def consistency(sample, K: np.ndarray) -> dict:
    """Per instance: pixel count and p95 distance (m) between NOCS lifted by the label pose and depth."""
    label = sample.label
    points = depth_to_points(sample.depth, K)
    out = {}
    for k, inst_id in enumerate(label["instance_ids"]):
        m = sample.instance_mask(inst_id) & (sample.depth > 0)
        X = nocs_to_camera(sample.coord[m], label["rotations"][k], label["translations"][k], label["scales"][k])
        out[int(inst_id)] = (int(m.sum()), float(np.percentile(np.linalg.norm(X - points[m], axis=1), 95)))
    return out
