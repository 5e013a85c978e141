"""The one device resolver: auto, cpu, cuda[:N], and clear errors."""
import pytest
import torch

from lapose.device import DEFAULT_DEVICE, resolve_device


def test_auto_is_the_default_and_picks_cuda_only_when_visible():
    assert DEFAULT_DEVICE == "auto"
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device().type == expected and resolve_device("auto").type == expected
    assert resolve_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("bad", ["tpu", "gpu0", "mps"])
def test_unknown_devices_are_refused_with_the_choices(bad):
    with pytest.raises(ValueError, match="'auto', 'cpu' or 'cuda"):
        resolve_device(bad)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a visible GPU")
def test_cuda_without_a_gpu_is_a_clear_error():
    with pytest.raises(ValueError, match="no CUDA GPU is visible"):
        resolve_device("cuda:0")
