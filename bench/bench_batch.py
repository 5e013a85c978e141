"""``lapose batch`` throughput: N copies of the bundled sample through --engine local and --engine ray.

Each run is a fresh ``lapose batch`` process (so Python, torch and Ray start-up count, as a user
sees them), into a fresh output folder; the engines alternate round by round (the machine is
shared and noisy).  Printed per run: wall seconds, frames/s over the wall time, and for Ray the
``ray.init`` seconds and the time from dispatch to the first results (actors started, models
loaded).  Then Ray's bare start-up (``ray.init`` + ``ray.shutdown`` in a fresh process) and a
frames/s-vs-workers estimate from the measured per-frame worker and driver costs.

    .venv/bin/python bench/bench_batch.py          # 4 copies, 2 rounds: local 1 and 2 threads, ray 1 and 2 workers
    .venv/bin/python bench/bench_batch.py --copies 4 --rounds 2 --threads 2 --workers 2 --overlays
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "examples" / "sample_sequence"


def run_batch(out: Path, copies: int, engine: str, workers: int, overlays: bool) -> dict:
    """One ``lapose batch`` process; ``workers``: Ray workers, or the local engine's torch threads."""
    seqs = [f"s{k}={SAMPLE}" for k in range(1, copies + 1)]
    cmd = [sys.executable, "-m", "pipeline", "batch", *seqs, "--out", str(out), "--gt-masks", "--progress", "none",
           "--engine", engine, "--fuse", "off"]  # SfM/fusion (driver-side, per sequence) measured in bench_fusion
    cmd += ["--workers", str(workers)] if engine == "ray" else ["--threads", str(workers)]
    if not overlays:
        cmd.append("--no-overlays")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-3000:]}")
    record = json.loads((out / "batch.json").read_text())
    frames = sum(s["done"] for s in record["sequences"].values())
    stages = [json.loads((out / name / "summary.json").read_text())["stage_seconds"] for name in record["sequences"]]
    worker_s = sum(st.get(k, 0.0) for st in stages for k in ("decode", "detect", "pose"))
    driver_s = sum(st.get(k, 0.0) for st in stages for k in ("write", "export", "overlay"))
    return {"engine": engine, "workers": workers, "wall": wall, "frames": frames,
            "fps": frames / wall, "ray_init": record.get("ray_init_seconds"),
            "first_result": record.get("first_result_seconds"), "worker_s_per_frame": worker_s / frames,
            "driver_s_per_frame": driver_s / frames}


def wait_for_ray_workers_to_exit(timeout: float = 120.0) -> None:
    """Ray's worker processes outlive the driver by some seconds (orphans, parent pid 1); the next run
    must not share the CPUs with them.  Other Ray jobs' workers (with a live raylet) are ignored."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        busy = False
        for pid in (p for p in os.listdir("/proc") if p.isdigit()):
            try:
                orphan = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1] == "1"
                busy |= orphan and b"FramePoser" in Path(f"/proc/{pid}/cmdline").read_bytes()
            except (OSError, IndexError):
                pass
        if not busy:
            return
        time.sleep(1.0)


def ray_startup_seconds() -> float:
    code = ("import time; t=time.perf_counter(); import ray; ray.init(num_cpus=2, include_dashboard=False, "
            "configure_logging=False); ray.shutdown(); print(time.perf_counter()-t)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--copies", type=int, default=4, help="copies of the bundled sample (24 frames each)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="Ray worker counts to measure")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads of the local engine")
    ap.add_argument("--overlays", action="store_true", help="also draw overlays and the video (driver work)")
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs; {args.copies} x {SAMPLE.name} (GT masks, shipped model), "
          f"overlays {'on' if args.overlays else 'off'}; local: torch threads {args.threads}, ray: 1 thread per worker")
    configs = [("local", t) for t in args.threads] + [("ray", w) for w in args.workers]
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        for r in range(args.rounds):
            for engine, workers in configs:
                out = Path(tmp) / f"{engine}{workers}-{r}"
                res = run_batch(out, args.copies, engine, workers, args.overlays)
                wait_for_ray_workers_to_exit()
                res["round"] = r + 1
                results.append(res)
                shutil.rmtree(out)
                extra = "" if engine == "local" else \
                    f"  ray.init {res['ray_init']:.1f} s, first results after {res['first_result']:.1f} s"
                what = f"workers {workers}" if engine == "ray" else f"threads {workers}"
                print(f"round {r + 1} {engine:5s} {what}: {res['wall']:6.1f} s wall, "
                      f"{res['frames']} frames, {res['fps']:.2f} frames/s{extra}", flush=True)
    print("\nmedian over rounds:")
    for engine, workers in configs:
        rows = sorted((r for r in results if r["engine"] == engine and r["workers"] == workers), key=lambda r: r["fps"])
        mid = rows[len(rows) // 2]
        what = f"workers {workers}" if engine == "ray" else f"threads {workers}"
        print(f"  {engine:5s} {what}: {mid['fps']:.2f} frames/s ({mid['wall']:.1f} s), "
              f"worker cost {mid['worker_s_per_frame']:.3f} s/frame, driver cost {mid['driver_s_per_frame']:.3f} s/frame")
    startup = sorted(ray_startup_seconds() for _ in range(2))
    print(f"\nRay bare start-up (import + init + shutdown, fresh process): {startup[0]:.1f} / {startup[1]:.1f} s")
    ray_rows = [r for r in results if r["engine"] == "ray"]
    if ray_rows:
        w = min(r["worker_s_per_frame"] for r in ray_rows)
        d = min(r["driver_s_per_frame"] for r in ray_rows)
        print(f"scaling estimate (one worker = one core, {w:.3f} s/frame inference; driver {d:.3f} s/frame "
              f"post-processing, one process): frames/s = min(N / {w:.3f}, 1 / {d:.3f})")
        for n in (1, 2, 4, 8, 16, 32, 64):
            print(f"  {n:3d} workers: {min(n / w, 1 / d if d > 0 else float('inf')):7.1f} frames/s")


if __name__ == "__main__":
    main()
