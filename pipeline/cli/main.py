"""Entry point of the ``lapose`` console command."""
from __future__ import annotations

import argparse
import errno
import importlib
import sys
import traceback

from lapose import __version__
from lapose.errors import UserError

#: Sub-command modules, in the order they appear in ``lapose --help``.
COMMAND_MODULES: tuple[str, ...] = (
    "pipeline.cli.info",
    "pipeline.cli.data",
    "pipeline.cli.addon",
    "pipeline.cli.run",
    "pipeline.cli.export",
    "pipeline.cli.batch",
    "pipeline.cli.metrics",
    "pipeline.cli.train",
    "pipeline.cli.eval",
    "pipeline.cli.bench",
)


#: A user-facing error: printed as ``lapose: error: <message>`` with exit code 2 (the library's own
#: :class:`lapose.errors.UserError`, under the name the commands use).
CommandError = UserError


#: Exit codes: 2 for every failure the user can cause (bad input, missing file, full disk),
#: 70 (EX_SOFTWARE) for a bug, 130 for Ctrl-C.
EXIT_USER_ERROR = 2
EXIT_BUG = 70
EXIT_INTERRUPTED = 130

BUG_REPORT_LINE = ("lapose: internal error: this is a bug in lapose {version}, not a problem with your input; "
                   "please report it on the LaPose Studio issue tracker with the command line and the "
                   "traceback above")


def user_error_message(exc: BaseException) -> str:
    """The text after ``lapose: error:`` for an exception the user caused.

    ``OSError`` (missing file, permission, full disk, a file where a folder is needed) is
    rephrased as "<reason>: <path>" instead of Python's ``[Errno 28] ...`` form.
    """
    if isinstance(exc, OSError) and exc.strerror:  # errno form; lapose's own OSErrors carry a message
        where = " -> ".join(str(p) for p in (exc.filename, exc.filename2) if p is not None)
        hint = {errno.ENOSPC: " (the disk is full: free space, then finish the run with --resume)",
                errno.EDQUOT: " (disk quota exceeded: free space, then finish the run with --resume)",
                errno.ENOTDIR: " (a path component is a file, not a folder)",
                errno.EROFS: " (read-only file system)"}.get(exc.errno, "")
        return f"{exc.strerror.lower()}: {where}{hint}" if where else f"{exc.strerror.lower()}{hint}"
    return str(exc)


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
    except (CommandError, ValueError, OSError) as exc:  # every failure the user can cause
        print(f"lapose: error: {user_error_message(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("lapose: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:  # noqa: BLE001 - anything else is a bug: show where, and say so
        traceback.print_exc()
        print(BUG_REPORT_LINE.format(version=__version__), file=sys.stderr)
        return EXIT_BUG
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
