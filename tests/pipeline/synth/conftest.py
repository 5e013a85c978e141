"""Shared fixtures of the data-generator tests: one small rendered dataset per session."""
import pytest
from synth_testkit import HAS_BPY, small_config


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A 4-image train split at 160x120 (1 sample, no denoising), rendered once per session."""
    if not HAS_BPY:
        pytest.skip("bpy is not installed")
    from pipeline.synth.generate import generate

    root = tmp_path_factory.mktemp("synth") / "ds"
    config = small_config(root)
    generate(config)
    return root, config
