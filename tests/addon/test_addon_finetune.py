""""Fine-tune on my corrections": refusals before any work, partial-frame export, one fused correction
counting for every frame, the merge that never replaces a human pose, the operator end to end (with a
stand-in `lapose` command), and an interrupted real `lapose train` that leaves the base model intact."""
import hashlib
import json
import os
import stat
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import jsonl, submodule, write_sequence  # noqa: E402
from lapose.formats import nocs_dataset as layout  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import rot_y  # noqa: E402
from test_addon_world import UNREGISTERED, write_fused_run  # noqa: E402

pytestmark = pytest.mark.blender
FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "nocs_tiny"


def _import(path, footage=True):
    assert bpy.ops.import_scene.lapose_poses(filepath=str(path), proxy_shape="MESH", footage=footage) == {"FINISHED"}
    return bpy.context.scene


def _select(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def _correct(scene, track, frame, dx=0.03):
    """What a person does: move the proxy on ``frame`` with the gizmo, then "Key corrected pose"."""
    bio = submodule("blender_io")
    obj = bio.proxies(scene)[track]
    scene.frame_set(frame)
    _select(obj)
    obj.location = (np.array(obj.location) + [dx, 0.0, 0.0]).tolist()
    assert bpy.ops.lapose.key_pose() == {"FINISHED"}
    return obj


def _tree(folder):
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*")) if Path(folder).exists() else []


def test_export_refuses_without_a_reviewed_instance(lp, tmp_path):
    scene = _import(write_sequence(tmp_path / "seq"))
    out = tmp_path / "samples"
    with pytest.raises(RuntimeError, match="no instance is verified or corrected"):
        bpy.ops.lapose.export_training(directory=str(out), partial_frames=True)
    assert not out.exists()
    assert len(scene.lapose.items) > 0 and not any(i.corrected or i.verified for i in scene.lapose.items)


def test_export_refuses_a_corrected_instance_whose_proxy_was_deleted(lp, tmp_path):
    scene = _import(write_sequence(tmp_path / "seq"))
    _correct(scene, 0, 1)
    mug = _correct(scene, 1, 2)
    bpy.data.objects.remove(mug)
    out = tmp_path / "samples"
    with pytest.raises(RuntimeError, match=r"deleted proxies: track 1 \(frames 2\)"):
        bpy.ops.lapose.export_training(directory=str(out), partial_frames=True)
    assert not out.exists()


def test_partial_frames_label_only_the_reviewed_instances(lp, tmp_path):
    scene = _import(write_sequence(tmp_path / "seq"))
    _correct(scene, 1, 2)                     # frame 2 has three instances, one corrected
    scene.lapose.items[submodule("review").find_item(scene, 0, 3)[0]].verified = True
    whole = tmp_path / "whole"
    assert bpy.ops.lapose.export_training(directory=str(whole), sequence="s") == {"FINISHED"}
    assert not (whole / "train_list.txt").exists()     # no frame has all its instances reviewed
    out = tmp_path / "partial"
    assert bpy.ops.lapose.export_training(directory=str(out), sequence="s", partial_frames=True) == {"FINISHED"}
    assert layout.read_list(out / "train_list.txt") == ["train/s/000002", "train/s/000003"]
    label2 = layout.read_label(out / "train" / "s" / "000002_label.pkl")
    assert [int(c) for c in label2["class_ids"]] == [6]        # the corrected mug only
    label3 = layout.read_label(out / "train" / "s" / "000003_label.pkl")
    assert [int(c) for c in label3["class_ids"]] == [1]        # the verified bottle only


def test_one_correction_of_a_fused_object_counts_for_all_its_frames(lp, tmp_path):
    scene = _import(write_fused_run(tmp_path / "run"), footage=False)
    _correct(scene, 1, 0)                     # the fused mug, on frame 0
    review = submodule("review")
    flags = {f: review.find_item(scene, 1, f)[1].corrected for f in range(5)}
    assert flags == {0: True, 1: True, 2: True, 3: False, 4: True}   # frame 3 has no solved camera
    assert not any(review.find_item(scene, 2, f)[1].corrected for f in range(5))   # the bottle untouched
    assert UNREGISTERED == 3


def _rerun_file(path, frames, turn_deg=30.0):
    """A re-run's poses: every instance turned by ``turn_deg`` about y, same boxes, new track ids."""
    out = []
    for rec in frames:
        insts = [P.PoseInstance(i.track_id + 100, i.category, rot_y(turn_deg) @ i.R, i.t_norm, i.s_norm, i.d,
                                score=0.5, bbox=i.bbox, uncertainty={"conv": 0.1}, model=P.ModelInfo("ft", "1"),
                                handle_visible=i.handle_visible) for i in rec.instances]
        out.append(P.FramePoses(rec.frame, rec.image, rec.K, rec.width, rec.height, insts))
    P.write_poses(path, out)
    return out


def test_merge_keeps_every_human_pose_and_replaces_the_rest(lp):
    finetune = submodule("finetune")
    K = np.diag([100.0, 100.0, 1.0])
    a = P.PoseInstance(0, "mug", np.eye(3), [0, 0, 1], [0.5, 0.5, 0.5], 0.2, bbox=[0, 0, 10, 10], corrected=True,
                       source="human")
    b = P.PoseInstance(1, "mug", np.eye(3), [0.1, 0, 1], [0.5, 0.5, 0.5], 0.2, bbox=[20, 20, 30, 30])
    c = P.PoseInstance(2, "can", np.eye(3), [0.2, 0, 1], [0.5, 0.5, 0.5], 0.2, bbox=[40, 40, 50, 50], verified=True)
    d = P.PoseInstance(3, "bowl", np.eye(3), [0.3, 0, 1], [0.5, 0.5, 0.5], 0.2, bbox=[60, 60, 70, 70])
    current = [P.FramePoses(0, "f.png", K, 80, 80, [a, b, c, d])]
    new = lambda track, cat, box: P.PoseInstance(track, cat, rot_y(40), [9, 9, 9], [0.5, 0.5, 0.5], 0.3,  # noqa: E731
                                                 bbox=box, source="model")
    rerun = [P.FramePoses(0, "g.png", K, 80, 80, [new(7, "mug", [0, 0, 10, 10]), new(8, "mug", [21, 21, 30, 30]),
                                                  new(9, "can", [40, 40, 50, 50]), new(10, "bowl", [0, 60, 5, 70])])]
    merged, counts = finetune.merge_rerun(current, rerun)
    out = merged[0].instances
    assert out[0] is a and out[2] is c                                    # human poses: the very same records
    assert out[1].track_id == 1 and np.allclose(out[1].R, rot_y(40)) and out[1].d == 0.3 and not out[1].corrected
    assert out[3] is d                                                     # no overlapping bowl: kept
    assert counts == {"human_kept": 2, "updated": 1, "unmatched_kept": 1, "rerun_unused": 3}
    assert merged[0].image == "f.png"


def _fake_lapose(folder, rerun_poses):
    """An executable standing in for the installed `lapose`: train writes log.csv + model.pt, run copies
    ``rerun_poses`` into --out (and a manifest), each after a short pause."""
    script = folder / "lapose"
    script.write_text(textwrap.dedent(f"""\
        #!{sys.executable}
        import json, os, shutil, sys, time
        args = sys.argv[1:]
        out = args[args.index("--out") + 1]
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(os.path.dirname(out), "calls.jsonl"), "a") as fh:
            fh.write(json.dumps(args) + "\\n")
        if args[0] == "train":
            steps = int(args[args.index("--max-steps") + 1])
            with open(os.path.join(out, "log.csv"), "w") as log:
                log.write("step,total\\n")
                for s in range(steps):
                    log.write(f"{{s}},1.0\\n"); log.flush(); time.sleep(0.05)
            open(os.path.join(out, "model.pt"), "wb").write(b"fine-tuned")
        else:
            shutil.copy({str(rerun_poses)!r}, os.path.join(out, "poses.jsonl"))
            json.dump({{"inputs": [1], "frames": {{"0": {{"status": "done"}}}}}}, open(os.path.join(out, "manifest.json"), "w"))
        """))
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return str(script)


def _run_folder(tmp_path):
    """A sequence as `lapose run` leaves it: poses.jsonl plus its manifest (input, --gt-masks, --fuse off)."""
    poses = write_sequence(tmp_path / "run")
    (tmp_path / "run" / "manifest.json").write_text(json.dumps({
        "format": "lapose-run-manifest", "inference": {"input": str(tmp_path / "run" / "frames"), "gt_masks": True},
        "post": {"fuse": "off", "object_sizes": {}, "track_sizes": {}, "smooth_sigma": 0.0}}))
    return poses


def test_finetune_operator_end_to_end_keeps_human_poses(lp, tmp_path):
    poses = _run_folder(tmp_path)
    scene = _import(poses)
    bio = submodule("blender_io")
    _correct(scene, 0, 1)
    review = submodule("review")
    review.find_item(scene, 2, 3)[1].verified = True
    before_path = tmp_path / "before.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(before_path)) == {"FINISHED"}
    before = {f.frame: f for f in P.read_poses(before_path)}
    rerun = _rerun_file(tmp_path / "rerun_source.jsonl", list(before.values()))
    base = tmp_path / "models" / "base.pt"
    base.parent.mkdir()
    base.write_bytes(b"shipped model")
    prefs = bpy.context.preferences.addons[lp.__name__].preferences
    prefs.lapose_command = _fake_lapose(tmp_path, tmp_path / "rerun_source.jsonl")
    prefs.base_checkpoint = str(base)
    assert bpy.ops.lapose.finetune(steps=5) == {"FINISHED"}
    work = tmp_path / "run" / "finetune" / "001"
    calls = jsonl(work / "calls.jsonl")
    assert [c[0] for c in calls] == ["train", "run"]
    assert calls[0][calls[0].index("--init") + 1] == str(base) and "--gt-masks" in calls[1]
    assert calls[1][calls[1].index("--ckpt") + 1] == str(work / "train" / "model.pt")
    assert base.read_bytes() == b"shipped model"
    assert layout.read_list(work / "samples" / "train_list.txt")        # the corrections were exported
    # Re-imported: human poses exactly as they were, every other instance from the re-run.
    after_path = tmp_path / "after.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(after_path)) == {"FINISHED"}
    new = {f.frame: f for f in rerun}
    n_human = 0
    for rec in P.read_poses(after_path):
        for inst in rec.instances:
            old = before[rec.frame].instance(inst.track_id)
            if old.corrected or old.verified:
                n_human += 1
                np.testing.assert_allclose(inst.R, old.R, atol=1e-5)
                np.testing.assert_allclose(inst.t, old.t, atol=1e-5)
                assert inst.corrected == old.corrected and inst.verified == old.verified
            else:
                ref = new[rec.frame].instance(inst.track_id + 100)
                np.testing.assert_allclose(inst.R, ref.R, atol=1e-5)
                assert inst.model.id == "ft" and not (inst.corrected or inst.verified)
    assert n_human == 2
    assert "done" in scene.lapose.finetune_status
    assert len(bio.proxies(scene)) == 3


def test_self_training_exports_every_instance_as_it_stands_and_mixes_it_in(lp, tmp_path):
    """With a self-training share (the default 2) the fine-tune also gets WORK/pseudo: every instance of every
    frame, the corrected one at its correction and the rest at the model's poses; the mix is
    corrections:pseudo:replay."""
    poses = _run_folder(tmp_path)
    scene = _import(poses)
    _correct(scene, 0, 1)
    before_path = tmp_path / "before.jsonl"
    assert bpy.ops.lapose.export_poses(filepath=str(before_path)) == {"FINISHED"}
    before = P.read_poses(before_path)
    _rerun_file(tmp_path / "rerun_source.jsonl", before)
    base = tmp_path / "models" / "base.pt"
    base.parent.mkdir()
    base.write_bytes(b"shipped model")
    replay = tmp_path / "replay"
    replay.mkdir()
    (replay / "train_list.txt").write_text("train/0000\n")
    prefs = bpy.context.preferences.addons[lp.__name__].preferences
    prefs.lapose_command = _fake_lapose(tmp_path, tmp_path / "rerun_source.jsonl")
    prefs.base_checkpoint = str(base)
    prefs.replay_data = str(replay)
    assert bpy.ops.lapose.finetune(steps=5) == {"FINISHED"}        # self-training is on by default
    work = tmp_path / "run" / "finetune" / "001"
    train = jsonl(work / "calls.jsonl")[0]
    data = [train[i + 1] for i, a in enumerate(train) if a == "--data"]
    assert data == [str(work / "samples"), str(work / "pseudo"), str(replay)]
    assert train[train.index("--mix") + 1] == "1:2:9"
    assert len(layout.read_list(work / "samples" / "train_list.txt")) == 1          # the corrected frame only
    pseudo = layout.read_list(work / "pseudo" / "train_list.txt")
    assert len(pseudo) == len(before)                                                # every frame
    labelled = sum(len(layout.read_label(f"{work / 'pseudo' / prefix}_label.pkl")["instance_ids"]) for prefix in pseudo)
    assert labelled == sum(len(f.instances) for f in before)                         # every instance
    # Off (share 0): no pseudo root, no self-training weight in the mix.
    off = _plan(tmp_path, self_train_weight=0.0, replay_weight=3.0).train_command()
    assert str(tmp_path / "w" / "pseudo") not in off and off[off.index("--mix") + 1] == "1:3"


def test_finetune_refuses_bad_inputs_before_any_work(lp, tmp_path):
    poses = _run_folder(tmp_path)
    scene = _import(poses)
    prefs = bpy.context.preferences.addons[lp.__name__].preferences
    prefs.lapose_command = _fake_lapose(tmp_path, poses)
    with pytest.raises(RuntimeError, match="no instance is verified or corrected"):
        bpy.ops.lapose.finetune(steps=5)
    _correct(scene, 0, 1)
    prefs.base_checkpoint = str(tmp_path / "missing.pt")
    with pytest.raises(RuntimeError, match="base checkpoint .*missing.pt not found"):
        bpy.ops.lapose.finetune(steps=5)
    (tmp_path / "base.pt").write_bytes(b"x")
    prefs.base_checkpoint = str(tmp_path / "base.pt")
    prefs.replay_data = str(tmp_path)
    with pytest.raises(RuntimeError, match="replay data .* has no train_list.txt"):
        bpy.ops.lapose.finetune(steps=5)
    (tmp_path / "run" / "manifest.json").unlink()
    prefs.replay_data = ""
    with pytest.raises(RuntimeError, match="manifest.json not found"):
        bpy.ops.lapose.finetune(steps=5)
    assert not (tmp_path / "run" / "finetune").exists()


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.mark.slow
def test_an_interrupted_finetune_leaves_the_base_model_and_writes_no_model(lp, tmp_path):
    """A real `lapose train --init` (tiny preset) killed after its first steps: the base checkpoint is
    byte-identical, no model.pt (it is only ever written whole, at the end), no temporary file left."""
    from lapose.model.checkpoint import write_random_checkpoint

    finetune = submodule("finetune")
    (tmp_path / "models").mkdir()
    base = Path(write_random_checkpoint(tmp_path / "models" / "lapose_default.pt", "tiny"))
    digest = _sha(base)
    lapose = str(Path(sys.executable).with_name("lapose"))
    plan = finetune.FineTunePlan(lapose=lapose, base_checkpoint=str(base), samples=str(FIXTURE), work=str(tmp_path / "w"),
                                 run_input=str(FIXTURE), camera=str(FIXTURE / "camera.json"), steps=5000, batch_size=2,
                                 preset="tiny", threads=1, self_train_weight=0.0)   # no WORK/pseudo exported here
    job = finetune.FineTuneJob(plan)
    job.start()
    log = Path(plan.train_out) / "log.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and finetune._csv_rows(str(log)) < 2:
        assert job.poll()[0] == "train", job.error
        time.sleep(0.2)
    assert finetune._csv_rows(str(log)) >= 2
    assert 0.0 < job.progress() < 0.8
    job.cancel()
    assert job.stage == "failed" and job.error == "cancelled"
    assert _sha(base) == digest
    assert not Path(plan.model_path).exists()
    # log.csv, the run's config and (after a finished epoch) last.pt, the resume state; nothing half-written.
    leftovers = set(os.listdir(plan.train_out)) - {"log.csv", "train_config.json", "last.pt"}
    assert leftovers == set(), leftovers
    assert os.listdir(base.parent) == ["lapose_default.pt"]


def _plan(tmp_path, **changes):
    finetune = submodule("finetune")
    base = tmp_path / "base.pt"
    base.write_bytes(b"x")
    replay = tmp_path / "replay"
    replay.mkdir(exist_ok=True)
    (replay / "train_list.txt").write_text("train/0000\n")
    fields = dict(lapose="lapose", base_checkpoint=str(base), samples=str(tmp_path / "s"), work=str(tmp_path / "w"),
                  run_input=str(tmp_path / "in"), camera=str(tmp_path / "camera.json"), replay=str(replay))
    return finetune.FineTunePlan(**{**fields, **changes})


def test_the_default_fine_tune_is_the_closed_loops_measured_recipe(lp, tmp_path):
    """Whole network, lr 2e-4, corrections, self-training and replay 1:2:9, a 15-minute budget, the weight average
    (decay 0.998), the base's depth factors not carried over (docs/closed_loop.md); minutes=0: steps only;
    ema_decay=0: last weights."""
    cmd = _plan(tmp_path).train_command()
    option = lambda name: cmd[cmd.index(name) + 1]  # noqa: E731
    assert option("--lr") == "0.0002" and option("--mix") == "1:2:9" and option("--time-budget-min") == "15"
    data = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--data"]
    assert data == [str(tmp_path / "s"), str(tmp_path / "w" / "pseudo"), str(tmp_path / "replay")]
    assert "--train-only" not in cmd and "--keep-depth-calibration" not in cmd
    assert option("--ema-decay") == "0.998"
    assert option("--samples-per-epoch") == "160"      # epochs of 10 batches: the budget is re-fitted often
    assert "--ema-decay" not in _plan(tmp_path, ema_decay=0.0).train_command()
    steps_only = _plan(tmp_path, minutes=0.0, steps=40).train_command()
    assert "--time-budget-min" not in steps_only and steps_only[steps_only.index("--max-steps") + 1] == "40"


@pytest.mark.parametrize("changes, match", [
    (dict(lr=0.0), "learning rate must be a finite number > 0, got 0.0"),
    (dict(ema_decay=1.0), "weight-average decay must be a number >= 0 and < 1 \\(0: off\\), got 1.0"),
    (dict(ema_decay=float("nan")), "weight-average decay must be a number >= 0 and < 1"),
    (dict(ema_decay=-0.1), "weight-average decay must be a number >= 0 and < 1 \\(0: off\\), got -0.1"),
    (dict(lr=float("nan")), "learning rate must be a finite number > 0"),
    (dict(minutes=-1.0), "minutes must be a finite number >= 0"),
    (dict(minutes=float("inf")), "minutes must be a finite number >= 0"),
    (dict(replay_weight=0.0), "replay share must be a finite number > 0"),
    (dict(self_train_weight=-1.0), "self-training share must be a finite number >= 0 \\(0: off\\), got -1.0"),
    (dict(self_train_weight=float("nan")), "self-training share must be a finite number >= 0"),
])
def test_a_fine_tune_plan_refuses_bad_settings(lp, tmp_path, changes, match):
    with pytest.raises(submodule("finetune").FineTuneError, match=match):
        _plan(tmp_path, **changes)
    assert not (tmp_path / "w").exists()
