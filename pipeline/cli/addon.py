"""``lapose addon build`` and ``lapose addon scene``: the command line of :mod:`pipeline.extension`."""
from __future__ import annotations

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).


def _cmd_scene(args) -> int:
    from pipeline.extension import write_preview_scene

    result = write_preview_scene(args.poses, args.blend, args.proxy, args.preview, args.video, args.samples)
    print(f"scene: {result['blend']} ({result['frames']} frames, {result['tracks']} tracks)")
    for key in ("preview", "video"):
        if key in result:
            print(f"{key}: {len(result[key])} file(s), first {result[key][0]}")
    return 0


def _cmd_build(args) -> int:
    from pipeline.extension import build_extension

    result = build_extension(args.out, validate=not args.no_validate)
    print(f"staging: {result.staging}")
    print(f"proxy meshes: {result.proxy_meshes}")
    print(f"extension: {result.zip_path}{'' if args.no_validate else ' (validated)'}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("addon", help="Blender extension tools",
                                   description="Build the LaPose Studio Blender extension.")
    sub = parser.add_subparsers(dest="addon_command", metavar="ACTION")
    build = sub.add_parser("build", help="build the installable extension zip with Blender's extension tool")
    build.add_argument("--out", required=True, help="output folder (gets lapose_studio/ and the .zip)")
    build.add_argument("--no-validate", action="store_true", help="skip `extension validate` of the zip")
    build.set_defaults(func=_cmd_build)
    scene = sub.add_parser("scene", help="save the AR-preview .blend of a poses.jsonl (headless), optionally render it")
    scene.add_argument("poses", help="poses.jsonl written by `lapose run` (or exported by the add-on)")
    scene.add_argument("--blend", required=True, help="output .blend file")
    scene.add_argument("--proxy", choices=("BOX", "MESH"), default="BOX", help="proxy shape (default: BOX)")
    scene.add_argument("--preview", help="also render the AR preview as PNGs into this folder")
    scene.add_argument("--video", help="also render the AR preview as an MP4 to this file")
    scene.add_argument("--samples", type=int, default=16, help="Cycles samples of the preview (default 16)")
    scene.set_defaults(func=_cmd_scene)
