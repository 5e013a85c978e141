"""Network shapes per preset, forward/backward, gradient flow, frozen stream, input checking."""

import pytest
import torch

from lapose.losses import lapose_loss
from lapose.model.config import ABLATION_ROWS, PRESETS, ablation_config
from lapose.model.network import build_model


def _expected_shapes(cfg, batch):
    r = cfg.out_res
    shapes = {"rot6d": (batch, 6), "delta_t": (batch, 3), "size": (batch, 3), "delta_size": (batch, 3)}
    for s in [s for s in ("conv", "dino") if (cfg.uses_conv if s == "conv" else cfg.uses_dino)]:
        shapes[f"mu_{s}"] = (batch, 3, r, r)
        if cfg.has_variance:
            shapes[f"log_var_{s}"] = (batch, 1, r, r)
    return shapes


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_output_shapes_and_dtypes_per_preset(name):
    model = build_model(name, announce=False).eval()
    batch = 1 if name == "paper" else 3
    with torch.no_grad():
        out = model(**model.example_inputs(batch))
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(model.config, batch)
    assert all(v.dtype == torch.float32 and torch.isfinite(v).all() for v in out.values())
    h = model.config.heads
    for s in ("conv", "dino"):
        assert out[f"log_var_{s}"].min() >= h.log_var_min and out[f"log_var_{s}"].max() <= h.log_var_max


def test_paper_preset_matches_the_published_sizes():
    cfg = PRESETS["paper"]
    assert (cfg.conv.arch, cfg.conv.img_size, cfg.dino.img_size, cfg.dino.patch_size, cfg.out_res) == \
        ("convnext_base", 256, 448, 14, 64)
    model = build_model(cfg, announce=False)
    count = lambda m: sum(p.numel() for p in m.parameters())
    assert count(model.backbone) == 87_564_416          # ConvNeXt-B features_only (reference §2.2)
    # ViT-S/14: the hub model (≈ 22.06 M) has a 37×37 position grid, a mask token and a final
    # norm; ours has a 32×32 grid and neither of the other two.
    hub_equivalent = count(model.extractor) + (37 * 37 - 32 * 32) * 384 + 384 + 2 * 384
    assert abs(hub_equivalent - 22.06e6) < 0.01e6
    assert model.pnp_net.fc1.in_features == 8192 and model.config.pnp_in_channels == 10


def test_small_checkpoint_budget():
    model = build_model("small", announce=False)
    n_bytes = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    assert n_bytes < 30e6


def test_tiny_forward_is_deterministic_and_backward_runs():
    # Speed lives in bench/ (bench_train.py, `lapose bench model`), not in timed assertions.
    model = build_model("tiny", announce=False)
    inp = model.example_inputs(4)
    model.eval()
    with torch.no_grad():
        first, second = model(**inp), model(**inp)
    assert all(torch.equal(first[k], second[k]) for k in first)
    model.train()
    out = model(**inp)
    sum(v.mean() for v in out.values()).backward()
    assert all(p.grad is not None for p in model.parameters())


@pytest.mark.parametrize("row", sorted(ABLATION_ROWS))
def test_ablation_rows_build_and_train_step(row, targets_for):
    cfg = ablation_config(row, "tiny")
    model = build_model(cfg, announce=False).train()
    out = model(**model.example_inputs(4))
    assert set(out) == set(_expected_shapes(cfg, 4))
    targets = targets_for(model, 4)
    if not cfg.scale_agnostic:  # metric targets in row B
        targets.t, targets.size = targets.t * 0.2, targets.size * 0.2
    loss = lapose_loss(out, targets, cfg)
    assert torch.isfinite(loss["total"])
    loss["total"].backward()


def test_gradients_reach_every_trainable_parameter(targets_for):
    model = build_model("tiny", announce=False).train()
    loss = lapose_loss(model(**model.example_inputs(4)), targets_for(model, 4), model.config)["total"]
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []


def test_frozen_dino_stream_gets_no_gradient(tmp_path, targets_for, dinov2_file):
    model = build_model("tiny", announce=False)
    dinov2_file(tmp_path / "dinov2.pth", model.extractor)
    model = build_model("tiny", dino_weights=tmp_path / "dinov2.pth", announce=False).train()
    assert model.frozen_streams == ["dino"] and not model.extractor.vit.training
    loss = lapose_loss(model(**model.example_inputs(4)), targets_for(model, 4), model.config)["total"]
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("extractor."):
            assert not p.requires_grad and p.grad is None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_training_from_scratch_is_announced_once(caplog):
    with caplog.at_level("WARNING", logger="lapose.model"):
        model = build_model("tiny")
        model(**model.example_inputs(2))
    msgs = [r.getMessage() for r in caplog.records if "from scratch" in r.getMessage()]
    assert len(msgs) == 1


@pytest.mark.parametrize("field,value,match", [
    ("rgb_conv", torch.zeros(2, 4, 64, 64), r"rgb_conv: expected shape \(B, 3, 64, 64\)"),
    ("rgb_conv", torch.zeros(2, 3, 96, 96), r"rgb_conv: expected shape \(B, 3, 64, 64\).*got \(2, 3, 96, 96\)"),
    ("rgb_dino", torch.zeros(2, 3, 224, 224), r"rgb_dino: expected shape \(B, 3, 112, 112\)"),
    ("coord2d", torch.zeros(2, 3, 16, 16), r"coord2d: expected shape \(B, 2, 16, 16\)"),
    ("mask", torch.zeros(3, 1, 16, 16), "batch size 3"),
    ("cat_index", torch.tensor([0, 6]), r"category indices in 0\.\.5"),
    ("cat_index", torch.tensor([0.0, 1.0]), "integer tensor"),
    ("rgb_dino", None, "got None"),
])
def test_bad_inputs_raise_value_error(field, value, match):
    model = build_model("tiny", announce=False).eval()
    inp = model.example_inputs(2)
    inp[field] = value
    with pytest.raises(ValueError, match=match):
        model(**inp)


def test_invalid_configs_raise():
    tiny = PRESETS["tiny"]
    with pytest.raises(ValueError, match="variance_to_pnp"):
        tiny.replace(variance="none")
    with pytest.raises(ValueError, match="streams"):
        tiny.replace(streams="rgb")
    with pytest.raises(ValueError, match="unknown model preset"):
        build_model("huge")
    with pytest.raises(ValueError, match="unknown ablation row"):
        ablation_config("Z")
    with pytest.raises(ValueError, match="DINO grid"):
        tiny.replace(dino=tiny.dino.__class__(img_size=98, embed_dim=64, depth=2, num_heads=2))
    assert type(tiny).from_dict(tiny.to_dict()) == tiny


def test_conv_size_must_fit_the_maps():
    tiny = PRESETS["tiny"]
    with pytest.raises(ValueError, match="conv.img_size/32"):
        tiny.replace(conv=tiny.conv.__class__(arch="convnext_atto", img_size=80))


def test_variance_learned_but_not_fed_to_the_pnp(targets_for):
    cfg = PRESETS["tiny"].replace(variance_to_pnp=False)
    model = build_model(cfg, announce=False).train()
    assert model.pnp_net.features[0].in_channels == 8
    out = model(**model.example_inputs(4))
    assert "log_var_conv" in out and "log_var_dino" in out
    lapose_loss(out, targets_for(model, 4), cfg)["total"].backward()
    assert model.variance_head.conv4.weight.grad.abs().sum() > 0


def test_geometry_size_head_reads_the_nocs_maps_and_starts_at_the_prior(targets_for):
    """size_head_features="geometry": Δsize = 0 at initialisation (a fine-tune's first poses are the
    loaded model's), the size depends on the μ maps, and the size loss trains the head."""
    model = build_model(PRESETS["tiny"].replace(size_head_features="geometry"), announce=False)
    inputs = model.example_inputs(4)
    out = model.eval()(**inputs)
    assert torch.equal(out["delta_size"], torch.zeros(4, 3))
    torch.nn.init.normal_(model.size_head.fc2.weight, std=0.1)
    with torch.no_grad():
        base = model(**inputs)["size"]
        model.xyz_head.out_layer.bias += 0.3  # shift μ_conv: only the maps change, not the image features
        moved = model(**inputs)["size"]
    assert (base - moved).abs().max() > 1e-4
    # Δ is per category: the same crop read as another class gets that class's Δ row.
    with torch.no_grad():
        as_mug = model(**{**inputs, "cat_index": torch.full((4,), 5)})["delta_size"]
        as_bowl = model(**{**inputs, "cat_index": torch.full((4,), 1)})["delta_size"]
        rows = model.size_head.fc2.weight.view(6, 3, -1)
    assert (as_mug - as_bowl).abs().max() > 1e-4
    assert not torch.equal(rows[5], rows[1])
    model.train()
    loss = lapose_loss(model(**inputs), targets_for(model, 4), model.config)
    loss["size"].backward()
    assert model.size_head.fc1.weight.grad.abs().sum() > 0


def test_geometry_size_head_needs_the_scale_agnostic_pose():
    with pytest.raises(ValueError, match="geometry.*scale_agnostic"):
        PRESETS["tiny"].replace(size_head_features="geometry", scale_agnostic=False)
    with pytest.raises(ValueError, match="size_head_features"):
        PRESETS["tiny"].replace(size_head_features="pooled")
