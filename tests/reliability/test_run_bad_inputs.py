"""Corpus: `lapose run` with bad frames, camera, options, checkpoints and detections.

Every case must end in ``lapose: error: ...`` (exit 2) naming the problem, before any work:
no output folder is created and every file of the workspace keeps its hash.
"""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from reliability_kit import K, assert_clear_error, assert_untouched, run_cli, write_png


def base(ws: Path, ckpt: str, *extra) -> list:
    return ["run", ws / "seq", "--out", ws / "out", "--ckpt", ckpt, "--detections", ws / "detections.json",
            "--progress", "none", "--no-overlays", *extra]


def with_input(argv: list, source) -> list:
    return [argv[0], source, *argv[2:]]


def with_value(argv: list, option: str, value) -> list:
    argv = list(argv)
    argv[argv.index(option) + 1] = value
    return argv


def without(argv: list, option: str, takes_value: bool = True) -> list:
    argv = list(argv)
    i = argv.index(option)
    del argv[i:i + (2 if takes_value else 1)]
    return argv


def camera(ws: Path, data, raw: str | None = None) -> None:
    (ws / "seq" / "camera.json").write_text(raw if raw is not None else json.dumps(data))


def detections(ws: Path, edit) -> None:
    data = json.loads((ws / "detections.json").read_text())
    edit(data)
    (ws / "detections.json").write_text(json.dumps(data))


def _set_ann(field, value, index=0):
    return lambda d: d["annotations"][index].__setitem__(field, value)


def _nocs_pkl(ws: Path, record: dict) -> Path:
    path = ws / "dets.pkl"
    path.write_bytes(pickle.dumps(record))
    return path


def _nocs_record(**override) -> dict:
    masks = np.zeros((120, 160, 1), bool)
    masks[30:60, 10:40, 0] = True
    record = {"pred_class_ids": np.array([1]), "pred_bboxes": np.array([[30, 10, 60, 40]]),
              "pred_scores": np.array([0.9]), "pred_masks": masks, "image_path": "seq/000000"}
    record.update(override)
    return record


# (case id, setup(ws, ckpt) -> argv, substrings the message must contain).  A setup chains its side
# effects before the argv with `or` (they return None) or `and` (writes return a byte count > 0).
CASES = [
    # ---- frames
    ("missing-input", lambda ws, c: with_input(base(ws, c), ws / "nope"), ["does not exist", "nope"]),
    ("empty-folder", lambda ws, c: (ws / "empty").mkdir() or with_input(base(ws, c), ws / "empty"),
     ["holds no image files", "empty"]),
    ("folder-of-text-files", lambda ws, c: (ws / "txt").mkdir() or (ws / "txt" / "a.txt").write_text("x") and
     with_input(base(ws, c), ws / "txt"), ["holds no image files"]),
    ("glob-matches-nothing", lambda ws, c: with_input(base(ws, c), str(ws / "seq" / "*.tiff")),
     ["matches no image files"]),
    ("unsupported-file-type", lambda ws, c: (ws / "notes.txt").write_text("x") and
     with_input(base(ws, c), ws / "notes.txt"), ["is neither a folder, a glob, an image nor a video"]),
    ("every-frame-corrupt", lambda ws, c: [p.write_bytes(b"\x89PNG garbage") for p in (ws / "seq").glob("*.png")]
     and base(ws, c), ["none of the 6 frames can be read"]),
    ("garbage-video", lambda ws, c: (ws / "clip.mp4").write_bytes(b"\x00" * 4096) and
     with_input(base(ws, c), ws / "clip.mp4"), ["clip.mp4"]),
    # ---- camera
    ("no-camera", lambda ws, c: (ws / "seq" / "camera.json").unlink() or base(ws, c), ["no camera intrinsics", "--fov"]),
    ("camera-not-json", lambda ws, c: camera(ws, None, "{oops") or base(ws, c), ["camera.json", "not valid JSON"]),
    ("camera-width-null", lambda ws, c: camera(ws, {"K": K, "width": None, "height": 120}) or base(ws, c),
     ["camera.json", "'width' must be a number", "null"]),
    ("camera-width-string", lambda ws, c: camera(ws, {"K": K, "width": "wide", "height": 120}) or base(ws, c),
     ["camera.json", "'width'", "wide"]),
    ("camera-width-fraction", lambda ws, c: camera(ws, {"K": K, "width": 160.5, "height": 120}) or base(ws, c),
     ["'width' must be a positive whole number"]),
    ("camera-K-string", lambda ws, c: camera(ws, {"K": "150 0 79.5 0 150 59.5 0 0 1", "width": 160, "height": 120})
     or base(ws, c), ["camera.json", "field 'K' must be a 3x3 list"]),
    ("camera-K-2x2", lambda ws, c: camera(ws, {"K": [[1, 0], [0, 1]], "width": 160, "height": 120}) or base(ws, c),
     ["field 'K' must be a 3x3 list"]),
    ("camera-nan-cx", lambda ws, c: camera(ws, None, '{"K": [[150, 0, NaN], [0, 150, 59.5], [0, 0, 1]], '
                                                     '"width": 160, "height": 120}') or base(ws, c),
     ["camera.json", "'K[0][2]' must be finite"]),
    ("camera-infinite-focal", lambda ws, c: camera(ws, None, '{"K": [[Infinity, 0, 79.5], [0, 150, 59.5], [0, 0, 1]], '
                                                             '"width": 160, "height": 120}') or base(ws, c),
     ["'K[0][0]' must be finite"]),
    ("camera-principal-point-outside", lambda ws, c: camera(ws, {"K": [[150, 0, 5000], [0, 150, -3000], [0, 0, 1]],
                                                                 "width": 160, "height": 120}) or base(ws, c),
     ["principal point (5000, -3000)", "outside the 160x120 image"]),
    ("camera-negative-focal", lambda ws, c: camera(ws, {"K": [[-150, 0, 79.5], [0, 150, 59.5], [0, 0, 1]],
                                                        "width": 160, "height": 120}) or base(ws, c),
     ["focal lengths must be positive"]),
    ("camera-skew", lambda ws, c: camera(ws, {"K": [[150, 3, 79.5], [0, 150, 59.5], [0, 0, 1]],
                                              "width": 160, "height": 120}) or base(ws, c), ["no skew"]),
    ("camera-size-mismatch", lambda ws, c: camera(ws, {"K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]],
                                                       "width": 320, "height": 240}) or base(ws, c),
     ["320x240 images but the frames are 160x120"]),
    ("camera-file-missing", lambda ws, c: base(ws, c, "--camera", ws / "nope.json"), ["nope.json", "does not exist"]),
    ("camera-and-fov", lambda ws, c: base(ws, c, "--camera", ws / "seq" / "camera.json", "--fov", "60"),
     ["either --camera or --fov"]),
    ("camera-is-a-list", lambda ws, c: camera(ws, [1, 2, 3]) or base(ws, c), ["is neither camera.json"]),
    ("bop-camera-no-size", lambda ws, c: camera(ws, {"fx": 150, "fy": 150, "cx": 79.5, "cy": 59.5}) or base(ws, c),
     ["lacks 'width'/'height'"]),
    ("bop-camera-fx-null", lambda ws, c: camera(ws, {"fx": None, "fy": 150, "cx": 79.5, "cy": 59.5, "width": 160,
                                                     "height": 120}) or base(ws, c), ["'fx' must be a number"]),
    ("scene-camera-bad-id", lambda ws, c: (ws / "seq" / "camera.json").unlink() or
     (ws / "seq" / "scene_camera.json").write_text(json.dumps({"first": {"cam_K": sum(K, [])}})) and base(ws, c),
     ["image id 'first' is not an integer"]),
    ("scene-camera-missing-frame", lambda ws, c: (ws / "seq" / "camera.json").unlink() or
     (ws / "seq" / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": sum(K, [])}})) and base(ws, c),
     ["no cam_K for image id 1"]),
    ("fov-nan", lambda ws, c: base(ws, c, "--fov", "nan"), ["--fov must be a finite number"]),
    ("fov-out-of-range", lambda ws, c: base(ws, c, "--fov", "200"), ["--fov", "(0, 180)"]),
    # ---- options
    ("smooth-nan", lambda ws, c: base(ws, c, "--smooth", "nan"), ["--smooth must be a finite number"]),
    ("smooth-negative", lambda ws, c: base(ws, c, "--smooth", "-1"), ["--smooth must be >= 0"]),
    ("smooth-not-a-number", lambda ws, c: base(ws, c, "--smooth", "abc"), ["--smooth", "invalid float value"]),
    ("fps-nan", lambda ws, c: base(ws, c, "--fps", "nan"), ["--fps must be a finite number"]),
    ("fps-zero", lambda ws, c: base(ws, c, "--fps", "0"), ["--fps must be in (0, 1000]"]),
    ("min-score-above-one", lambda ws, c: base(ws, c, "--min-score", "1.5"), ["--min-score must be in [0, 1]"]),
    ("min-score-nan", lambda ws, c: base(ws, c, "--min-score", "nan"), ["--min-score must be a finite number"]),
    ("chunk-frames-zero", lambda ws, c: base(ws, c, "--chunk-frames", "0"), ["--chunk-frames and --batch-size"]),
    ("batch-size-zero", lambda ws, c: base(ws, c, "--batch-size", "0"), ["--chunk-frames and --batch-size"]),
    ("threads-zero", lambda ws, c: base(ws, c, "--threads", "0"), ["--threads must be at least 1"]),
    ("bop-scene-id-negative", lambda ws, c: base(ws, c, "--bop-scene-id", "-3"), ["--bop-scene-id must be >= 0"]),
    ("object-size-unknown-category", lambda ws, c: base(ws, c, "--object-size", "cup=0.1"), ["unknown category 'cup'"]),
    ("object-size-not-a-number", lambda ws, c: base(ws, c, "--object-size", "mug=big"), ["'big' is not a number"]),
    ("object-size-nan", lambda ws, c: base(ws, c, "--object-size", "mug=nan"), ["--object-size", "nan"]),
    ("object-size-bad-axis", lambda ws, c: base(ws, c, "--object-size", "mug.w=0.1"), ["axis 'w'"]),
    ("track-size-bad", lambda ws, c: base(ws, c, "--track-size", "one=0.1"), ["--track-size"]),
    ("resume-and-overwrite", lambda ws, c: base(ws, c, "--resume", "--overwrite"), ["either --resume or --overwrite"]),
    ("two-detection-sources", lambda ws, c: base(ws, c, "--gt-masks"), ["only one of --detections"]),
    ("no-out", lambda ws, c: without(base(ws, c), "--out"), ["--out is required"]),
    ("unknown-progress", lambda ws, c: base(ws, c, "--progress", "fancy"), ["--progress", "invalid choice"]),
    # ---- checkpoints
    ("ckpt-junk", lambda ws, c: (ws / "junk.pt").write_bytes(b"not a checkpoint") and
     with_value(base(ws, c), "--ckpt", ws / "junk.pt"), ["cannot use pose checkpoint", "junk.pt"]),
    ("ckpt-missing", lambda ws, c: with_value(base(ws, c), "--ckpt", ws / "nope.pt"), ["nope.pt", "does not exist"]),
    ("ckpt-is-json", lambda ws, c: with_value(base(ws, c), "--ckpt", ws / "detections.json"),
     ["cannot use pose checkpoint"]),
    ("scale-ckpt-missing", lambda ws, c: base(ws, c, "--scale-ckpt", ws / "nope_scale.pt"),
     ["scale checkpoint", "does not exist"]),
    ("detector-missing", lambda ws, c: without(base(ws, c), "--detections") + ["--detector", ws / "det.pt"],
     ["det.pt", "does not exist"]),
    ("detector-junk", lambda ws, c: (ws / "det.pt").write_bytes(b"\x00junk") and
     without(base(ws, c), "--detections") + ["--detector", ws / "det.pt"], ["cannot use detector checkpoint"]),
    # ---- detections
    ("detections-missing", lambda ws, c: with_value(base(ws, c), "--detections", ws / "nope.json"),
     ["nope.json", "do not exist"]),
    ("detections-not-json", lambda ws, c: (ws / "detections.json").write_text("{oops") and base(ws, c),
     ["detections.json", "not valid JSON"]),
    ("detections-category-null", lambda ws, c: detections(ws, _set_ann("category_id", None)) or base(ws, c),
     ["annotation 0", "'category_id' must be an integer", "null"]),
    ("detections-score-null", lambda ws, c: detections(ws, _set_ann("score", None)) or base(ws, c),
     ["annotation 0", "'score' must be a finite number"]),
    ("detections-score-nan", lambda ws, c: detections(ws, _set_ann("score", float("nan"))) or base(ws, c),
     ["annotation 0", "'score'"]),
    ("detections-score-above-one", lambda ws, c: detections(ws, _set_ann("score", 7)) or base(ws, c),
     ["'score' 7 is outside [0, 1]"]),
    ("detections-image-id-string", lambda ws, c: detections(ws, _set_ann("image_id", "one")) or base(ws, c),
     ["'image_id' must be an integer"]),
    ("detections-polygon-nan", lambda ws, c: detections(ws, _set_ann(
        "segmentation", [[10, 10, float("nan"), 10, 20, 20]])) or base(ws, c), ["annotation 0", "NaN"]),
    ("detections-polygon-odd", lambda ws, c: detections(ws, _set_ann("segmentation", [[10, 10, 20]])) or base(ws, c),
     ["even count"]),
    ("detections-bad-rle", lambda ws, c: detections(ws, _set_ann("segmentation", {"size": [120, 160],
                                                                                  "counts": [5, 5]})) or base(ws, c),
     ["bad RLE mask"]),
    ("detections-no-mask", lambda ws, c: detections(ws, lambda d: d["annotations"][0].pop("segmentation")) or
     base(ws, c), ["has no mask"]),
    ("detections-no-matching-image", lambda ws, c: detections(ws, lambda d: [im.__setitem__("file_name", f"x{i}.png")
                                                                              for i, im in enumerate(d["images"])])
     or base(ws, c), ["none of its 6 images matches an input frame"]),
    ("detections-image-width-null", lambda ws, c: detections(ws, lambda d: d["images"][0].__setitem__("width", None))
     or base(ws, c), ["'width' must be an integer"]),
    ("detections-unknown-image-id", lambda ws, c: detections(ws, _set_ann("image_id", 99)) or base(ws, c),
     ["image_id 99 is not in 'images'"]),
    ("detections-mask-size-mismatch", lambda ws, c: detections(ws, lambda d: [im.update(width=320, height=240) for im
                                                                              in d["images"]]) or base(ws, c),
     ["mask is 160x120 but the image is 320x240"]),
    ("detections-empty-results-list", lambda ws, c: (ws / "detections.json").write_text("[]") and base(ws, c),
     ["hold no instance"]),
    ("nocs-pkl-nan-score", lambda ws, c: with_value(base(ws, c), "--detections",
                                                    _nocs_pkl(ws, _nocs_record(pred_scores=np.array([np.nan])))),
     ["pred_scores must be finite"]),
    ("nocs-pkl-missing-field", lambda ws, c: with_value(base(ws, c), "--detections", _nocs_pkl(
        ws, {k: v for k, v in _nocs_record().items() if k != "pred_masks"})), ["missing NOCS field(s) pred_masks"]),
    ("nocs-pkl-garbage", lambda ws, c: (ws / "g.pkl").write_bytes(b"\x80\x04garbage") and
     with_value(base(ws, c), "--detections", ws / "g.pkl"), ["g.pkl", "not a readable"]),
    ("gt-masks-without-gt", lambda ws, c: without(base(ws, c), "--detections") + ["--gt-masks"],
     ["--gt-masks: no frame has a ground-truth"]),
]


@pytest.mark.parametrize("case_id,setup,needles", CASES, ids=[f"error-{c[0]}" for c in CASES])
def test_bad_run_input_is_a_clear_error_before_any_work(case_id, setup, needles, ws, tiny_ckpt, hashes, capsys):
    argv = setup(ws, tiny_ckpt)
    before = hashes(ws)
    rc, _, err = run_cli(argv, capsys)
    assert_clear_error(rc, err, *needles)
    assert not (ws / "out").exists(), "an output folder was created for a run that was refused"
    assert_untouched(before, hashes(ws))


def test_error_frame_too_large_is_refused_up_front(ws, tiny_ckpt, hashes, capsys, monkeypatch):
    from pipeline.run import prepare

    monkeypatch.setattr(prepare, "MAX_FRAME_PIXELS", 100 * 100)  # the 160x120 frames stand for a huge one
    before = hashes(ws)
    rc, _, err = run_cli(base(ws, tiny_ckpt), capsys)
    assert_clear_error(rc, err, "000000.png", "160x120", "refused (memory)")
    assert not (ws / "out").exists()
    assert_untouched(before, hashes(ws))


def test_error_mixed_frame_sizes_with_one_camera_file_name_the_frame(ws, tiny_ckpt, hashes, capsys):
    from reliability_kit import frame_image

    write_png(ws / "seq" / "000003.png", np.ascontiguousarray(np.resize(frame_image(3), (240, 320, 3))))
    before = hashes(ws)
    rc, _, err = run_cli(base(ws, tiny_ckpt), capsys)
    assert_clear_error(rc, err, "000003.png", "160x120 images but the frames are 320x240")
    assert not (ws / "out").exists()
    assert_untouched(before, hashes(ws))
