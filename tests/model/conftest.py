"""Shared helpers for the model tests."""
import numpy as np
import pytest
import torch

from lapose.losses import PoseTargets


def toy_targets(model, batch: int, seed: int = 0) -> PoseTargets:
    """Plausible ground truth for ``batch`` crops of the model's resolution."""
    g = torch.Generator().manual_seed(seed)
    r = model.config.out_res
    q = torch.randn(batch, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    R = torch.stack([torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    K = torch.tensor([[591.0, 0, 322.5], [0, 590.2, 244.1], [0, 0, 1]]).expand(batch, 3, 3).clone()
    t = torch.stack([torch.rand(batch, generator=g) * 0.4 - 0.2, torch.rand(batch, generator=g) * 0.3 - 0.15,
                     0.6 + torch.rand(batch, generator=g)], 1)
    d = 0.15 + 0.2 * torch.rand(batch, generator=g)
    size = torch.rand(batch, 3, generator=g) + 0.3
    size = size / size.norm(dim=1, keepdim=True)
    return PoseTargets(
        nocs=torch.rand(batch, 3, r, r, generator=g) - 0.5, mask=(torch.rand(batch, 1, r, r, generator=g) > 0.3).float(),
        R=R, t=t / d[:, None], size=size, symmetric=torch.arange(batch) % 2 == 0,
        crop_center=torch.tensor([[320.0, 240.0]]).expand(batch, 2).clone(),
        crop_size=torch.full((batch,), 240.0), box_wh=torch.tensor([[120.0, 100.0]]).expand(batch, 2).clone(), K=K,
        points=torch.rand(batch, 32, 3, generator=g) - 0.5)


@pytest.fixture
def targets_for():
    return toy_targets


def write_dinov2_release_file(path, stream, grid=37):
    """A DINOv2 release-format file for ``stream``'s ViT: mask_token, final norm, 37×37 pos_embed."""
    state = {k: v.clone() for k, v in stream.vit.state_dict().items()}
    dim = stream.cfg.embed_dim
    state["pos_embed"] = torch.randn(1, 1 + grid * grid, dim)
    state["mask_token"] = torch.zeros(1, dim)
    state["norm.weight"], state["norm.bias"] = torch.ones(dim), torch.zeros(dim)
    torch.save(state, path)
    return state


@pytest.fixture
def dinov2_file():
    return write_dinov2_release_file


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Run model tests on one intra-op thread: on a shared 2-core machine, OpenMP spinning made
    the tiny-model training test 40× slower with 2 threads under load (115 s vs 2.7 s)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
