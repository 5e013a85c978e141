"""Fixtures for the Blender extension tests: build once, enable from the staging folder per test."""
from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402  (on sys.path once bpy is imported)

from addon_testdata import ADDON_MODULE, enable_from  # noqa: E402
from pipeline.extension import build_extension  # noqa: E402


@pytest.fixture(scope="session")
def built(tmp_path_factory):
    """The extension built once per session: BuildResult (staging folder + validated zip)."""
    return build_extension(tmp_path_factory.mktemp("addon_build"), validate=True)


@pytest.fixture
def lp(built):
    """The enabled add-on package (fresh empty scene)."""
    module = enable_from(built.staging.parent)
    yield module
    addon_utils.disable(ADDON_MODULE, default_set=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
