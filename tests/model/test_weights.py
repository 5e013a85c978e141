"""Loading pretrained stream weights from local files: formats, resampling, clear errors."""
import pytest
import torch

from lapose.model.config import PRESETS
from lapose.model.network import build_model
from lapose.model.streams import ConvStream, DinoStream


def test_dinov2_release_format_loads_resamples_and_freezes(tmp_path, dinov2_file):
    source = DinoStream(PRESETS["tiny"].dino)
    state = dinov2_file(tmp_path / "dinov2_vits14_pretrain.pth", source, grid=37)
    stream = DinoStream(PRESETS["tiny"].dino)
    stream.load_weights(tmp_path / "dinov2_vits14_pretrain.pth")
    own = stream.vit.state_dict()
    assert torch.equal(own["blocks.1.attn.qkv.weight"], state["blocks.1.attn.qkv.weight"])
    grid = PRESETS["tiny"].dino.grid
    assert own["pos_embed"].shape == (1, 1 + grid * grid, 64)
    assert torch.equal(own["pos_embed"][:, 0], state["pos_embed"][:, 0])  # class token position kept
    assert stream.frozen and all(not p.requires_grad for p in stream.parameters())
    stream.train()
    assert not stream.vit.training


def test_dinov2_timm_format_and_nesting_and_safetensors(tmp_path):
    from safetensors.torch import save_file

    source = DinoStream(PRESETS["tiny"].dino)
    state = {k: v.clone() for k, v in source.vit.state_dict().items()}
    torch.save({"model": {"module." + k: v for k, v in state.items()}}, tmp_path / "nested.pth")
    save_file(state, str(tmp_path / "timm.safetensors"))
    for name in ("nested.pth", "timm.safetensors"):
        stream = DinoStream(PRESETS["tiny"].dino)
        stream.load_weights(tmp_path / name)
        for k, v in state.items():
            assert torch.equal(stream.vit.state_dict()[k], v), (name, k)


def test_dinov2_missing_and_unexpected_keys_are_named(tmp_path, dinov2_file):
    stream = DinoStream(PRESETS["tiny"].dino)
    state = dinov2_file(tmp_path / "a.pth", stream)
    del state["blocks.1.attn.qkv.weight"], state["blocks.0.ls2.gamma"]
    state["register_tokens"] = torch.zeros(1, 4, 64)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError) as err:
        DinoStream(PRESETS["tiny"].dino).load_weights(tmp_path / "bad.pth")
    msg = str(err.value)
    assert "missing keys: blocks.0.ls2.gamma, blocks.1.attn.qkv.weight" in msg
    assert "unexpected keys: register_tokens" in msg and "embed_dim=64" in msg


def test_dinov2_of_another_width_names_shapes(tmp_path, dinov2_file):
    dinov2_file(tmp_path / "s.pth", DinoStream(PRESETS["small"].dino))  # dim 192, depth 4
    with pytest.raises(ValueError, match="unexpected keys: blocks.2") as err:
        DinoStream(PRESETS["tiny"].dino).load_weights(tmp_path / "s.pth")
    assert "shape mismatches: blocks.0.attn.proj.bias file (192,) vs model (64,)" in str(err.value)


def test_convnext_classifier_and_features_formats(tmp_path):
    import timm

    cfg = PRESETS["tiny"].conv
    classifier = timm.create_model(cfg.arch, pretrained=False, dims=cfg.dims, depths=cfg.depths)
    torch.save(classifier.state_dict(), tmp_path / "convnext.pth")
    stream = ConvStream(cfg)
    stream.load_weights(tmp_path / "convnext.pth")
    assert torch.equal(stream.body.state_dict()["stages_3.blocks.0.mlp.fc1.weight"],
                       classifier.state_dict()["stages.3.blocks.0.mlp.fc1.weight"])
    torch.save({"state_dict": stream.body.state_dict()}, tmp_path / "features.pth")
    ConvStream(cfg).load_weights(tmp_path / "features.pth")
    bad = classifier.state_dict()
    del bad["stem.0.weight"]
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="missing keys: stem_0.weight"):
        ConvStream(cfg).load_weights(tmp_path / "bad.pth")


def test_weights_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        build_model("tiny", dino_weights=tmp_path / "nope.pth", announce=False)
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot read weights file"):
        build_model("tiny", conv_weights=tmp_path / "junk.pth", announce=False)
    torch.save({"epoch": 3}, tmp_path / "empty.pth")
    with pytest.raises(ValueError, match="holds no state dict"):
        build_model("tiny", dino_weights=tmp_path / "empty.pth", announce=False)
    with pytest.raises(ValueError, match="no DINO stream"):
        build_model(PRESETS["tiny"].replace(streams="conv"), dino_weights=tmp_path / "empty.pth", announce=False)


def test_official_dinov2_vits14_layout_fits_the_paper_preset(tmp_path):
    """A file with the key names and shapes of ``dinov2_vits14_pretrain.pth`` (written here from
    the published layout, not from our model) loads into the paper preset's DINO stream."""
    dim, hidden = 384, 1536
    state = {"cls_token": torch.zeros(1, 1, dim), "pos_embed": torch.randn(1, 1 + 37 * 37, dim),
             "mask_token": torch.zeros(1, dim), "patch_embed.proj.weight": torch.zeros(dim, 3, 14, 14),
             "patch_embed.proj.bias": torch.zeros(dim), "norm.weight": torch.ones(dim), "norm.bias": torch.zeros(dim)}
    for i in range(12):
        p = f"blocks.{i}."
        state.update({p + "norm1.weight": torch.ones(dim), p + "norm1.bias": torch.zeros(dim),
                      p + "attn.qkv.weight": torch.full((3 * dim, dim), float(i)), p + "attn.qkv.bias": torch.zeros(3 * dim),
                      p + "attn.proj.weight": torch.zeros(dim, dim), p + "attn.proj.bias": torch.zeros(dim),
                      p + "ls1.gamma": torch.ones(dim), p + "norm2.weight": torch.ones(dim),
                      p + "norm2.bias": torch.zeros(dim), p + "mlp.fc1.weight": torch.zeros(hidden, dim),
                      p + "mlp.fc1.bias": torch.zeros(hidden), p + "mlp.fc2.weight": torch.zeros(dim, hidden),
                      p + "mlp.fc2.bias": torch.zeros(dim), p + "ls2.gamma": torch.ones(dim)})
    torch.save(state, tmp_path / "dinov2_vits14_pretrain.pth")
    stream = DinoStream(PRESETS["paper"].dino)
    stream.load_weights(tmp_path / "dinov2_vits14_pretrain.pth")
    own = stream.vit.state_dict()
    assert own["pos_embed"].shape == (1, 1 + 32 * 32, dim)
    assert float(own["blocks.11.attn.qkv.weight"][0, 0]) == 11.0
    assert stream.frozen
