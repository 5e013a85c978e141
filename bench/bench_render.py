"""Benchmark of the synthetic data generator (`lapose data generate`), CPU only.

Throughput: renders ``--images`` images at 640×480 (REAL275 intrinsics) into a fresh folder with
the shipped defaults (colour: Cycles ``--samples`` spp + OpenImageDenoise; data: NOCS coord,
mask, depth, meta, label) and reports

* ``wall_img_per_s``: images / wall time of the whole command (worker start-up included);
* ``steady_img_per_s``: images finished after the first one, per second between the first
  and the last finish (what a long run converges to);
* the median per-image stage times from the completion record;
* ``worker_cpu_s_per_image``: CPU seconds (user + system) of the worker processes per image,
  and ``img_per_s_if_2_free_cores`` = 2 / that: the rate two cores would give if nothing else
  ran (start-up included; an estimate when the machine is shared, not a measurement).

It also writes a 4×4 contact sheet of the colour images.  ``--quality`` adds a small
speed/quality table: the same scenes rendered in this process with several sample counts,
PSNR against a high-sample reference (``--reference-samples``, denoised).

    .venv/bin/python bench/bench_render.py --images 32 --workers 2 --quality-preset balanced
    .venv/bin/python bench/bench_render.py --images 16 --quality-preset fast --quality
    .venv/bin/python bench/bench_render.py --images 48 --workers 2 --quality-preset fast --pin both

``--appearance both`` compares the ``plain`` and ``varied`` looks (same seeds, so the same scenes)
side by side, interleaved in ``--rounds`` rounds (plain, varied, plain, varied, ...: each round
extends both datasets by ``--images / --rounds`` images), and writes a plain-vs-varied contact
sheet (rows alternate: plain, varied, of the same images):

    .venv/bin/python bench/bench_render.py --images 16 --workers 2 --quality-preset fast --appearance both

The machine load (1-minute load average) before and after is printed: on a shared machine
the figures are lower bounds.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lapose.formats import nocs_dataset as nd  # noqa: E402
from pipeline.synth.generate import GenerateConfig, generate, image_prefix, image_rng, read_records  # noqa: E402
from pipeline.synth.render import render_preset  # noqa: E402
from pipeline.synth.scene import SceneConfig  # noqa: E402


def contact_sheet(paths: list[str], out_path: str, columns: int = 4, tile=(320, 240), rows: int = 4) -> None:
    import cv2

    tiles = []
    for path in paths[: columns * rows]:
        image = cv2.imread(path)
        tiles.append(cv2.resize(image, tile, interpolation=cv2.INTER_AREA))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    cv2.imwrite(out_path, np.concatenate(rows, axis=0))


def throughput(args, pin: bool = True) -> dict:
    out = os.path.join(args.out, "dataset")
    if os.path.exists(out):
        shutil.rmtree(out)
    render = render_preset(args.quality_preset, samples=args.samples, denoise=not args.no_denoise,
                           denoiser_quality=args.denoiser_quality)
    config = GenerateConfig(out=out, images=args.images, seed=args.seed, workers=args.workers,
                            threads_per_worker=args.threads, render=render,
                            scene=SceneConfig(appearance=args.appearance), progress=True, pin_workers=pin)
    load_before = os.getloadavg()[0]
    usage_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    generate(config)
    wall = time.perf_counter() - start
    usage_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    load_after = os.getloadavg()[0]
    # CPU seconds of the (joined) worker processes: a load-independent cost per image.
    cpu_seconds = (usage_after.ru_utime + usage_after.ru_stime) - (usage_before.ru_utime + usage_before.ru_stime)
    records = read_records(out, "train")
    finished = sorted(r["finished_at"] for r in records.values())
    steady = (len(finished) - 1) / (finished[-1] - finished[0]) if len(finished) > 1 else float("nan")
    stages = {key: statistics.median(r["seconds"][key] for r in records.values())
              for key in next(iter(records.values()))["seconds"]}
    sheet = os.path.join(args.out, "contact_sheet.png")
    contact_sheet([nd.image_files(os.path.join(out, image_prefix("train", i)))["color"]
                   for i in range(min(16, args.images))], sheet)
    return {"images": args.images, "workers": args.workers, "threads_per_worker": args.threads or
            max(1, (os.cpu_count() or 1) // args.workers), "pinned_workers": pin, "preset": args.quality_preset,
            "render": {k: v for k, v in dataclasses.asdict(render).items() if k != "threads"}, "wall_s": round(wall, 2),
            "wall_img_per_s": round(args.images / wall, 3), "steady_img_per_s": round(steady, 3),
            "median_stage_s": {k: round(v, 3) for k, v in stages.items()}, "cpu_count": os.cpu_count(),
            "worker_cpu_s_per_image": round(cpu_seconds / args.images, 3),
            "img_per_s_if_2_free_cores": round(2.0 * args.images / cpu_seconds, 3),
            "loadavg_1min_before": load_before, "loadavg_1min_after": load_after, "contact_sheet": sheet}


def appearance_comparison(args) -> dict:
    """Interleaved plain/varied runs on the same seeds; per-look rates, stage medians and CPU per image."""
    render = render_preset(args.quality_preset, samples=args.samples, denoise=not args.no_denoise,
                           denoiser_quality=args.denoiser_quality)
    looks = ("plain", "varied")
    outs = {look: os.path.join(args.out, f"dataset_{look}") for look in looks}
    totals = {look: {"wall": 0.0, "cpu": 0.0} for look in looks}
    for out in outs.values():
        if os.path.exists(out):
            shutil.rmtree(out)
    load_before = os.getloadavg()[0]
    per_round = max(1, args.images // args.rounds)
    for round_index in range(args.rounds):
        images = args.images if round_index == args.rounds - 1 else per_round * (round_index + 1)
        for look in looks:
            config = GenerateConfig(out=outs[look], images=images, seed=args.seed, workers=args.workers,
                                    threads_per_worker=args.threads, render=render,
                                    scene=SceneConfig(appearance=look), progress=False)
            usage = resource.getrusage(resource.RUSAGE_CHILDREN)
            start = time.perf_counter()
            generate(config)
            totals[look]["wall"] += time.perf_counter() - start
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            totals[look]["cpu"] += (after.ru_utime + after.ru_stime) - (usage.ru_utime + usage.ru_stime)
    result = {"images_per_look": args.images, "rounds": args.rounds, "workers": args.workers,
              "preset": args.quality_preset, "loadavg_1min_before": load_before}
    for look in looks:
        records = read_records(outs[look], "train")
        stages = {key: statistics.median(r["seconds"][key] for r in records.values())
                  for key in next(iter(records.values()))["seconds"]}
        result[look] = {"wall_s": round(totals[look]["wall"], 2),
                        "wall_img_per_s": round(args.images / totals[look]["wall"], 3),
                        "worker_cpu_s_per_image": round(totals[look]["cpu"] / args.images, 3),
                        "median_stage_s": {k: round(v, 3) for k, v in stages.items()}}
    result["varied_over_plain"] = {
        "wall_img_per_s": round(result["varied"]["wall_img_per_s"] / result["plain"]["wall_img_per_s"], 3),
        "worker_cpu_s_per_image": round(result["varied"]["worker_cpu_s_per_image"]
                                        / result["plain"]["worker_cpu_s_per_image"], 3)}
    result["loadavg_1min_after"] = os.getloadavg()[0]
    paths = []
    for start in range(0, min(args.images, 8), 4):
        for look in looks:
            paths += [nd.image_files(os.path.join(outs[look], image_prefix("train", i)))["color"]
                      for i in range(start, min(start + 4, args.images))]
    sheet = os.path.join(args.out, "contact_sheet_plain_vs_varied.png")
    contact_sheet(paths, sheet, rows=len(paths) // 4)
    result["contact_sheet"] = sheet
    return result


def quality(args) -> list[dict]:
    """PSNR of cheap settings against a high-sample reference on the same scenes (this process)."""
    from pipeline.synth.generate import ShapeLibrary
    from pipeline.synth.render import Renderer
    from pipeline.synth.scene import sample_scene

    import cv2

    settings = {"fast": render_preset("fast"), "balanced": render_preset("balanced"), "high": render_preset("high"),
                "2spp_raw": render_preset("balanced", denoise=False), "16spp_raw": render_preset("high", samples=16,
                                                                                              denoise=False)}
    staging = os.path.join(args.out, "quality")
    os.makedirs(staging, exist_ok=True)
    library = ShapeLibrary("train", 200)
    rows = {name: {"psnr": [], "seconds": [], "cpu": []} for name in settings}
    for scene_index in range(args.quality_scenes):
        spec = sample_scene(image_rng(args.seed + 1000, "train", scene_index), SceneConfig(), library)
        ref_renderer = Renderer(render_preset("high", samples=args.reference_samples, max_bounces=4, threads=0),
                                staging)
        ref_renderer.build(spec)
        ref_path = os.path.join(staging, f"ref_{scene_index}.png")
        ref_renderer.render_rgb(ref_path)
        reference = cv2.imread(ref_path).astype(np.float64)
        for name, render in settings.items():
            renderer = Renderer(dataclasses.replace(render, threads=0), staging)
            renderer.build(spec)
            path = os.path.join(staging, f"{name}_{scene_index}.png")
            cpu = time.process_time()
            seconds = renderer.render_rgb(path)
            rows[name]["cpu"].append(time.process_time() - cpu)
            mse = np.mean((cv2.imread(path).astype(np.float64) - reference) ** 2)
            rows[name]["psnr"].append(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))
            rows[name]["seconds"].append(seconds)
    return [{"setting": name, "render": {k: getattr(settings[name], k) for k in ("samples", "denoise",
                                                                              "denoiser_quality", "max_bounces")},
             "psnr_db_mean": round(float(np.mean(v["psnr"])), 2),
             "rgb_cpu_s_median": round(float(np.median(v["cpu"])), 3),
             "rgb_wall_s_median": round(float(np.median(v["seconds"])), 3)} for name, v in rows.items()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=0, help="Cycles threads per worker (0: cores / workers)")
    parser.add_argument("--quality-preset", default="balanced", choices=("fast", "balanced", "high"))
    parser.add_argument("--pin", default="on", choices=("on", "off", "both"),
                        help="pin worker processes to their own cores (the generator's default), not, or "
                             "measure both side by side")
    parser.add_argument("--samples", type=int, default=None, help="overrides the preset")
    parser.add_argument("--no-denoise", action="store_true")
    parser.add_argument("--denoiser-quality", default=None, choices=("HIGH", "BALANCED", "FAST"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="out/bench_render")
    parser.add_argument("--appearance", default="plain", choices=("plain", "varied", "both"),
                        help="look of the images; both = plain vs varied side by side, interleaved")
    parser.add_argument("--rounds", type=int, default=2, help="interleaving rounds of --appearance both")
    parser.add_argument("--quality", action="store_true", help="also measure PSNR against a reference render")
    parser.add_argument("--quality-scenes", type=int, default=3)
    parser.add_argument("--reference-samples", type=int, default=64)
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.appearance == "both":
        result = {"appearance": appearance_comparison(args)}
    elif args.pin == "both":  # side by side in one run: unpinned first, then pinned
        unpinned, pinned = throughput(args, pin=False), throughput(args, pin=True)
        result = {"throughput": pinned, "throughput_unpinned": unpinned,
                  "pinned_over_unpinned": {k: round(pinned[k] / unpinned[k], 3)
                                           for k in ("wall_img_per_s", "steady_img_per_s")}}
    else:
        result = {"throughput": throughput(args, pin=args.pin == "on")}
    if args.quality:
        result["quality"] = quality(args)
    print(json.dumps(result, indent=2))
    with open(os.path.join(args.out, "bench_render.json"), "w", encoding="utf-8") as handle:
        json.dump(result, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
