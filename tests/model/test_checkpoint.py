"""Checkpoints: one file restores the model; architecture mismatches fail clearly."""
import pytest
import torch

from lapose.model.checkpoint import (load_checkpoint, load_into, load_scale_checkpoint, save_checkpoint,
                                     save_scale_checkpoint)
from lapose.model.config import PRESETS
from lapose.model.network import build_model
from lapose.model.scale_net import ScaleNet


def test_save_load_gives_identical_outputs(tmp_path, dinov2_file):
    model = build_model("tiny", announce=False)
    dinov2_file(tmp_path / "dino.pth", model.extractor)
    model = build_model("tiny", dino_weights=tmp_path / "dino.pth", announce=False)
    with torch.no_grad():  # move BN statistics away from their defaults
        model.size_head.bn1.running_mean.uniform_(-0.1, 0.1)
    scale = ScaleNet(model.config.scale_net)
    save_checkpoint(tmp_path / "m.pt", model, scale, extra={"step": 7})
    loaded = load_checkpoint(tmp_path / "m.pt")
    assert loaded.config == model.config and loaded.extra == {"step": 7}
    assert loaded.model.frozen_streams == ["dino"]
    assert torch.equal(loaded.model.mean_sizes, model.mean_sizes)
    model.eval()
    inp = model.example_inputs(3)
    with torch.no_grad():
        a, b = model(**inp), loaded.model(**inp)
        for k in a:
            assert torch.equal(a[k], b[k]), k
        s_in = (torch.randn(2, 3, 64, 64), torch.randn(2, 3, 64, 64), torch.tensor([0, 5]), torch.tensor([[50.0, 80.0]] * 2))
        assert torch.equal(scale.eval()(*s_in), loaded.scale_net(*s_in))
    save_scale_checkpoint(tmp_path / "s.pt", scale)
    with torch.no_grad():
        assert torch.equal(load_scale_checkpoint(tmp_path / "s.pt")(*s_in), scale(*s_in))
    assert not list(tmp_path.glob(".tmp-*"))  # atomic writes leave nothing behind


def test_wrong_architecture_is_a_clear_error(tmp_path):
    save_checkpoint(tmp_path / "tiny.pt", build_model("tiny", announce=False))
    with pytest.raises(ValueError, match=r"another architecture \(preset 'tiny'.*preset 'small'"):
        load_into(build_model("small", announce=False), tmp_path / "tiny.pt")
    conv_only = build_model(PRESETS["tiny"].replace(streams="conv", preset="tiny"), announce=False)
    with pytest.raises(ValueError, match="streams: 'both' vs 'conv'.*unexpected keys.*dino_xyz_head"):
        load_into(conv_only, tmp_path / "tiny.pt")
    load_into(build_model("tiny", announce=False), tmp_path / "tiny.pt")  # same architecture is fine


def test_checkpoint_file_errors(tmp_path):
    save_scale_checkpoint(tmp_path / "scale.pt", ScaleNet(PRESETS["tiny"].scale_net))
    with pytest.raises(ValueError, match="is a scale-net checkpoint"):
        load_checkpoint(tmp_path / "scale.pt")
    torch.save(build_model("tiny", announce=False).state_dict(), tmp_path / "raw.pt")
    with pytest.raises(ValueError, match="not a LaPose checkpoint"):
        load_checkpoint(tmp_path / "raw.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    # a checkpoint whose tensors do not match its own config
    model = build_model("tiny", announce=False)
    save_checkpoint(tmp_path / "m.pt", model)
    obj = torch.load(tmp_path / "m.pt", weights_only=True)
    del obj["state_dict"]["pnp_net.fc_z.bias"]
    torch.save(obj, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match=r"missing keys \['pnp_net.fc_z.bias'\]"):
        load_checkpoint(tmp_path / "broken.pt")


def test_partial_load_keeps_the_matching_tensors_and_reports_the_new_ones(tmp_path):
    old = build_model("tiny", announce=False)
    save_checkpoint(tmp_path / "old.pt", old)
    new = build_model(PRESETS["tiny"].replace(size_head_features="geometry"), announce=False)
    with pytest.raises(ValueError, match="another architecture.*size_head_features"):
        load_into(new, tmp_path / "old.pt")
    fresh = load_into(new, tmp_path / "old.pt", partial=True)
    assert fresh and all(k.startswith("size_head.") for k in fresh)
    own, theirs = new.state_dict(), old.state_dict()
    assert all(torch.equal(own[k], theirs[k]) for k in own if k not in fresh)
    assert load_into(build_model("tiny", announce=False), tmp_path / "old.pt", partial=True) == []
    with pytest.raises(ValueError, match="shares only"):  # another backbone is not a changed head
        load_into(build_model("small", announce=False), tmp_path / "old.pt", partial=True)
