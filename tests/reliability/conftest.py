"""Fixtures of the reliability corpus: one workspace template and one random tiny checkpoint per session."""
from __future__ import annotations

import pytest

from reliability_kit import copy_workspace, make_workspace, snapshot


@pytest.fixture(scope="session")
def workspace_template(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("reliability_template"))


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory) -> str:
    """A randomly initialised ``tiny`` LaPose checkpoint with a scale net (fast; outputs are not meaningful)."""
    from lapose.model.inference import write_random_checkpoint

    path = tmp_path_factory.mktemp("reliability_ckpt") / "tiny.pt"
    return write_random_checkpoint(str(path), "tiny", with_scale_net=True, seed=0)


@pytest.fixture()
def ws(tmp_path, workspace_template):
    """A fresh copy of the workspace (``seq/``, ``detections.json``) in this test's tmp folder."""
    return copy_workspace(workspace_template, tmp_path / "ws")


@pytest.fixture()
def hashes():
    return snapshot
