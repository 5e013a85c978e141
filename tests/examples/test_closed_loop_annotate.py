"""examples/closed_loop/annotate.py refuses bad arguments before Blender does any work (exit 2, nothing written)."""
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.blender


@pytest.mark.parametrize("extra, message", [
    (["--corrections", "3"], "--corrections 3 needs --truth"),
    (["--corrections", "-1", "--truth", "t.jsonl"], "--corrections -1: expected a whole number >= 0"),
    (["--corrections", "0", "--unreviewed", "all"], "argument --unreviewed: invalid choice: 'all'"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, extra, message):
    pytest.importorskip("bpy")
    samples = tmp_path / "samples"
    proc = subprocess.run([sys.executable, "examples/closed_loop/annotate.py", "--zip", str(tmp_path / "none.zip"),
                           "--poses", str(tmp_path / "poses.jsonl"), "--samples", str(samples), *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert not samples.exists()
