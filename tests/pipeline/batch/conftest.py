"""Fixtures for the ``lapose batch`` tests: short sequences cut from the bundled sample, a random tiny
checkpoint, and one Ray instance shared by every Ray test of the session (Ray starts slowly on 2 cores)."""
from __future__ import annotations

import pytest

from batch_testdata import cut_sequence


@pytest.fixture(scope="session")
def batch_checkpoint(tmp_path_factory) -> str:
    from lapose.model.inference import write_random_checkpoint

    return write_random_checkpoint(str(tmp_path_factory.mktemp("ckpt") / "tiny.pt"), "tiny", with_scale_net=True,
                                   seed=0)


@pytest.fixture(scope="session")
def sequences(tmp_path_factory) -> dict[str, Path]:
    """Three 4-frame sequences (read-only: tests that break one copy it first)."""
    root = tmp_path_factory.mktemp("seqs")
    return {name: cut_sequence(root / name, range(4 * k, 4 * k + 4)) for k, name in enumerate(("a", "b", "c"))}


@pytest.fixture(scope="session")
def ray_instance():
    """One local Ray instance (2 CPUs) for the session; the engine reuses it instead of starting its own."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield ray
    ray.shutdown()
