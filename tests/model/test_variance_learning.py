"""The predicted variance learns what the paper says: high where the NOCS targets are unreliable."""
import torch

from lapose.losses import gaussian_nocs_loss, laplace_nocs_loss
from lapose.model.config import PRESETS
from lapose.model.network import build_model


def _train_on_corrupted_toy_batch(config, loss_fn, steps=40):
    torch.manual_seed(0)
    model = build_model(config, announce=False).train()
    inp = model.example_inputs(4)
    r = config.out_res
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, r), torch.linspace(-1, 1, r), indexing="ij")
    inp["coord2d"] = torch.stack([xs, ys])[None].expand(4, 2, r, r).clone()
    inp["mask"] = torch.ones(4, 1, r, r)
    clean = 0.4 * torch.stack([xs, ys, xs * ys])[None].expand(4, 3, r, r)
    corrupted = torch.zeros(1, 1, r, r, dtype=torch.bool)
    corrupted[..., :, 3 * r // 4:] = True  # right quarter: target NOCS replaced by noise
    noise = torch.rand(4, 3, r, r, generator=torch.Generator().manual_seed(1)) - 0.5
    target = torch.where(corrupted, noise, clean)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(steps):
        out = model(**inp)
        loss = sum(loss_fn(out[f"mu_{s}"], out[f"log_var_{s}"], target, inp["mask"]) for s in ("conv", "dino"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(**inp)
    ratios = {}
    for s in ("conv", "dino"):
        var = out[f"log_var_{s}"].exp()
        region = corrupted.expand_as(var)
        ratios[s] = float(var[region].mean() / var[~region].mean())
    return ratios


def test_laplacian_variance_is_higher_on_corrupted_targets():
    ratios = _train_on_corrupted_toy_batch(PRESETS["tiny"], laplace_nocs_loss)
    assert ratios["conv"] > 5 and ratios["dino"] > 5, ratios


def test_gaussian_variance_is_higher_on_corrupted_targets():
    ratios = _train_on_corrupted_toy_batch(PRESETS["tiny"].replace(variance="gaussian"), gaussian_nocs_loss)
    assert ratios["conv"] > 3 and ratios["dino"] > 3, ratios
