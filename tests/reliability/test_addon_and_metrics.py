"""Corpus: the add-on importer, `lapose metrics` and the headless scene save."""
from __future__ import annotations

import os
import pickle
import time
from pathlib import Path

import numpy as np
import pytest

from reliability_kit import K, assert_clear_error, assert_untouched, frame_image, run_cli, write_png


# ---------------------------------------------------------------------------- lapose metrics
def _record(n: int = 1) -> dict:
    rt = np.eye(4)
    rt[:3, 3] = [0, 0, 1]
    return {"gt_class_ids": np.ones(n, int), "gt_RTs": np.repeat(rt[None], n, 0), "gt_scales": np.full((n, 3), 0.5),
            "pred_class_ids": np.ones(n, int), "pred_scores": np.full(n, 0.9), "pred_RTs": np.repeat(rt[None], n, 0),
            "pred_scales": np.full((n, 3), 0.5)}


METRICS = [
    ("metrics-empty-results-list", lambda d: (d / "r.pkl").write_bytes(pickle.dumps([])) and [d / "r.pkl"],
     ["r.pkl", "holds no results records"]),
    ("metrics-out-under-a-file", lambda d: (d / "r.pkl").write_bytes(pickle.dumps([_record()])) and
     (d / "afile").write_text("x") and [d / "r.pkl", "--out", d / "afile" / "sub"], ["is a file, not a folder"]),
    ("metrics-missing-results", lambda d: [d / "nope.pkl"], ["results not found", "nope.pkl"]),
    ("metrics-garbage-pkl", lambda d: (d / "r.pkl").write_bytes(b"garbage!") and [d / "r.pkl"],
     ["r.pkl", "not a readable NOCS results pickle"]),
    ("metrics-empty-folder", lambda d: (d / "res").mkdir() or [d / "res"], ["no results_*.pkl files"]),
    ("metrics-missing-field", lambda d: (d / "r.pkl").write_bytes(pickle.dumps(
        [{k: v for k, v in _record().items() if k != "pred_RTs"}])) and [d / "r.pkl"], ["pred_RTs"]),
    ("metrics-nan-score", lambda d: (d / "r.pkl").write_bytes(pickle.dumps([dict(_record(), pred_scores=np.array(
        [np.nan]))])) and [d / "r.pkl"], ["pred_scores"]),
]


@pytest.mark.parametrize("case_id,setup,needles", METRICS, ids=[f"error-{c[0]}" for c in METRICS])
def test_bad_metrics_input_is_a_clear_error(case_id, setup, needles, tmp_path, hashes, capsys):
    args = setup(tmp_path)
    if "--out" not in args:
        args = [*args, "--out", tmp_path / "m"]
    before = hashes(tmp_path)
    rc, _, err = run_cli(["metrics", *args], capsys)
    assert_clear_error(rc, err, *needles)
    assert_untouched(before, hashes(tmp_path))


# ---------------------------------------------------------------------------- the add-on importer
@pytest.fixture()
def ext():
    pytest.importorskip("bpy")
    from pipeline.extension import addon_session

    with addon_session() as module:
        yield module


def _poses(folder: Path, frames: list[int], images: list[str] | None = None, with_files: bool = True) -> Path:
    from lapose.formats import poses as P

    folder.mkdir(parents=True, exist_ok=True)
    records = []
    for k, f in enumerate(frames):
        image = images[k] if images else f"frames/{f:06d}.png"
        if with_files:
            (folder / image).parent.mkdir(parents=True, exist_ok=True)
            write_png(folder / image, frame_image(k % 6))
        inst = P.PoseInstance.from_metric(1, "mug", np.eye(3), [0.0, 0.0, 0.8], [0.08, 0.1, 0.08], score=0.9,
                                          bbox=[10, 10, 50, 50])
        records.append(P.FramePoses(f, image, np.array(K), 160, 120, [inst]))
    return P.write_poses(folder / "poses.jsonl", records)


def test_error_addon_binary_garbage_names_the_file(ext, tmp_path):
    import bpy

    path = tmp_path / "poses.jsonl"
    path.write_bytes(b"\xff\xd8\xff\xe0JFIF" + bytes(range(256)) * 4)  # a JPEG renamed .jsonl
    with pytest.raises(ValueError, match=r"poses\.jsonl:1: not UTF-8 text"):
        ext.blender_io.import_poses(bpy.context.scene, str(path))


def test_error_addon_frame_index_beyond_blender_is_refused_quickly(ext, tmp_path):
    import bpy

    path = _poses(tmp_path, [0, 5_000_000], with_files=False)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="frame index 5000000 is outside Blender's frame range"):
        ext.blender_io.import_poses(bpy.context.scene, str(path))
    assert time.perf_counter() - t0 < 10


def test_result_addon_sparse_frame_numbers_import_quickly(ext, tmp_path):
    import bpy

    path = _poses(tmp_path, [0, 1, 900_000], images=["a.png", "b.png", "c.png"])
    t0 = time.perf_counter()
    summary = ext.blender_io.import_poses(bpy.context.scene, str(path))
    assert time.perf_counter() - t0 < 20 and summary["frames"] == 3
    proxy = next(iter(ext.blender_io.proxies(bpy.context.scene).values()))
    for frame, hidden in ((0, False), (1, False), (2, True), (450_000, True), (900_000, False)):
        bpy.context.scene.frame_set(frame)
        assert proxy.hide_render == hidden, frame


def test_result_addon_missing_images_are_reported(ext, tmp_path):
    import bpy

    path = _poses(tmp_path, [0, 1, 2])
    (tmp_path / "frames" / "000001.png").unlink()
    summary = ext.blender_io.import_poses(bpy.context.scene, str(path))
    assert any("1 of 3 frame images are missing" in w and "000001.png" in w for w in summary["warnings"])
    for f in (tmp_path / "frames").glob("*.png"):
        f.unlink()
    summary = ext.blender_io.import_poses(bpy.context.scene, str(path))
    assert any("3 of 3 frame images are missing" in w and "no footage" in w for w in summary["warnings"])


def test_result_addon_non_sequential_frame_files_are_reported(ext, tmp_path):
    import bpy

    path = _poses(tmp_path, [0, 1, 2], images=["frames/000000.png", "frames/000005.png", "frames/000009.png"])
    summary = ext.blender_io.import_poses(bpy.context.scene, str(path))
    assert any("not numbered in step" in w and "000000.png" in w for w in summary["warnings"])
    sequential = _poses(tmp_path / "ok", [0, 1, 2])
    assert ext.blender_io.import_poses(bpy.context.scene, str(sequential))["warnings"] == []


def test_result_scene_save_writes_nothing_in_home(tmp_path, monkeypatch):
    """`lapose run --blend` / `lapose addon scene`: Blender's user folders are a temp dir, also with bpy loaded."""
    pytest.importorskip("bpy")
    from pipeline.extension import BLENDER_USER_VARIABLES, write_preview_scene

    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    for name in BLENDER_USER_VARIABLES + ("XDG_CONFIG_HOME",):
        monkeypatch.delenv(name, raising=False)
    path = _poses(tmp_path / "shot", [0, 1])
    write_preview_scene(path, tmp_path / "shot" / "scene.blend")
    assert (tmp_path / "shot" / "scene.blend").stat().st_size > 0
    assert [str(p.relative_to(home)) for p in home.rglob("*")] == []
    assert all(name not in os.environ for name in BLENDER_USER_VARIABLES)  # restored afterwards


# ---------------------------------------------------------------------------- lapose eval
SAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sample_sequence"

EVAL = [
    ("eval-out-under-a-file", lambda d, c: (d / "afile").write_text("x") and
     ["--ckpt", c, "--data", SAMPLE, "--out", d / "afile" / "sub"], ["is a file, not a folder"]),
    ("eval-data-missing", lambda d, c: ["--ckpt", c, "--data", d / "nope", "--out", d / "e"],
     ["--data", "nope", "is not a folder"]),
    ("eval-ckpt-missing", lambda d, c: ["--ckpt", d / "nope.pt", "--data", SAMPLE, "--out", d / "e"],
     ["nope.pt", "not found"]),
    ("eval-limit-zero", lambda d, c: ["--ckpt", c, "--data", SAMPLE, "--out", d / "e", "--limit", "0"],
     ["--limit must be >= 1"]),
    ("eval-detections-missing", lambda d, c: ["--ckpt", c, "--data", SAMPLE, "--out", d / "e", "--detections",
                                              d / "nope.pkl"], ["nope.pkl"]),
]


@pytest.mark.parametrize("case_id,setup,needles", EVAL, ids=[f"error-{c[0]}" for c in EVAL])
def test_bad_eval_input_is_a_clear_error(case_id, setup, needles, tmp_path, tiny_ckpt, hashes, capsys):
    args = setup(tmp_path, tiny_ckpt)
    before = hashes(tmp_path)
    rc, _, err = run_cli(["eval", *args, "--device", "cpu", "--no-progress", "--quiet"], capsys)
    assert_clear_error(rc, err, *needles)
    assert not (tmp_path / "e").exists()
    assert_untouched(before, hashes(tmp_path))
