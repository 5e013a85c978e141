"""bf16 autocast of the forward pass: decoding and outputs stay fp32, poses close to fp32."""
import numpy as np
import pytest
import torch

from lapose.model.inference import CONFIDENCE_SIGMA, forward_poses, pose_confidence
from lapose.model.network import build_model
from lapose.model.precision import check_precision, forward_context, outputs_to_fp32


def _inputs(model, batch=6):
    inp = model.example_inputs(batch)
    r = model.config.out_res
    inp.update(crop_center=torch.full((batch, 2), 160.0), crop_size=torch.full((batch,), 96.0),
               box_wh=torch.full((batch, 2), 64.0), K=torch.tensor([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
               .expand(batch, 3, 3).clone())
    assert inp["coord2d"].shape[-1] == r
    return inp


def test_check_precision_names_the_choices():
    assert check_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="fp32, bf16"):
        check_precision("half")


def test_forward_context_is_a_no_op_for_fp32_and_autocasts_for_bf16():
    x = torch.randn(4, 8)
    w = torch.randn(8, 8)
    with forward_context("cpu", "fp32"):
        assert (x @ w).dtype == torch.float32
    with forward_context("cpu", "bf16"):
        assert (x @ w).dtype == torch.bfloat16
    out = outputs_to_fp32({"a": torch.zeros(2, dtype=torch.bfloat16), "i": torch.zeros(2, dtype=torch.int64)})
    assert out["a"].dtype == torch.float32 and out["i"].dtype == torch.int64


def test_bf16_forward_poses_are_fp32_and_close_to_fp32():
    torch.manual_seed(0)
    model = build_model("tiny", announce=False).eval()
    inp = _inputs(model)
    with torch.no_grad():
        ref = forward_poses(model, None, inp, "fp32")
        low = forward_poses(model, None, inp, "bf16")
    for key in ("R", "t_norm", "s_norm", "d", "confidence"):
        assert low[key].dtype == torch.float32, key
    # Rotations stay orthonormal (Gram–Schmidt in fp32) and agree with fp32 to bf16's resolution.
    eye = torch.eye(3).expand_as(low["R"])
    assert torch.allclose(low["R"] @ low["R"].transpose(1, 2), eye, atol=1e-5)
    cos = ((low["R"] * ref["R"]).sum(dim=(1, 2)) - 1) / 2
    angle = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    assert float(angle.max()) < 5.0
    assert torch.allclose(low["t_norm"], ref["t_norm"], rtol=0.05, atol=0.05)


def test_pose_confidence_is_monotone_and_half_at_sigma0():
    var = torch.tensor([[CONFIDENCE_SIGMA ** 2], [0.0], [1.0]])
    conf = pose_confidence(var)
    assert conf[0] == pytest.approx(0.5) and conf[1] == pytest.approx(1.0) and 0 < conf[2] < conf[0]
    two = pose_confidence(torch.tensor([[0.01, 0.03]]))
    assert float(two) == pytest.approx(1 / (1 + np.sqrt(0.02) / CONFIDENCE_SIGMA))


def test_auto_precision_resolves_by_the_device(monkeypatch):
    from lapose.model import precision as mod

    monkeypatch.setattr(mod, "has_fast_bf16", lambda device: True)
    assert mod.resolve_precision("auto", "cpu") == "bf16"
    monkeypatch.setattr(mod, "has_fast_bf16", lambda device: False)
    assert mod.resolve_precision("auto", "cpu") == "fp32"
    assert mod.resolve_precision("fp32", "cpu") == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        mod.resolve_precision("fp8", "cpu")
