"""``lapose export``: poses.jsonl / world.json → USDZ (iOS Quick Look) or GLB (Android Scene Viewer, ``<model-viewer>``).

The Blender add-on builds the scene (``blender_io.import_poses``, the same as File > Import) and
ships it with Blender's own USD / glTF exporters (``addon/ar_export.py``); this command only runs
that headless through :func:`pipeline.cli.addon.addon_session`.  See docs/ar_viewers.md.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from lapose.formats.poses import read_poses
from pipeline.cli.addon import addon_session
from pipeline.cli.main import CommandError

FORMAT_SUFFIXES = {"usdz": ".usdz", "glb": ".glb"}


def resolve_format(out: str, fmt: str | None) -> str:
    """The format asked for (or implied by the suffix of ``out``); CommandError when they disagree."""
    suffix = Path(out).suffix.lower()
    implied = next((f for f, s in FORMAT_SUFFIXES.items() if s == suffix), None)
    if fmt is None:
        if implied is None:
            raise CommandError(f"--out {out!r}: give --format usdz|glb or an output ending in .usdz or .glb")
        return implied
    if implied != fmt:
        raise CommandError(f"--out {out!r} does not end in {FORMAT_SUFFIXES[fmt]} (the suffix of --format {fmt})")
    return fmt


def poses_for(path: str) -> str:
    """The poses file of ``lapose export``'s input: a poses file itself, or the one a world.json belongs
    to (``world.json`` ↔ ``poses.jsonl``, ``NAME.world.json`` ↔ ``NAME.jsonl``, as the add-on pairs them)."""
    p = Path(path)
    if p.name == "world.json":
        return str(p.with_name("poses.jsonl"))
    if p.name.endswith(".world.json"):
        return str(p.with_name(p.name[: -len(".world.json")] + ".jsonl"))
    return path


def check_poses(path: str) -> int:
    """Validate the poses file before Blender starts; returns its number of object instances."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"poses file not found: {path}")
    frames = read_poses(path)  # PoseFormatError (a ValueError) names the line and the field, e.g. a missing K
    if not frames:
        raise CommandError(f"{path} holds no frames: nothing to export")
    n = sum(len(f.instances) for f in frames)
    if n == 0:
        raise CommandError(f"{path} holds {len(frames)} frame(s) but no objects: nothing to place in an AR viewer")
    return n


def export_for_ar(poses: str | os.PathLike, out: str | os.PathLike, fmt: str | None = None, proxy: str = "BOX",
                  overwrite: bool = False) -> Path:
    """Export ``poses`` (a poses.jsonl, or a world.json) to ``out`` as USDZ or GLB headless; returns
    the written path.  With a world.json (beside the poses file, or given) the add-on's importer builds
    the fused scene: the camera animated along the solved path, one static proxy per fused object.

    ``fmt`` None: from the suffix of ``out``.  ``proxy``: BOX | MESH (category mesh).  The output
    folder must exist; an existing file is replaced only with ``overwrite``.
    """
    given, out = os.fspath(poses), os.fspath(out)
    fmt = resolve_format(out, fmt)
    poses = poses_for(given)
    if poses != given:
        if not os.path.isfile(given):
            raise FileNotFoundError(f"world file not found: {given}")
        if not os.path.isfile(poses):
            raise CommandError(f"{given} belongs to the poses file {poses}, which does not exist "
                               f"(world.json pairs with poses.jsonl, NAME.world.json with NAME.jsonl)")
    check_poses(poses)
    folder = Path(out).resolve().parent
    if not folder.is_dir():
        raise CommandError(f"the folder of --out {out!r} ({folder}) does not exist; create it first")
    if Path(out).exists() and not overwrite:
        raise CommandError(f"{out} already exists; pass --overwrite to replace it")
    try:
        import bpy  # noqa: F401 - probe only
    except ImportError as exc:
        raise CommandError("`lapose export` needs the bpy module (pip install -c constraints.txt bpy)") from exc

    with addon_session() as ext:
        import bpy  # noqa: PLC0415

        ext.blender_io.import_poses(bpy.context.scene, str(Path(poses).resolve()), proxy, with_footage=False)
        return ext.ar_export.export_ar(bpy.context.scene, str(Path(out).resolve()), fmt, overwrite)


def _cmd_export(args: argparse.Namespace) -> int:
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
    p.add_argument("--format", choices=tuple(FORMAT_SUFFIXES), help="usdz or glb (default: from --out's suffix)")
    p.add_argument("--out", required=True, help="output file (.usdz or .glb); its folder must exist")
    p.add_argument("--proxy", choices=("BOX", "MESH"), default="BOX",
                   help="proxy shape: a box of the object's size, or the category mesh stretched to it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_cmd_export)
