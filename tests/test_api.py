"""pipeline.api: each facade call delegates to the module that owns the work."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import api

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "examples" / "sample_sequence"


def test_import_is_light():
    code = ("import sys, pipeline.api; heavy = [m for m in ('torch', 'bpy', 'cv2', 'timm', 'pipeline.synth.render') "
            "if m in sys.modules]; print(','.join(heavy))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert proc.stdout.strip() == ""


def test_poses_round_trip(tmp_path):
    frames = api.read_poses(SAMPLE / "poses_gt.jsonl")
    assert len(frames) == 24
    path = api.write_poses(tmp_path / "poses.jsonl", frames)
    again = api.read_poses(path)
    assert [f.to_json() for f in again] == [f.to_json() for f in frames]
    with pytest.raises(FileExistsError):
        api.write_poses(path, frames, overwrite=False)


def test_read_camera():
    intr = api.read_camera(SAMPLE)
    assert (intr.width, intr.height) == (640, 480)
    assert intr.fx == pytest.approx(591.0125)


def _records_from_gt(frames, noise_t: float = 0.0):
    from lapose.categories import category
    from lapose.formats.nocs_results import make_record

    records = []
    for frame in frames:
        ids = [category(i.category).class_id for i in frame.instances]
        RTs = []
        for inst in frame.instances:
            RT = np.eye(4)
            RT[:3, :3], RT[:3, 3] = inst.d * np.asarray(inst.R), np.asarray(inst.t)
            RTs.append(RT)
        RTs = np.array(RTs)
        pred = RTs.copy()
        pred[:, 2, 3] += noise_t
        scales = [i.s_norm for i in frame.instances]
        records.append(make_record(gt_class_ids=ids, gt_RTs=RTs, gt_scales=scales, pred_class_ids=ids,
                                   pred_scores=np.ones(len(ids)), pred_RTs=pred, pred_scales=scales))
    return records


def test_evaluate_perfect_is_100_and_written(tmp_path):
    records = _records_from_gt(api.read_poses(SAMPLE / "poses_gt.jsonl")[:3])
    metrics = api.evaluate_results(records, legacy=False)
    present = [m for m in metrics["abs"]["per_class"].values() if m["IoU50"] is not None]
    assert present and all(m["IoU50"] == pytest.approx(100.0) and m["5deg5cm"] == pytest.approx(100.0)
                           for m in present)
    assert metrics["norm"]["mAP"]["5deg0.2d"] is None or metrics["norm"]["mAP"]["5deg0.2d"] > 0
    # 8 cm along z: not within 5 cm, within 10 cm.
    shifted = api.evaluate_results(_records_from_gt(api.read_poses(SAMPLE / "poses_gt.jsonl")[:3], 0.08),
                                   out=tmp_path, legacy=False)
    written = json.loads((tmp_path / "metrics.json").read_text())
    camera = written["abs"]["per_class"]["camera"]
    assert camera["5deg5cm"] == pytest.approx(0.0) and camera["10deg10cm"] == pytest.approx(100.0)
    assert written["abs"]["mAP"]["10cm"] == pytest.approx(shifted["abs"]["mAP"]["10cm"])


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from lapose.model.checkpoint import write_random_checkpoint

    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", "tiny", seed=1)


def test_estimate_poses_structure(tiny_ckpt):
    import torch

    from lapose.geometry.camera import Intrinsics
    from lapose.model.inference import Detection, PoseEstimator

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the shared 2-core machine: avoid oversubscription, restored below
    try:
        _check_estimate_poses(api.load_estimator(tiny_ckpt, device="cpu"), Intrinsics, Detection, PoseEstimator)
    finally:
        torch.set_num_threads(threads)


def _check_estimate_poses(est, Intrinsics, Detection, PoseEstimator):
    assert isinstance(est, PoseEstimator)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[30:80, 40:100] = True
    dets = [Detection(class_id=6, bbox=np.array([30, 40, 80, 100]), mask=mask, score=0.9),
            {"class_id": 1, "bbox": [30, 40, 80, 100], "mask": mask, "score": 0.5}]
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    results = api.estimate_poses(rgb, K, dets, est)
    assert len(results) == 2
    as_objects = [dets[0], Detection(1, np.array([30, 40, 80, 100]), mask, 0.5)]
    direct = est.predict([(rgb, Intrinsics.from_K(K, 160, 120), as_objects)])[0]
    for res, ref in zip(results, direct):
        assert res.R.shape == (3, 3) and res.t.shape == (3,) and res.size.shape == (3,)
        assert np.allclose(res.R @ res.R.T, np.eye(3), atol=1e-4)
        assert np.allclose(res.t, ref.t) and np.allclose(res.R, ref.R)
    with pytest.raises(ValueError, match="3x3"):
        api.estimate_poses(rgb, np.eye(4), dets, est)


def test_load_estimator_errors(tmp_path):
    from pipeline.run.models import DEFAULT_POSE_CHECKPOINTS

    if not any(p.is_file() for p in DEFAULT_POSE_CHECKPOINTS):
        with pytest.raises(ValueError, match="no pose checkpoint given and no bundled one"):
            api.load_estimator()
    else:  # the bundled model comes with its bundled scale net, as in `lapose run`
        from pipeline.run.models import DEFAULT_SCALE_CHECKPOINTS

        if any(p.is_file() for p in DEFAULT_SCALE_CHECKPOINTS):
            assert api.load_estimator().scale_net is not None
    with pytest.raises(FileNotFoundError):
        api.load_estimator(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot use pose checkpoint"):
        api.load_estimator(bad)


def test_run_sequence_options(tmp_path, tiny_ckpt):
    with pytest.raises(ValueError, match="unknown option"):
        api.run_sequence(SAMPLE, tmp_path / "run", gtmasks=True)
    # The CLI's own validation runs: two detection sources at once is refused before any output.
    with pytest.raises(ValueError, match="only one of"):
        api.run_sequence(SAMPLE, tmp_path / "run", ckpt=tiny_ckpt, gt_masks=True, detections="x.json")
    assert not (tmp_path / "run").exists()


def test_run_batch_options_and_names(tmp_path, tiny_ckpt):
    with pytest.raises(ValueError, match="unknown option"):
        api.run_batch([SAMPLE], tmp_path / "out", worker=2)
    with pytest.raises(ValueError, match="duplicate sequence names: 'sample_sequence'"):
        api.run_batch([SAMPLE, ("sample_sequence", SAMPLE)], tmp_path / "out", ckpt=tiny_ckpt, gt_masks=True)
    assert not (tmp_path / "out").exists()


def test_run_sequence_two_frames(tmp_path, tiny_ckpt):
    import shutil

    seq = tmp_path / "seq"
    (seq / "frames").mkdir(parents=True)
    (seq / "nocs").mkdir()
    shutil.copy(SAMPLE / "camera.json", seq)
    for i in range(2):
        shutil.copy(SAMPLE / "frames" / f"{i:06d}.jpg", seq / "frames")
        for f in (SAMPLE / "nocs").glob(f"{i:06d}_*"):
            shutil.copy(f, seq / "nocs")
    summary = api.run_sequence(seq, tmp_path / "run", ckpt=tiny_ckpt, gt_masks=True, no_overlays=True,
                               progress="none")
    assert summary.done == 2 and not summary.failed
    frames = api.read_poses(tmp_path / "run" / "poses.jsonl")
    assert len(frames) == 2 and len(frames[0].instances) == 4


def _cli_config(monkeypatch, module, function, argv, result):
    import pipeline.cli.main

    captured = {}

    def fake(config, *a, **k):
        captured["config"] = config
        return result

    monkeypatch.setattr(module, function, fake)
    assert pipeline.cli.main.main(argv) == 0
    return captured["config"]


def test_generator_configs_match_cli(monkeypatch, tmp_path, capsys):
    import pipeline.synth.generate as generate_mod
    import pipeline.synth.sequence as sequence_mod

    manifest = {"splits": {"train": {"images_completed": 0, "images_requested": 3, "last_run": {"rendered": 0,
                                                                                              "seconds": 0}}}}
    cli = _cli_config(monkeypatch, generate_mod, "generate",
                      ["data", "generate", "--out", str(tmp_path / "d"), "--images", "3", "--seed", "5",
                       "--objects", "1-3", "--categories", "mug,bowl", "--no-progress"], manifest)
    ours = api.generate_config(tmp_path / "d", 3, seed=5, objects=(1, 3), categories=["mug", "bowl"],
                               progress=False)
    assert ours == cli
    cli = _cli_config(monkeypatch, sequence_mod, "render_sequence",
                      ["data", "sequence", "--out", str(tmp_path / "s"), "--frames", "4", "--seed", "2",
                       "--objects", "3", "--sweep", "40", "--no-progress"], {})
    ours = api.sequence_config(tmp_path / "s", 4, seed=2, objects=3, sweep_deg=40, progress=False)
    assert ours == cli
    capsys.readouterr()
