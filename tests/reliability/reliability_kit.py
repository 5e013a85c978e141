"""Helpers of the reliability corpus (issue #13): a small workspace, file hashes, in-process CLI calls.

Every corpus case works in its own copy of a small workspace (six 160x120 frames named
``000000.png`` ..., ``camera.json`` and COCO detections), hashes every file before and after,
and checks the exit code, the message, and that nothing pre-existing changed.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

WIDTH, HEIGHT = 160, 120
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
FRAMES = 6
#: (NOCS class id, x0, y0, colour) of the boxes drawn into the frames (they move 2 px a frame).
OBJECTS = ((1, 10, 30, (200, 50, 50)), (6, 85, 40, (50, 200, 80)))


def object_masks(frame: int, width: int = WIDTH, height: int = HEIGHT) -> list[np.ndarray]:
    masks = []
    for _, x0, y0, _ in OBJECTS:
        m = np.zeros((height, width), bool)
        m[y0:y0 + 39, x0 + 2 * frame:x0 + 2 * frame + 29] = True
        masks.append(m)
    return masks


def frame_image(frame: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """RGB uint8 frame: grey background with the moving coloured boxes."""
    img = np.full((height, width, 3), 90, np.uint8)
    for (_, _, _, colour), m in zip(OBJECTS, object_masks(frame, width, height)):
        img[m] = colour
    return img


def write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    channels = rgb.shape[2] if rgb.ndim == 3 else 1
    order = {3: [2, 1, 0], 4: [2, 1, 0, 3]}.get(channels)
    assert cv2.imwrite(str(path), rgb[..., order] if order else rgb)


def coco_detections(frames: list[str], sizes: list[tuple[int, int]] | None = None) -> dict:
    """COCO dataset dict with RLE masks of the boxes of each frame file name."""
    from lapose.formats.coco import rle_encode

    from lapose.categories import CATEGORIES

    images, anns = [], []
    for i, name in enumerate(frames):
        w, h = sizes[i] if sizes else (WIDTH, HEIGHT)
        images.append({"id": i + 1, "file_name": name, "width": w, "height": h})
        for (cid, *_), m in zip(OBJECTS, object_masks(i, w, h)):
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": cid, "score": 0.9,
                         "segmentation": rle_encode(m)})
    return {"images": images, "annotations": anns,
            "categories": [{"id": k + 1, "name": n} for k, n in enumerate(CATEGORIES)]}


def make_workspace(root: Path, frames: int = FRAMES) -> Path:
    """``root/seq/000000.png ...`` + ``seq/camera.json`` + ``root/detections.json``; returns root."""
    seq = root / "seq"
    seq.mkdir(parents=True)
    names = [f"{i:06d}.png" for i in range(frames)]
    for i, name in enumerate(names):
        write_png(seq / name, frame_image(i))
    (seq / "camera.json").write_text(json.dumps({"K": K, "width": WIDTH, "height": HEIGHT}))
    (root / "detections.json").write_text(json.dumps(coco_detections(names)))
    return root


def copy_workspace(template: Path, dest: Path) -> Path:
    shutil.copytree(template, dest, dirs_exist_ok=True)
    return dest


# ---------------------------------------------------------------------------- hashes
def snapshot(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root`` (symlinks by their target path)."""
    out = {}
    for path in sorted(Path(root).rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = "link:" + os.readlink(path)
        elif path.is_file():
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def assert_untouched(before: dict[str, str], after: dict[str, str], may_write: tuple[str, ...] = ()) -> None:
    """Every pre-existing file is unchanged; new files appear only under ``may_write`` prefixes."""
    changed = [p for p, h in before.items() if after.get(p) != h and not p.startswith(may_write or ("\0",))]
    assert not changed, f"pre-existing files changed or lost: {changed[:5]}"
    new = [p for p in after if p not in before and not (may_write and p.startswith(may_write))]
    assert not new, f"files written outside the run's outputs: {new[:5]}"


# ---------------------------------------------------------------------------- the CLI
def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """``lapose ARGV`` in this process: (exit code, stdout, stderr); argparse's SystemExit is caught."""
    from pipeline.cli.main import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    return rc, out, err


def assert_clear_error(rc: int, err: str, *needles: str) -> None:
    """Exit 2, one ``... error: ...`` message that contains every needle, and no traceback."""
    assert "Traceback" not in err and "internal error" not in err, err
    assert rc == 2, f"exit {rc}, stderr: {err[-800:]}"
    assert "lapose: error:" in err or "lapose run: error:" in err or "error:" in err.splitlines()[-1], err
    for needle in needles:
        assert needle in err, f"{needle!r} not in: {err[-800:]}"
