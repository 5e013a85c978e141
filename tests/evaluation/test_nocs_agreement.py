"""NOCS-map agreement: μ error per channel against the zero map and the truth at the predicted rotation."""
from pathlib import Path

import pytest
import torch

from lapose.data.dataset import NocsInstanceDataset, SampleConfig, SourceSpec, collate
from lapose.evaluation.nocs_agreement import masked_channel_error, nocs_map_errors
from lapose.model.network import build_model

FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "nocs_tiny"


def test_masked_channel_error_averages_over_the_mask_only():
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.tensor([[[[1.0, 5.0], [1.0, 5.0]]] * 3])
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    assert masked_channel_error(pred, target, mask).tolist() == [[1.0, 1.0, 1.0]]
    assert masked_channel_error(pred, target, torch.zeros_like(mask)).tolist() == [[0.0, 0.0, 0.0]]


def test_a_perfect_map_scores_zero_and_the_references_are_what_they_say():
    model = build_model("tiny", announce=False).eval()
    ds = NocsInstanceDataset([SourceSpec(str(FIXTURE))], SampleConfig.for_model(model.config, train=False), seed=0)
    batch = collate([ds[i] for i in range(4)])
    with torch.no_grad():
        out = model(rgb_conv=batch.get("rgb_conv"), rgb_dino=batch.get("rgb_dino"), coord2d=batch["coord2d"],
                    mask=batch["mask"], cat_index=batch["cat_index"])
    errors = nocs_map_errors(out, batch, model.config.out_res)
    assert set(errors) == {"mu_conv", "mu_dino", "zero", "truth_at_predicted_rotation"}
    assert all(v.shape == (4, 3) for v in errors.values())
    # Asymmetric instances: their truth is not turned, so the zero map's error is the mean |x|.
    asym = ~batch["symmetric"]
    assert asym.any()
    assert torch.allclose(errors["zero"][asym], masked_channel_error(torch.zeros_like(batch["nocs"]), batch["nocs"],
                                                                     batch["mask_gt"])[asym])
    # The truth fed back as μ: zero error.
    perfect = dict(out, mu_conv=batch["nocs"].clone())
    assert torch.allclose(nocs_map_errors(perfect, batch, model.config.out_res)["mu_conv"][asym],
                          torch.zeros(int(asym.sum()), 3), atol=1e-6)
    # A network whose rotation is exact makes the truth-at-predicted-rotation reference vanish.
    exact = dict(out, rot6d=_rot6d_for(batch, model.config.out_res, out))
    assert float(nocs_map_errors(exact, batch, model.config.out_res)["truth_at_predicted_rotation"].max()) == \
        pytest.approx(0.0, abs=1e-4)


def _rot6d_for(batch, out_res, out):
    """rot6d outputs that decode to the batch's true rotations at the network's own translation."""
    from lapose.model.decoding import decode_translation, encode_pose

    geometry = (batch["crop_center"], batch["crop_size"], batch["box_wh"], batch["K"], out_res)
    t_norm = decode_translation(out["delta_t"], *geometry)
    return encode_pose(batch["R"], t_norm, *geometry)[0]


def test_bench_overfit_fits_the_picked_crops(tmp_path, capsys, bench_script):
    """``bench_nocs.py --overfit``: training on a few crops drives their μ error down (the diagnostic works)."""
    import json

    from lapose.model.checkpoint import write_random_checkpoint

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    assert bench_script("bench_nocs").main(["--ckpt", f"tiny={ckpt}", "--data", str(FIXTURE), "--instances", "2",
                               "--overfit", "100", "--lr", "3e-3", "--threads", "1"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["step"] for line in lines] == [0, 50, 100]
    assert sum(lines[-1]["mu_conv"]) < 0.6 * sum(lines[0]["mu_conv"])


@pytest.mark.parametrize("args, message", [
    (["--categories", "cup"], "unknown ['cup']"),
    (["--overfit", "5", "--ckpt", "b=x.pt"], "exactly one --ckpt"),
    (["--instances", "0"], "expected a number of crops ≥ 1"),
])
def test_bench_refuses_bad_options(args, message, capsys, bench_script):
    with pytest.raises(SystemExit):
        bench_script("bench_nocs").main(["--ckpt", "a=x.pt", "--data", str(FIXTURE), *args])
    assert message in capsys.readouterr().err


def test_bench_refuses_a_selection_with_no_crops(tmp_path, capsys, bench_script):
    """A category the split does not hold: a clear error, not a crash on an empty batch."""
    from lapose.model.checkpoint import write_random_checkpoint

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    ds = NocsInstanceDataset([SourceSpec(str(FIXTURE), split="train")],
                             SampleConfig.for_model(build_model("tiny", announce=False).config, train=False), seed=0)
    present = {int(ds[i]["cat_index"]) for i in range(len(ds))}
    from lapose.categories import CATEGORIES

    absent = [c for k, c in enumerate(CATEGORIES) if k not in present]
    assert absent, "the fixture was expected to lack a category (it has no mug)"
    with pytest.raises(SystemExit):
        bench_script("bench_nocs").main(["--ckpt", f"tiny={ckpt}", "--data", str(FIXTURE), "--split", "train",
                            "--categories", absent[0]])
    assert "no crops match --categories" in capsys.readouterr().err
