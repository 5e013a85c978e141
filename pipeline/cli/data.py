"""``lapose data generate|sequence|prepare``: synthetic NOCS data with Blender, and label preparation.

Heavy imports (bpy, trimesh, the generator) happen inside the command functions.
"""
from __future__ import annotations

import argparse
import json
import os

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).


def parse_intrinsics(text: str):
    """--intrinsics → Intrinsics (:func:`lapose.formats.nocs_dataset.parse_intrinsics`; the error names the option)."""
    from lapose.formats import nocs_dataset

    try:
        return nocs_dataset.parse_intrinsics(text)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None  # "--intrinsics 'x': expected ..."


def _add_render_options(parser: argparse.ArgumentParser, default_quality: str) -> None:
    parser.add_argument("--intrinsics", default="real275",
                        help="real275 (default), camera25, 'fx,fy,cx,cy,width,height' or a camera.json")
    parser.add_argument("--quality", choices=("fast", "balanced", "high"), default=default_quality,
                        help=f"colour render preset (default {default_quality}): fast = 1 sample, 1 bounce, fast "
                             "denoiser; balanced = 2 samples, 3 bounces; high = 8 samples, 4 bounces (coord, mask, "
                             "depth and labels are exact in every preset)")
    parser.add_argument("--samples", type=int, default=None, help="Cycles samples per pixel (overrides --quality)")
    parser.add_argument("--no-denoise", action="store_true", help="turn OpenImageDenoise off")
    parser.add_argument("--denoiser-quality", choices=("HIGH", "BALANCED", "FAST"), default=None,
                        help="OpenImageDenoise quality (overrides --quality)")
    parser.add_argument("--appearance", choices=("plain", "varied"), default="plain",
                        help="look of the images (default plain: flat colours, procedural floors, clean image); "
                             "varied: printed/photo labels, metal, glossy ceramics, photo tables, HDRI lighting, "
                             "camera blur, noise, white balance and JPEG (docs/data_generator.md)")
    parser.add_argument("--png-compression", type=int, default=1, metavar="LEVEL",
                        help="PNG compression level 0-9 of the colour images (9: smallest, slowest); default 1")
    parser.add_argument("--workers", type=int, default=2, help="worker processes, each with its own Blender")
    parser.add_argument("--threads", type=int, default=0, help="Cycles threads per worker (0: cores / workers)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="generate synthetic NOCS data with Blender; prepare labels")
    sub = data.add_subparsers(dest="data_command", metavar="ACTION")

    gen = sub.add_parser("generate", help="render a NOCS-layout dataset (CAMERA25/REAL275 layout)")
    gen.add_argument("--out", required=True, help="dataset root (created; resumes when it holds this split)")
    gen.add_argument("--images", type=int, required=True, help="number of images of this split")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--split", choices=("train", "test"), default="train",
                     help="train and test draw from disjoint shape sets")
    gen.add_argument("--library-seed", type=int, default=0, metavar="S",
                     help="seed of the shape library (default 0, the bench data's); another seed draws a pool "
                          "of shapes that neither the train nor the test split of seed 0 holds, e.g. a "
                          "validation split for choosing checkpoints")
    gen.add_argument("--objects", default="1-5", help="objects per image, 'N' or 'MIN-MAX' (default 1-5)")
    gen.add_argument("--distractors", type=int, default=2, help="at most this many distractor objects")
    gen.add_argument("--categories", default=None, help="comma-separated subset of the six categories")
    gen.add_argument("--meshes", default=None, help="folder of user meshes: <folder>/<category>/*.obj|glb|ply")
    gen.add_argument("--mesh-materials", choices=("own", "random"), default="own",
                     help="user meshes: render their own materials/textures/colours where the file has them "
                          "(own, default) or drawn looks like the procedural shapes (random)")
    gen.add_argument("--backgrounds", default=None, help="folder of images used as table textures")
    gen.add_argument("--focal-jitter", type=float, default=0.0, metavar="J",
                     help="intrinsics variety: each image's focal length is --intrinsics' × a factor in "
                          "[1/(1+J), 1+J] (written to <prefix>_camera.json); default 0 = one K")
    gen.add_argument("--principal-jitter", type=float, default=0.0, metavar="P",
                     help="intrinsics variety: move each image's principal point by up to P × width/height")
    gen.add_argument("--limit", type=int, default=None, help="render at most this many new images, then stop")
    _add_render_options(gen, "fast")
    gen.set_defaults(func=run_generate)

    seq = sub.add_parser("sequence", help="render a static scene along a smooth camera path")
    seq.add_argument("--out", required=True, help="sequence folder (frames/, camera.json, poses, NOCS layout)")
    seq.add_argument("--frames", type=int, required=True)
    seq.add_argument("--seed", type=int, default=0)
    seq.add_argument("--path", choices=("orbit", "handheld"), default="handheld", help="camera path style")
    seq.add_argument("--objects", type=int, default=4, help="category objects in the scene")
    seq.add_argument("--sweep", type=float, default=70.0, help="azimuth swept by the camera, degrees")
    seq.add_argument("--categories", default=None,
                     help="comma-separated categories to draw from (default: all six; different ones first)")
    seq.add_argument("--split", choices=("train", "test"), default="test", help="shape pool to draw from")
    seq.add_argument("--pool-size", type=int, default=0, metavar="N",
                     help="shapes per category to draw from (default 0: the whole pool, 25 shapes); a small pool "
                          "makes the same objects recur across sequences, as a user's own objects do")
    seq.add_argument("--object-looks", choices=("scene", "object"), default="scene",
                     help="with --appearance varied: draw each object's look anew in every sequence (scene, the "
                          "default) or keep one look per object in every sequence (object), as a user's own objects "
                          "keep theirs; the table, light and camera effects of a seed are the same either way")
    seq.add_argument("--frame-format", choices=("png", "jpg"), default="png",
                     help="colour frames as lossless PNG (default) or JPEG (about a third of the size)")
    seq.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1..100 of --frame-format jpg")
    _add_render_options(seq, "balanced")
    seq.set_defaults(func=run_sequence)

    prep = sub.add_parser("prepare", help="build _label.pkl files from color/coord/depth/mask/meta (Umeyama)")
    prep.add_argument("--data", required=True, help="dataset root with <split>_list.txt files, or an image folder")
    prep.add_argument("--split", default=None, help="only this split's list file (default: every *_list.txt)")
    prep.add_argument("--overwrite", action="store_true", help="replace existing _label.pkl files")
    prep.add_argument("--intrinsics", default=None,
                      help="real275, camera25, 'fx,fy,cx,cy,width,height' or a camera.json (default: the "
                           "camera.json in or above --data)")
    prep.add_argument("--no-progress", action="store_true")
    prep.set_defaults(func=run_prepare)

    data.set_defaults(func=lambda args: data.print_help() or 2)


def _object_range(text: str) -> tuple[int, int]:
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
        else:
            lo = hi = int(text)
    except ValueError:
        raise ValueError(f"--objects {text!r}: expected N or MIN-MAX") from None
    return lo, hi


def _render_config(args):
    from pipeline.synth.render import render_preset

    if not 0 <= args.png_compression <= 9:
        raise ValueError(f"--png-compression must be 0..9, got {args.png_compression}")
    return render_preset(args.quality, samples=args.samples, denoise=not args.no_denoise,
                         denoiser_quality=args.denoiser_quality, color_png_level=args.png_compression,
                         data_png_level=max(3, args.png_compression))


def _list_images(folder: str | None) -> tuple[str, ...]:
    if not folder:
        return ()
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"--backgrounds folder {folder!r} does not exist")
    images = tuple(sorted(os.path.join(folder, f) for f in os.listdir(folder)
                          if f.lower().endswith((".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff"))))
    if not images:
        raise ValueError(f"--backgrounds folder {folder!r} holds no images")
    return images


def run_generate(args) -> int:
    from lapose.categories import CATEGORIES, category

    from pipeline.synth.generate import GenerateConfig, generate
    from pipeline.synth.scene import SceneConfig

    lo, hi = _object_range(args.objects)
    cats = tuple(category(c.strip()).name for c in args.categories.split(",")) if args.categories else CATEGORIES
    scene = SceneConfig(intrinsics=parse_intrinsics(args.intrinsics), categories=cats, min_objects=lo,
                        max_objects=hi, max_distractors=args.distractors, backgrounds=_list_images(args.backgrounds),
                        appearance=args.appearance, focal_jitter=args.focal_jitter,
                        principal_jitter=args.principal_jitter)
    config = GenerateConfig(out=args.out, images=args.images, seed=args.seed, split=args.split,
                            library_seed=args.library_seed, workers=args.workers,
                            threads_per_worker=args.threads, render=_render_config(args), scene=scene,
                            meshes=args.meshes, mesh_materials=args.mesh_materials == "own", limit=args.limit,
                            progress=not args.no_progress)
    manifest = generate(config)
    split = manifest["splits"][args.split]
    print(json.dumps({"out": args.out, "split": args.split, "images_completed": split["images_completed"],
                      "images_requested": split["images_requested"], "rendered_now": split["last_run"]["rendered"],
                      "seconds": split["last_run"]["seconds"]}))
    return 0


def run_sequence(args) -> int:
    from lapose.categories import CATEGORIES, category

    from pipeline.synth.scene import SceneConfig
    from pipeline.synth.sequence import SEQUENCE_VIEW, SequenceConfig, render_sequence

    cats = tuple(category(c.strip()).name for c in args.categories.split(",")) if args.categories else CATEGORIES
    scene = SceneConfig(intrinsics=parse_intrinsics(args.intrinsics), categories=cats, min_objects=args.objects,
                        max_objects=args.objects, max_distractors=0, appearance=args.appearance,
                        object_looks=args.object_looks, **SEQUENCE_VIEW)
    config = SequenceConfig(out=args.out, frames=args.frames, seed=args.seed, path=args.path, sweep_deg=args.sweep,
                            objects=args.objects, split=args.split, pool_size=args.pool_size, workers=args.workers,
                            threads_per_worker=args.threads, render=_render_config(args), scene=scene,
                            frame_format=args.frame_format, jpeg_quality=args.jpeg_quality,
                            progress=not args.no_progress)
    summary = render_sequence(config)
    print(json.dumps(summary))
    return 0


def run_prepare(args) -> int:
    from pipeline.synth.prepare import prepare_dataset

    intrinsics = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    summary = prepare_dataset(args.data, split=args.split, overwrite=args.overwrite, progress=not args.no_progress,
                              intrinsics=intrinsics)
    print(json.dumps(summary))
    return 0
