"""End to end: the tiny model fits the pose of a fixed toy batch (losses → decoding → network)."""
import torch

from lapose.losses import lapose_loss
from lapose.model.network import build_model


def test_tiny_model_overfits_toy_poses(targets_for):
    model = build_model("tiny", announce=False).train()
    inp = model.example_inputs(4)
    targets = targets_for(model, 4)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    first = None
    for _ in range(60):
        terms = lapose_loss(model(**inp), targets, model.config)
        if first is None:
            first = {k: float(v.detach()) for k, v in terms.items() if v.ndim == 0}
        opt.zero_grad()
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
    with torch.no_grad():
        last = {k: float(v) for k, v in lapose_loss(model(**inp), targets, model.config).items() if v.ndim == 0}
    assert last["rotation"] < 0.3 * first["rotation"], (first, last)
    assert last["point_matching"] < 0.3 * first["point_matching"], (first, last)
    assert last["translation"] < 0.6 * first["translation"], (first, last)
    assert last["size"] < 0.5 * first["size"], (first, last)
