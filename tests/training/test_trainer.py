"""Trainer: schedule, gradient centralisation, loss goes down, resume after a kill, --init fine-tuning."""
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lapose.data.dataset import SourceSpec
from lapose.model.checkpoint import load_checkpoint
from lapose.training import OptimConfig, TrainConfig, centralise_gradients, evaluate_loss, lr_factor, read_log, train
from lapose.training import trainer as trainer_mod

FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "nocs_tiny"


def _config(out, **changes) -> TrainConfig:
    base = dict(out=str(out), sources=(SourceSpec(str(FIXTURE)),), preset="tiny", epochs=2, batch_size=4,
                samples_per_epoch=8, workers=0, seed=0, device="cpu", progress=False,
                optim=OptimConfig(warmup_steps=2))
    base.update(changes)
    return TrainConfig(**base)


def test_lr_schedule_warmup_flat_cosine():
    cfg = OptimConfig()
    assert lr_factor(0, 1000, cfg) == pytest.approx(0.001)
    assert lr_factor(50, 1000, cfg) == pytest.approx(0.001 * 0.5 + 0.5)
    assert lr_factor(100, 1000, cfg) == 1.0 and lr_factor(719, 1000, cfg) == 1.0
    assert lr_factor(860, 1000, cfg) == pytest.approx(0.5)
    assert lr_factor(1000, 1000, cfg) == pytest.approx(0.0, abs=1e-12)
    values = [lr_factor(s, 1000, cfg) for s in range(720, 1001)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_gradient_centralisation():
    w = torch.nn.Parameter(torch.zeros(4, 3, 2, 2))
    b = torch.nn.Parameter(torch.zeros(4))
    w.grad = torch.randn(4, 3, 2, 2)
    b.grad = torch.randn(4)
    bias_grad = b.grad.clone()
    centralise_gradients([w, b])
    assert torch.allclose(w.grad.mean(dim=(1, 2, 3)), torch.zeros(4), atol=1e-6)
    assert torch.equal(b.grad, bias_grad)                                 # 1-D tensors untouched


@pytest.mark.slow
def test_tiny_training_drives_the_loss_down(tmp_path):
    """8 fixed samples (test crop, no augmentation), one batch per step: the loss falls within 20 steps."""
    cfg = _config(tmp_path / "run", epochs=20, batch_size=8, samples_per_epoch=8, augment=False, dzi=False,
                  sources=(SourceSpec(str(FIXTURE), frame_size=(640, 480)),), optim=OptimConfig(warmup_steps=2, lr=2e-3))
    result = train(cfg)
    rows = read_log(tmp_path / "run" / "log.csv")
    assert len(rows) == result.steps == 20
    totals = np.array([r["total"] for r in rows])
    assert np.isfinite(totals).all()
    assert totals[-4:].mean() < 0.85 * totals[:4].mean(), totals
    for key in ("rotation", "translation", "size", "point_matching", "coord_conv", "coord_dino", "lr"):
        assert key in rows[0]
    ckpt = load_checkpoint(tmp_path / "run" / "model.pt")
    assert ckpt.config.preset == "tiny" and ckpt.extra["steps"] == 20
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 20 and summary["samples_per_second"] > 0


def _slowing_clock(fast_calls: int, fast_s: float, slow_s: float):
    """A stand-in for ``time.perf_counter``: each call advances ``fast_s`` for the first ``fast_calls`` calls,
    then ``slow_s`` (a machine that slows down partway through a run)."""
    state = {"t": 0.0, "calls": 0}

    def perf_counter() -> float:
        state["calls"] += 1
        state["t"] += fast_s if state["calls"] <= fast_calls else slow_s
        return state["t"]

    return SimpleNamespace(perf_counter=perf_counter)


def test_the_time_budget_is_a_hard_cap_when_the_machine_slows_down(tmp_path, monkeypatch):
    """The step count is fitted to the budget at the early pace (50 steps of 2 s); once the anneal has begun (from
    step 36) each clock reading takes ten times longer.  The run must still end inside the budget, plus the step
    that spends it: a trainer that stops re-fitting at the anneal runs all 50 steps, about 300 s."""
    monkeypatch.setattr(trainer_mod, "time", _slowing_clock(80, 1.0, 10.0))
    result = train(_config(tmp_path / "run", epochs=40, time_budget_s=100.0))
    rows = read_log(tmp_path / "run" / "log.csv")
    assert len(rows) == result.steps
    # past the budget only by the readings that find it spent (the epoch's start and the step: 10 s each on this
    # clock), the checkpoint's re-fit and the final reading
    assert result.seconds <= 100.0 + 4 * 10.0, result.seconds
    assert 36 < result.steps < 50, result.steps
    assert load_checkpoint(tmp_path / "run" / "model.pt").extra["steps"] == result.steps


def test_a_run_on_time_keeps_its_fitted_schedule_and_anneals_to_the_end(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(trainer_mod, "time", _slowing_clock(10 ** 6, 1.0, 1.0))
    with caplog.at_level("INFO", logger="lapose"):
        result = train(_config(tmp_path / "run", epochs=40, time_budget_s=61.0))
    rows = read_log(tmp_path / "run" / "log.csv")
    assert result.steps == len(rows) < 80 and result.seconds <= 61.0 + 4.0
    assert "stopping" not in caplog.text                            # it ended by its schedule, not by the cap
    assert rows[-1]["lr"] < 0.1 * max(r["lr"] for r in rows)       # the anneal ran to its end


def _kill_after_first_epoch(monkeypatch):
    """Make the next run die (KeyboardInterrupt) right after its first epoch's checkpoint."""
    real_save = trainer_mod.atomic_torch_save
    calls = {"n": 0}

    def save_then_die(obj, path):
        real_save(obj, path)
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyboardInterrupt("simulated kill after epoch 1")

    monkeypatch.setattr(trainer_mod, "atomic_torch_save", save_then_die)
    return real_save


def test_resume_after_kill_reproduces_the_uninterrupted_run(tmp_path, monkeypatch):
    ref = train(_config(tmp_path / "ref"))
    ref_state = load_checkpoint(ref.final).model.state_dict()

    _kill_after_first_epoch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path / "killed"))
    assert not (tmp_path / "killed" / "model.pt").exists()
    with pytest.raises(FileExistsError, match="--resume"):
        train(_config(tmp_path / "killed"))
    resumed = train(_config(tmp_path / "killed", resume=True))
    assert resumed.steps == ref.steps
    state = load_checkpoint(resumed.final).model.state_dict()
    for key, value in ref_state.items():
        assert torch.allclose(value.float(), state[key].float(), atol=1e-6), key
    rows = read_log(tmp_path / "killed" / "log.csv")
    assert [int(r["step"]) for r in rows] == list(range(ref.steps))


def test_init_starts_from_the_given_weights(tmp_path):
    base = train(_config(tmp_path / "base", epochs=1))
    loaded = load_checkpoint(base.final).model
    fine = train(_config(tmp_path / "fine", epochs=1, init=base.final, seed=5))
    # First batch of the fine-tuning run, rebuilt the same way the trainer builds it.
    run = trainer_mod._Run(_config(tmp_path / "probe", seed=5), loaded, trainer_mod.SampleConfig.for_model(
        loaded.config, train=True), trainer_mod.pose_losses, trainer_mod.LOSS_TERMS, "pose")
    first_batch = next(iter(run.loader(0)))
    expected = evaluate_loss(loaded, first_batch)
    assert fine.init_losses["total"] == pytest.approx(expected["total"], rel=1e-5)
    scratch = evaluate_loss(trainer_mod.build_training_model(_config(tmp_path / "x", seed=5)), first_batch)
    assert abs(scratch["total"] - expected["total"]) > 1e-3


def test_init_with_another_architecture_is_refused(tmp_path):
    from lapose.model.checkpoint import write_random_checkpoint

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    with pytest.raises(ValueError, match="another architecture"):
        train(_config(tmp_path / "run", init=ckpt, ablation="E"))


def test_bf16_training_runs_resumes_identically_and_keeps_losses_fp32(tmp_path, monkeypatch):
    ref = train(_config(tmp_path / "ref", precision="bf16"))
    assert np.isfinite(ref.last_losses["total"])
    real_save = _kill_after_first_epoch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path / "killed", precision="bf16"))
    monkeypatch.setattr(trainer_mod, "atomic_torch_save", real_save)
    resumed = train(_config(tmp_path / "killed", precision="bf16", resume=True))
    ref_state = load_checkpoint(ref.final).model.state_dict()
    state = load_checkpoint(resumed.final).model.state_dict()
    for key, value in ref_state.items():
        assert torch.equal(value, state[key]), key
        assert value.dtype == torch.float32 or not value.is_floating_point()   # master weights stay fp32
    with pytest.raises(ValueError, match="precision must be one of"):
        train(_config(tmp_path / "bad", precision="fp16"))


def test_pose_losses_are_fp32_under_bf16():
    from lapose.data.dataset import NocsInstanceDataset, SampleConfig, collate
    from lapose.model.network import build_model

    model = build_model("tiny", announce=False).train()
    ds = NocsInstanceDataset([SourceSpec(str(FIXTURE))], SampleConfig.for_model(model.config), seed=0)
    batch = collate([ds[i] for i in range(4)])
    terms = trainer_mod.pose_losses(model, batch, "bf16")
    assert all(v.dtype == torch.float32 for v in terms.values())
    fp32 = trainer_mod.pose_losses(model, batch, "fp32")
    # bf16 keeps ~3 significant digits in the network; the losses agree to a few per cent.
    assert float(terms["total"].detach()) == pytest.approx(float(fp32["total"].detach()), rel=0.05)


def test_coord_weight_scales_the_nocs_terms_in_the_total():
    from lapose.data.dataset import NocsInstanceDataset, SampleConfig, collate
    from lapose.losses import LossWeights
    from lapose.model.network import build_model

    model = build_model("tiny", announce=False).eval()
    ds = NocsInstanceDataset([SourceSpec(str(FIXTURE))], SampleConfig.for_model(model.config), seed=0)
    batch = collate([ds[i] for i in range(4)])
    with torch.no_grad():
        paper = trainer_mod.pose_losses(model, batch, "fp32")
        heavy = trainer_mod.pose_losses(model, batch, "fp32", LossWeights(coord=1.0))
    nocs = sum(float(paper[k]) for k in ("coord_conv", "coord_dino"))
    assert float(paper["total"]) - float(paper["rotation"] + paper["translation"] + paper["size"]
                                          + paper["point_matching"]) == pytest.approx(0.1 * nocs, rel=1e-5)
    assert float(heavy["total"]) - float(paper["total"]) == pytest.approx(0.9 * nocs, rel=1e-5)
    with pytest.raises(ValueError, match="--coord-weight"):
        _config("unused", loss=LossWeights(coord=float("inf")))


@pytest.mark.slow
def test_persistent_workers_give_the_same_samples_as_fresh_workers(tmp_path):
    # The epoch travels with each index (EpochTaggedSampler), so a worker kept alive across epochs
    # builds every epoch's own augmentation: the same run as with re-spawned workers.
    runs = {}
    for name, persistent in (("fresh", False), ("kept", True)):
        runs[name] = train(_config(tmp_path / name, epochs=3, workers=1, persistent_workers=persistent))
    a = load_checkpoint(runs["fresh"].final).model.state_dict()
    b = load_checkpoint(runs["kept"].final).model.state_dict()
    for key, value in a.items():
        assert torch.equal(value, b[key]), key
    la, lb = read_log(tmp_path / "fresh" / "log.csv"), read_log(tmp_path / "kept" / "log.csv")
    assert [r["total"] for r in la] == [r["total"] for r in lb]


def test_new_size_head_partial_init_snapshots_and_fine_tuning_keeps_the_architecture(tmp_path):
    from lapose.model.checkpoint import write_random_checkpoint

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    with pytest.raises(ValueError, match="another architecture"):
        train(_config(tmp_path / "strict", init=ckpt, size_head="geometry"))
    geom = train(_config(tmp_path / "geom", init=ckpt, init_partial=True, size_head="geometry", snapshot_every=1))
    snapshots = sorted((tmp_path / "geom" / "snapshots").glob("step_*.pt"))
    assert [p.name for p in snapshots] == ["step_0000002.pt", "step_0000004.pt"]
    last = load_checkpoint(snapshots[-1]).model.state_dict()
    final = load_checkpoint(geom.final)
    assert final.config.size_head_features == "geometry"
    assert all(torch.equal(v, last[k]) for k, v in final.model.state_dict().items())
    # Fine-tuning the new model with the plain preset name keeps its size head (no --size-head needed).
    again = train(_config(tmp_path / "again", init=geom.final, epochs=1))
    assert load_checkpoint(again.final).config.size_head_features == "geometry"


def test_train_only_updates_the_named_module_and_freezes_the_rest(tmp_path):
    from lapose.model.checkpoint import write_random_checkpoint

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt", "tiny")
    before = load_checkpoint(ckpt).model.state_dict()
    result = train(_config(tmp_path / "head", init=ckpt, init_partial=True, size_head="geometry",
                           train_only=("size_head",)))
    after = load_checkpoint(result.final).model.state_dict()
    changed = {k for k in after if not k.startswith("size_head.") and not torch.equal(after[k], before[k])}
    assert changed == set() and any(not torch.equal(v, torch.zeros_like(v))
                                    for k, v in after.items() if k.startswith("size_head.fc2"))
    with pytest.raises(ValueError, match="no module 'size_heads'.*size_head"):
        train(_config(tmp_path / "bad", train_only=("size_heads",)))


def test_a_calibrated_init_is_dropped_unless_kept(tmp_path, caplog):
    """Depth calibration of an --init checkpoint: not carried by default (warned), carried with
    keep_depth_calibration; keeping needs an init."""
    from lapose.model.calibration import DepthCalibration
    from lapose.model.checkpoint import save_checkpoint

    base = train(_config(tmp_path / "base", epochs=1))
    cal = DepthCalibration(((0.9,),) + ((1.0,),) * 5, ((),) * 6, (40,) + (0,) * 5, "unit test")
    calibrated = tmp_path / "calibrated.pt"
    loaded = load_checkpoint(base.final)
    save_checkpoint(calibrated, loaded.model, depth_calibration=cal)
    with caplog.at_level("WARNING", logger="lapose.training"):
        dropped = train(_config(tmp_path / "dropped", epochs=1, init=str(calibrated)))
    assert load_checkpoint(dropped.final).depth_calibration is None
    assert "is depth-calibrated" in caplog.text and "--keep-depth-calibration" in caplog.text
    kept = train(_config(tmp_path / "kept", epochs=1, init=str(calibrated), keep_depth_calibration=True))
    assert load_checkpoint(kept.final).depth_calibration == cal
    with pytest.raises(ValueError, match="needs init"):
        _config(tmp_path / "x", keep_depth_calibration=True)


def test_a_fine_tune_keeps_the_loss_weights_its_init_was_trained_with(tmp_path):
    """loss=None: the init's recorded weights (a fine-tune continues the base's objective); given: those;
    no init, or an init that recorded none: the paper's 0.1."""
    from lapose.losses import LossWeights
    from lapose.model.checkpoint import read_checkpoint_extra, save_checkpoint

    base = train(_config(tmp_path / "base", epochs=1, loss=LossWeights(coord=1.0)))
    assert read_checkpoint_extra(base.final)["train_config"]["loss"]["coord"] == 1.0

    def recorded(run):
        return json.loads((Path(run.out) / "train_config.json").read_text())["loss"]["coord"]

    assert recorded(train(_config(tmp_path / "inherit", epochs=1, init=base.final))) == 1.0
    assert recorded(train(_config(tmp_path / "override", epochs=1, init=base.final,
                                  loss=LossWeights(coord=0.3)))) == 0.3
    assert recorded(train(_config(tmp_path / "scratch", epochs=1))) == 0.1
    bare = tmp_path / "bare.pt"
    save_checkpoint(bare, load_checkpoint(base.final).model)  # no provenance recorded
    assert recorded(train(_config(tmp_path / "bare", epochs=1, init=str(bare)))) == 0.1


def _drift(ckpt_a, ckpt_b) -> float:
    a, b = load_checkpoint(ckpt_a).model.state_dict(), load_checkpoint(ckpt_b).model.state_dict()
    return sum(float(((b[k].float() - a[k].float()) ** 2).sum()) for k in a
               if a[k].dtype.is_floating_point and "running" not in k)


def test_the_anchor_keeps_a_fine_tune_near_its_init_and_resumes_identically(tmp_path, monkeypatch):
    """anchor_weight (L2-SP): the anchored fine-tune moves less from init than the free one, logs its
    penalty, and a killed anchored run resumes to the uninterrupted weights (the anchor stays init's)."""
    base = train(_config(tmp_path / "base", epochs=1))
    free = train(_config(tmp_path / "free", init=base.final, seed=3, epochs=5))
    anchored = train(_config(tmp_path / "anchored", init=base.final, seed=3, epochs=5, anchor_weight=1e4))
    assert _drift(base.final, anchored.final) < 0.5 * _drift(base.final, free.final)
    rows = read_log(tmp_path / "anchored" / "log.csv")
    assert rows[0]["anchor"] == 0.0 and rows[-1]["anchor"] > 0.0
    assert "anchor" not in read_log(tmp_path / "free" / "log.csv")[0]

    _kill_after_first_epoch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path / "killed", init=base.final, seed=3, epochs=5, anchor_weight=1e4))
    monkeypatch.undo()
    resumed = train(_config(tmp_path / "killed", init=base.final, seed=3, epochs=5, anchor_weight=1e4, resume=True))
    ref, again = load_checkpoint(anchored.final).model.state_dict(), load_checkpoint(resumed.final).model.state_dict()
    for key, value in ref.items():
        assert torch.allclose(value.float(), again[key].float(), atol=1e-6), key


@pytest.mark.parametrize("changes, message", [
    (dict(anchor_weight=-1.0), "finite number >= 0"),
    (dict(anchor_weight=float("nan")), "finite number >= 0"),
    (dict(anchor_weight=1.0), "needs init"),
])
def test_a_bad_anchor_weight_is_refused(tmp_path, changes, message):
    with pytest.raises(ValueError, match=r"anchor_weight \(--anchor-weight\)"):
        _config(tmp_path / "x", **changes)
    with pytest.raises(ValueError, match=message):
        _config(tmp_path / "x", **changes)


def _float_state(path) -> dict:
    return {k: v.float() for k, v in load_checkpoint(path).model.state_dict().items() if v.dtype.is_floating_point}


def test_ema_writes_the_weight_average_and_leaves_the_training_unchanged(tmp_path):
    """ema_decay β: model.pt is β·θ1 + (1 − β)·θ2 after two steps (the average starts at the weights
    after step 1), while the trained weights in last.pt are those of the same run without it."""
    one = train(_config(tmp_path / "one", epochs=1, max_steps=1))          # θ1: the same first step
    free = train(_config(tmp_path / "free", epochs=1))                     # θ2 (2 steps of 4)
    ema = train(_config(tmp_path / "ema", epochs=1, ema_decay=0.25))
    assert free.steps == ema.steps == 2
    theta1, theta2, averaged = _float_state(one.final), _float_state(free.final), _float_state(ema.final)
    moved = [k for k in theta1 if "running" not in k and not torch.allclose(theta1[k], theta2[k], atol=1e-7)]
    assert moved                                                           # the second step changed weights
    for key in theta1:
        assert torch.allclose(averaged[key], 0.25 * theta1[key] + 0.75 * theta2[key], atol=1e-6), key
    trained = torch.load(tmp_path / "ema" / "last.pt", map_location="cpu", weights_only=True)["model"]
    for key, value in theta2.items():
        assert torch.allclose(trained[key].float(), value, atol=1e-6), key
    assert json.loads((tmp_path / "ema" / "train_config.json").read_text())["ema_decay"] == 0.25


def test_an_ema_run_resumes_identically_and_refuses_another_setting(tmp_path, monkeypatch):
    ref = train(_config(tmp_path / "ref", epochs=3, ema_decay=0.6))
    _kill_after_first_epoch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path / "killed", epochs=3, ema_decay=0.6))
    monkeypatch.undo()
    for other, said in ((None, "without --ema-decay"), (0.9, "with --ema-decay 0.9")):
        with pytest.raises(ValueError, match=f"written with --ema-decay 0.6; this run asks {said}"):
            train(_config(tmp_path / "killed", epochs=3, ema_decay=other, resume=True))
    resumed = train(_config(tmp_path / "killed", epochs=3, ema_decay=0.6, resume=True))
    expected, again = _float_state(ref.final), _float_state(resumed.final)
    for key, value in expected.items():
        assert torch.allclose(value, again[key], atol=1e-6), key


@pytest.mark.parametrize("decay", [0, 1, 1.5, -0.1, float("nan")])
def test_a_bad_ema_decay_is_refused(tmp_path, decay):
    with pytest.raises(ValueError, match=r"ema_decay \(--ema-decay\) must be a number between 0 and 1"):
        _config(tmp_path / "x", ema_decay=decay)
