"""Shared pytest set-up: keep Blender and caches out of the user's home; shared small fixtures."""
import importlib.util
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

_tmp = tempfile.mkdtemp(prefix="lapose-tests-")
os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_tmp, "blender"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))


def _pose_frame(index=0, n=2):
    """A 128x96 ``FramePoses`` with ``n`` objects (a bottle, then mugs), track ids 1..n."""
    from lapose.formats.poses import FramePoses, PoseInstance
    from lapose.geometry import rot_y

    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    insts = [PoseInstance.from_metric(i + 1, "mug" if i else "bottle", rot_y(30.0 * i), [0.05 * i, 0.0, 0.6],
                                      [0.08, 0.2, 0.08], score=0.5 + 0.1 * i, bbox=[10, 10, 50, 40],
                                      uncertainty={"conv": 0.01 * (i + 1)}) for i in range(n)]
    return FramePoses(index, "f.png", K, 128, 96, insts)


@pytest.fixture
def pose_frame():
    """Factory of small ``FramePoses`` records: ``pose_frame(index=0, n=2)``."""
    return _pose_frame


def _load_bench(name: str):
    """The module of ``bench/<name>.py`` (the benchmarks are scripts, not a package)."""
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def bench_script():
    """Loader of a benchmark script's module: ``bench_script("bench_nocs").main([...])``."""
    return _load_bench
