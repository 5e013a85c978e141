"""``lapose export``: poses.jsonl / world.json → USDZ (iOS Quick Look) or GLB (Android Scene Viewer, ``<model-viewer>``).

The Blender add-on builds the scene (``blender_io.import_poses``, the same as File > Import) and
ships it with Blender's own USD / glTF exporters (``addon/ar_export.py``); this command only runs
that headless (:func:`pipeline.extension.export_for_ar`).  See docs/ar_viewers.md.
"""
from __future__ import annotations

import argparse

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).


#: The formats of :data:`pipeline.extension.FORMAT_SUFFIXES`, spelt out so that the parser needs no
#: pipeline import (tests/pipeline/test_extension.py checks they agree).
AR_FORMATS = ("usdz", "glb")


def _cmd_export(args: argparse.Namespace) -> int:
    from pipeline.extension import export_for_ar

    path = export_for_ar(args.poses, args.out, args.format, args.proxy, args.overwrite)
    print(f"lapose export: wrote {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export", help="export poses for AR viewers as USDZ (iOS Quick Look) or GLB (Android, web)",
        description="The camera (exact intrinsics) and one proxy per tracked object (metric size, animated per "
                    "frame), in metres and y-up, written by Blender's own USD / glTF exporters.")
    p.add_argument("poses", metavar="POSES_OR_WORLD",
                   help="poses.jsonl written by `lapose run` (or by the add-on's export); with its world.json "
                        "beside it (sequence fusion), or given instead, the fused scene is exported")
    p.add_argument("--format", choices=AR_FORMATS, help="usdz or glb (default: from --out's suffix)")
    p.add_argument("--out", required=True, help="output file (.usdz or .glb); its folder must exist")
    p.add_argument("--proxy", choices=("BOX", "MESH"), default="BOX",
                   help="proxy shape: a box of the object's size, or the category mesh stretched to it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_cmd_export)
