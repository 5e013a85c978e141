"""Optional: the built extension end to end under other bpy versions (e.g. the 4.2 LTS module).

Set ``LAPOSE_EXTRA_BPY_PYTHONS`` to interpreters (``os.pathsep``-separated) that have ``bpy`` and
numpy, e.g. ``python3.11 -m venv venv42 && venv42/bin/pip install bpy==4.2.23 numpy==1.26.4``.
Skipped when unset.
"""
import os
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("bpy")

from pipeline.extension import repo_root  # noqa: E402

PYTHONS = [p for p in os.environ.get("LAPOSE_EXTRA_BPY_PYTHONS", "").split(os.pathsep) if p]

pytestmark = [pytest.mark.blender, pytest.mark.skipif(not PYTHONS, reason="LAPOSE_EXTRA_BPY_PYTHONS not set")]


@pytest.mark.parametrize("python", PYTHONS)
def test_extension_under_other_bpy(built, tmp_path, python):
    env = {**os.environ, "PYTHONPATH": str(repo_root()),
           "BLENDER_USER_RESOURCES": str(tmp_path / "blender"), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    proc = subprocess.run([python, str(Path(__file__).with_name("compat_smoke.py")), str(built.staging.parent),
                           str(tmp_path)], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0 and "SMOKE OK" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]
    print(proc.stdout.strip().splitlines()[-1])
