"""Fixtures for the detector tests."""
import pytest


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> str:
    """A randomly initialised ``tiny`` LaPose checkpoint with a scale net (untrained)."""
    from lapose.model.inference import write_random_checkpoint

    return write_random_checkpoint(str(tmp_path_factory.mktemp("ckpt") / "tiny.pt"), "tiny", with_scale_net=True)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread: two threads on the shared 2-core machine oversubscribe and run many times slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
