"""Peak memory of ``lapose run`` on one large frame (issue #13: a 12-megapixel frame must stay <= 3 GB).

    .venv/bin/python bench/bench_memory.py [--megapixels 12 48] [--threads 1]

For each size it writes one frame (the bundled sample's first frame, upscaled to 4:3 at that
many megapixels, JPEG) into a temp folder and runs ``python -m pipeline run FRAME_DIR --out TMP
--fov 60 --no-video --progress none`` in a child process with the bundled detector and pose
model, then prints the child's peak resident set size from ``resource.getrusage(RUSAGE_CHILDREN)``
(Linux: ``ru_maxrss`` in KiB; one child per size, so each figure is that run's own peak) and
its wall time.  The same figure can be had with ``/usr/bin/time -v`` ("Maximum resident set
size").  Everything is written to temp folders that are deleted afterwards.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE_FRAME = REPO / "examples" / "sample_sequence" / "frames" / "000000.jpg"
TARGET_GB = 3.0


def make_frame(folder: Path, megapixels: float) -> tuple[int, int]:
    """Write ``folder/000000.jpg``: the sample frame upscaled to 4:3 at ``megapixels``; returns (w, h)."""
    import cv2

    height = int(round((megapixels * 1e6 * 3 / 4) ** 0.5))
    width = int(round(height * 4 / 3))
    image = cv2.resize(cv2.imread(str(SAMPLE_FRAME)), (width, height), interpolation=cv2.INTER_CUBIC)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "000000.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return width, height


def measure(megapixels: float, threads: int) -> tuple[tuple[int, int], float, float, int]:
    """((w, h), peak RSS GB, seconds, exit code) of one ``lapose run`` child on one frame."""
    with tempfile.TemporaryDirectory(prefix="lapose-bench-mem-") as tmp:
        size = make_frame(Path(tmp) / "frames", megapixels)
        cmd = [sys.executable, "-m", "pipeline", "run", str(Path(tmp) / "frames"), "--out", str(Path(tmp) / "out"),
               "--fov", "60", "--no-video", "--progress", "none", "--threads", str(threads)]
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        seconds = time.perf_counter() - t0
        peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
        # ru_maxrss of RUSAGE_CHILDREN is the largest child so far, hence the sizes in increasing order.
        return size, peak_kib / 1024 ** 2, seconds, proc.returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--megapixels", type=float, nargs="+", default=[12.0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    print(f"lapose run, one frame, bundled detector + pose model, --fov 60 --no-video, {args.threads} thread(s)")
    worst = 0
    for mp in sorted(args.megapixels):
        (w, h), peak_gb, seconds, rc = measure(mp, args.threads)
        verdict = "" if mp != 12.0 else (f"  (target <= {TARGET_GB:.0f} GB: "
                                          f"{'met' if peak_gb <= TARGET_GB else 'NOT met'})")
        print(f"  {w}x{h} ({w * h / 1e6:.1f} MP): peak RSS {peak_gb:.2f} GB, {seconds:.1f} s, exit {rc}{verdict}")
        worst = max(worst, rc)
    return worst


if __name__ == "__main__":
    sys.exit(main())
