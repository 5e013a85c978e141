"""``lapose bench model``: the JSON it prints and its errors."""
import json

import pytest
import torch

from pipeline.cli.main import main


def test_bench_model_tiny_json(capsys):
    assert main(["bench", "model", "--preset", "tiny", "--batch", "2", "--runs", "1", "--warmup", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["preset"] == "tiny" and out["device"] == "cpu"
    assert out["parameters"]["pose_net"] == sum(out["parameters"]["by_module"].values())
    g = out["gmacs_per_object"]
    assert 0 < g["pose_net"] < 0.1 and g["total"] == pytest.approx(g["pose_net"] + g["scale_net"])
    assert g["pose_net"] == pytest.approx(sum(g["pose_net_by_module"].values()), rel=1e-6)
    assert set(out["throughput"]) == {"batch_1", "batch_2"}
    assert all(t["objects_per_s"] > 0 for t in out["throughput"].values())
    assert out["matmul_gflops"] > 0.1


def test_bench_errors(capsys):
    assert main(["bench", "model", "--preset", "huge", "--runs", "1"]) == 2
    assert "unknown model preset 'huge'" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["bench", "model", "--preset", "tiny", "--device", "cuda"]) == 2
        assert "no CUDA GPU is visible" in capsys.readouterr().err


def test_paper_gmacs_match_the_reference_counts():
    """Per-module GMACs of the paper preset vs the reference's counts (§10; variance head shares
    its upsampled context between the two calls, so 0.87 + 2×1.84 instead of 2×2.71)."""
    from pipeline.cli.bench import _count_macs
    from lapose.model.network import build_model

    model = build_model("paper", announce=False).eval()
    inp = model.example_inputs(1)
    with torch.no_grad():
        _, per_module = _count_macs(model, lambda: model(**inp))
    got = {k.split(".", 1)[1]: v / 1e9 for k, v in per_module.items() if k.count(".") == 1}
    expected = {"backbone": 20.05, "extractor": 31.7, "dino_xyz_head": 15.41, "xyz_head": 6.50,
                "variance_head": 0.87 + 2 * 1.84, "pnp_net": 0.076}
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, rel=0.02), name
