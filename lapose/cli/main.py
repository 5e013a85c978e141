"""Entry point of the ``lapose`` console command."""
from __future__ import annotations

import argparse
import importlib
import sys

from lapose import __version__

#: Sub-command modules, in the order they appear in ``lapose --help``.
COMMAND_MODULES: tuple[str, ...] = (
    "lapose.cli.info",
    "lapose.cli.data",
    "lapose.cli.addon",
    "lapose.cli.run",
    "lapose.cli.export",
    "lapose.cli.batch",
    "lapose.cli.metrics",
    "lapose.cli.train",
    "lapose.cli.eval",
    "lapose.cli.bench",
)


class CommandError(Exception):
    """A user-facing error: printed as ``lapose: error: <message>`` with exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lapose",
        description="LaPose Studio: RGB-only 9DoF object pose estimation for video and Blender.")
    parser.add_argument("--version", action="version", version=f"lapose {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except (CommandError, ValueError, FileNotFoundError, FileExistsError, PermissionError) as exc:
        print(f"lapose: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lapose: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
