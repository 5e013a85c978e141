"""Shared pytest set-up: keep Blender and caches out of the user's home."""
import os
import tempfile

_tmp = tempfile.mkdtemp(prefix="lapose-tests-")
os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_tmp, "blender"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
