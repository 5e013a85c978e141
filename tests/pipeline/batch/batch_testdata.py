"""Test data for the ``lapose batch`` tests (no fixtures here)."""
from __future__ import annotations

import shutil
from pathlib import Path

SAMPLE = Path(__file__).resolve().parents[3] / "examples" / "sample_sequence"


def cut_sequence(dst: Path, frames: range) -> Path:
    """A NOCS-layout sequence (frames/, nocs/ with GT masks, camera.json) of some sample frames."""
    (dst / "frames").mkdir(parents=True)
    (dst / "nocs").mkdir()
    shutil.copy(SAMPLE / "camera.json", dst)
    for i in frames:
        shutil.copy(SAMPLE / "frames" / f"{i:06d}.jpg", dst / "frames")
        for suffix in ("mask.png", "meta.txt", "label.pkl"):
            shutil.copy(SAMPLE / "nocs" / f"{i:06d}_{suffix}", dst / "nocs")
    return dst
