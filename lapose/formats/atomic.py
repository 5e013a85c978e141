"""Atomic file writes, the one implementation every writer in the project uses.

A file is written to a temporary sibling, flushed and fsynced, then moved over the target
with ``os.replace``: a reader, or a process killed mid-write, sees either the old file or the
complete new one, never a truncated one.  Standard library only (the Blender add-on vendors
this module).
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable


def default_file_mode() -> int:
    """Permission bits a plain ``open()`` would give a new file under the current umask.

    (``mkstemp`` creates 0600 files; outputs should get the usual permissions.)
    """
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(binary_file)`` on a temporary sibling of ``path``, then move it into place.

    Parent folders are created.  On any error the temporary file is removed and ``path`` is
    left as it was.  Returns ``Path(path)``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, default_file_mode())
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda handle: handle.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, data: Any, *, indent: int | None = 2,
                      sort_keys: bool = False, allow_nan: bool = True) -> Path:
    """Write ``data`` as JSON (with a trailing newline) atomically."""
    text = json.dumps(data, indent=indent, sort_keys=sort_keys, allow_nan=allow_nan) + "\n"
    return atomic_write_text(path, text)


def check_output_folder(folder: str | os.PathLike, option: str = "--out") -> Path:
    """Check, without creating anything, that ``folder`` is or can become a writable folder.

    Raises ``NotADirectoryError`` when ``folder`` or one of its parents is a file and
    ``PermissionError`` when the nearest existing folder is not writable, naming ``option``,
    so a command fails before it does any work rather than when it first writes.
    """
    folder = Path(folder)
    for parent in [folder, *folder.parents]:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise NotADirectoryError(f"{option} {folder}: {parent} is a file, not a folder; "
                                         f"choose another output folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise PermissionError(f"{option} {folder}: folder {parent} is not writable")
            break
    return folder
