"""Manifest state handling, atomic writes, NOCS exports and overlay drawing (BOP CSV: tests/formats/test_bop.py)."""
import json

import numpy as np
import pytest

from lapose.formats.nocs_results import read_results
from lapose.geometry import project_box
from pipeline.run import exports, overlays
from lapose.formats.atomic import atomic_write_bytes
from pipeline.run.manifest import RunStateError, prepare_output


def test_prepare_output_states(tmp_path):
    out = tmp_path / "out"
    inf, post = {"model": "a"}, {"smooth": 0}
    manifest, resumed = prepare_output(out, inf, post, [], "0", resume=False, overwrite=False)
    assert not resumed and (out / "manifest.json").exists()
    with pytest.raises(RunStateError, match="--resume .* --overwrite"):
        prepare_output(out, inf, post, [], "0", resume=False, overwrite=False)
    _, resumed = prepare_output(out, inf, {"smooth": 2}, [], "0", resume=True, overwrite=False)
    assert resumed  # post-processing options may change on resume
    with pytest.raises(RunStateError, match="different model"):
        prepare_output(out, {"model": "b"}, post, [], "0", resume=True, overwrite=False)
    (out / "poses.jsonl").write_text("old")
    (out / "mine.txt").write_text("user file")
    prepare_output(out, {"model": "b"}, post, [], "0", resume=False, overwrite=True)
    assert not (out / "poses.jsonl").exists() and (out / "mine.txt").read_text() == "user file"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_text("x")
    with pytest.raises(RunStateError, match="not empty and holds no lapose run"):
        prepare_output(foreign, inf, post, [], "0", resume=False, overwrite=True)


def test_atomic_write_leaves_no_temp_and_keeps_old_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"first")
    import os

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"second")
    assert target.read_bytes() == b"first" and [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_nocs_export_is_readable_by_the_metrics_reader(tmp_path, pose_frame):
    fp = pose_frame()
    extras = {0: {"gt_class_ids": np.array([1]), "gt_RTs": np.eye(4)[None] * [1, 1, 1, 1],
                  "gt_scales": np.ones((1, 3)) / np.sqrt(3), "pred_masks": None}}
    exports.write_nocs_results(tmp_path, [fp], {0: "0000"}, extras)
    (rec,) = read_results(tmp_path)
    inst = fp.instances[1]
    assert np.allclose(rec["pred_RTs"][1][:3, :3], inst.d * inst.R) and np.allclose(rec["pred_RTs"][1][:3, 3], inst.t)
    assert np.allclose(np.linalg.norm(rec["pred_scales"], axis=1), 1.0)
    assert rec["pred_class_ids"].tolist() == [1, 6] and rec["gt_class_ids"].tolist() == [1]


def test_overlay_draws_box_edges_where_projected(tmp_path, pose_frame):
    fp = pose_frame(n=1)
    rgb = np.zeros((96, 128, 3), np.uint8)
    drawn = overlays.draw_frame(rgb, fp)
    inst = fp.instances[0]
    corners = np.round(project_box(inst.R, inst.t, inst.size, fp.K)).astype(int)
    hit = [drawn[max(0, v - 1):v + 2, max(0, u - 1):u + 2].any() for u, v in corners]
    assert all(hit) and rgb.sum() == 0  # the input is not modified
    heat = overlays.draw_heatmap(rgb, fp, [np.ones((96, 128), bool)], (0.001, 0.1))
    assert heat.mean() > drawn.mean()
    paths = []
    for i in range(3):
        paths.append(tmp_path / f"{i}.png")
        overlays.write_png(paths[-1], drawn)
    video = overlays.write_video(tmp_path / "v.mp4", paths, fps=5)
    import cv2

    cap = cv2.VideoCapture(str(video))
    count = 0
    while cap.grab():
        count += 1
    assert count == 3
