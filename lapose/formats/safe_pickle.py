"""Reading pickles the user passes without running code: the one restricted unpickler of the project.

NOCS-family files (``_label.pkl``, ``results_*.pkl``, ``mug_meta.pkl``, ``obj_models/*.pkl``)
are pickles of plain containers and numpy arrays.  :func:`load_pickle` builds exactly those
(dicts, lists, tuples, strings, numbers, numpy arrays, dtypes and scalars, and a few harmless
builtins) and refuses any other global, so a crafted file cannot call ``os.system`` or
import anything.  Python-2 pickles (the official NOCS files, ``cPickle``) are read with
``encoding="latin1"``.  Standard library and numpy only (the Blender add-on vendors this module).
"""
from __future__ import annotations

import io
import os
import pickle
from typing import Any

import numpy

# (module, name) pairs the restricted unpickler may resolve: numpy arrays, dtypes and scalars
# (numpy 1.x and 2.x module names, protocols 2-5) and a few harmless builtins.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset({
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"), ("collections", "OrderedDict"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "slice"),
    ("builtins", "bytearray"),
})


#: numpy array subclasses that older writers pickled (the generator's model points were trimesh
#: ``TrackedArray``s): read back as plain ``numpy.ndarray`` without importing their module.
NDARRAY_ALIASES: frozenset[tuple[str, str]] = frozenset({("trimesh.caching", "TrackedArray")})


class UnsafePickleError(ValueError):
    """A pickle is unreadable or needs something other than plain data (the message names the file)."""


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        if (module, name) in NDARRAY_ALIASES:
            return numpy.ndarray
        raise pickle.UnpicklingError(
            f"refusing to load '{module}.{name}': only dicts, lists, strings, numbers and numpy arrays are "
            "allowed (this file could run code)")


def loads_pickle(data: bytes, source: str = "<bytes>", what: str = "pickle") -> Any:
    """Unpickle ``data`` with the restricted unpickler; :class:`UnsafePickleError` names ``source``."""
    try:
        try:
            return _RestrictedUnpickler(io.BytesIO(data)).load()
        except UnicodeDecodeError:  # a Python-2 (cPickle) file with numpy arrays
            return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, KeyError,
            ValueError, MemoryError, OverflowError, RecursionError) as exc:
        raise UnsafePickleError(f"{source}: not a readable {what} ({exc})") from exc


def load_pickle(path: str | os.PathLike, what: str = "pickle") -> Any:
    """Read the pickle file ``path`` safely (see the module docstring); ``what`` names it in errors."""
    with open(path, "rb") as handle:
        data = handle.read()
    return loads_pickle(data, os.fspath(path), what)
