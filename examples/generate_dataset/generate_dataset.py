"""Render a tiny synthetic NOCS dataset and a short camera-path sequence with Blender via ``pipeline.api``.

Usage (from the repository root):
    .venv/bin/python examples/generate_dataset/generate_dataset.py [--out out/examples/generate_dataset]
"""
import argparse
import time
from pathlib import Path

from pipeline import api


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/examples/generate_dataset")
    parser.add_argument("--images", type=int, default=4)
    parser.add_argument("--frames", type=int, default=3)
    args = parser.parse_args()
    out = Path(args.out)

    start = time.perf_counter()
    # Single images, CAMERA25/REAL275 layout: train/<prefix>_{color,coord,depth,mask}.png, _meta.txt, _label.pkl.
    manifest = api.generate_dataset(out / "dataset", images=args.images, seed=0, split="train",
                                    objects=(1, 3), progress=False)
    split = manifest["splits"]["train"]
    print(f"dataset: {split['images_completed']}/{split['images_requested']} train images in {out / 'dataset'} "
          f"({time.perf_counter() - start:.1f} s)")

    start = time.perf_counter()
    # A static scene along a hand-held camera path: frames/, NOCS layout, camera.json, poses_gt.jsonl.
    api.render_sequence(out / "sequence", frames=args.frames, seed=3, objects=3, quality="fast", progress=False)
    frames = api.read_poses(out / "sequence" / "poses_gt.jsonl")
    K = api.read_camera(out / "sequence").K
    print(f"sequence: {len(frames)} frames, {len(frames[0].instances)} objects, fx = {K[0][0]:.1f} px "
          f"({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
