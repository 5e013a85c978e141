"""``lapose run --fuse``: fused world poses on a real SfM, resume, and every fallback path."""
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipeline.cli.main import main
from lapose.formats import nocs_dataset as nd
from lapose.formats.poses import read_poses, validate_with_jsonschema
from lapose.formats.world import read_world, validate_with_jsonschema as validate_world
from lapose.geometry import axis_angle_to_matrix, geodesic_angle_deg
from pipeline.run.runner import RunConfig, run_pipeline

SAMPLE = Path(__file__).resolve().parents[3] / "examples" / "sample_sequence"
SUBSET = list(range(0, 24, 3))   # 8 of the sample's 24 frames: SfM in a few seconds


def _args(seq, out, ckpt, *extra):
    return ["run", str(seq["frames"]), "--out", str(out), "--ckpt", ckpt, "--detections", str(seq["detections"]),
            "--progress", "none", "--threads", "1", "--no-overlays", "--no-video", *extra]


def _fallback(out, capsys):
    printed = capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    frames = read_poses(out / "poses.jsonl")
    assert frames and all(i.source == "model" for f in frames for i in f.instances)
    assert not (out / "world.json").exists()
    return printed, manifest["fusion"]


def test_sfm_failure_keeps_per_frame_poses(tmp_path, tiny_checkpoint, capsys, make_seq):
    seq = make_seq(tmp_path, frames=8)   # flat coloured boxes: nothing for SIFT to match
    out = tmp_path / "out"
    assert main(_args(seq, out, tiny_checkpoint, "--fuse", "on")) == 0
    printed, report = _fallback(out, capsys)
    assert not report["used"] and "no usable camera path" in report["reason"]
    assert "fusion: off (structure from motion gave no usable camera path" in printed


def test_blank_frames_are_reported_as_featureless(tmp_path, tiny_checkpoint, capsys, make_seq):
    seq = make_seq(tmp_path, frames=8)
    for k, path in enumerate(sorted(seq["frames"].glob("frame_*.png"))):
        cv2.imwrite(str(path), np.full((120, 160, 3), 60 + 10 * k, np.uint8))   # distinct, but a blank wall
    out = tmp_path / "out"
    assert main(_args(seq, out, tiny_checkpoint, "--fuse", "on")) == 0
    _, report = _fallback(out, capsys)
    assert any("fewer than" in m and "features" in m for m in report["messages"]), report
    assert set(report["frame_status"].values()) == {"few features (0)"}


def test_single_image_and_auto_on_short_sequences(tmp_path, tiny_checkpoint, capsys, make_seq):
    one = make_seq(tmp_path / "one", frames=1)
    assert main(_args(one, tmp_path / "out1", tiny_checkpoint, "--fuse", "on")) == 0
    printed, report = _fallback(tmp_path / "out1", capsys)
    assert "1 frame: fusion needs a sequence" in printed
    six = make_seq(tmp_path / "six", frames=6)
    assert main(_args(six, tmp_path / "out6", tiny_checkpoint)) == 0   # --fuse auto: no SfM below 8 frames
    printed, report = _fallback(tmp_path / "out6", capsys)
    assert report["reason"] == "--fuse auto: 6 frame(s) < 8" and "sfm" not in report


def test_repeated_frames_are_not_a_sequence(tmp_path, tiny_checkpoint, capsys, make_seq):
    seq = make_seq(tmp_path, frames=8)
    still = cv2.resize(cv2.imread(str(SAMPLE / "frames" / "000000.jpg")), (160, 120))
    for path in seq["frames"].glob("frame_*.png"):
        cv2.imwrite(str(path), still)
    out = tmp_path / "out"
    assert main(_args(seq, out, tiny_checkpoint, "--fuse", "on")) == 0
    _, report = _fallback(out, capsys)
    assert "7 frame(s) repeat the frame before them" in report["messages"][0]
    assert any("only 1 distinct frame" in m for m in report["messages"])


def test_bad_fuse_mode_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="--fuse must be one of auto, on, off"):
        run_pipeline(RunConfig(input=str(SAMPLE), out=str(tmp_path / "out"), gt_masks=True, fuse="yes"))
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ a real SfM on 8 sample frames
def _sample_subset(root: Path) -> Path:
    seq = root / "seq"
    (seq / "frames").mkdir(parents=True)
    (seq / "nocs").mkdir()
    shutil.copy(SAMPLE / "camera.json", seq / "camera.json")
    for k in SUBSET:
        name = f"{k:06d}"
        shutil.copy(SAMPLE / "frames" / f"{name}.jpg", seq / "frames" / f"{name}.jpg")
        for src in (SAMPLE / "nocs").glob(f"{name}_*"):
            if src.name.endswith(("_mask.png", "_meta.txt", "_label.pkl")):
                shutil.copy(src, seq / "nocs" / src.name)
    return seq


class NoisyTruth:
    """An estimator that returns the sample's ground truth with known per-frame noise (10° rotation,
    8 % depth, 10 % scale), and σ² 1."""

    model_id, version = "noisy-truth", "test"

    def __init__(self, seq: Path, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.labels = {}
        for k in SUBSET:
            rgb = cv2.cvtColor(cv2.imread(str(seq / "frames" / f"{k:06d}.jpg")), cv2.COLOR_BGR2RGB)
            self.labels[rgb[::16, ::16].tobytes()] = nd.read_label(str(seq / "nocs" / f"{k:06d}_label.pkl"))

    def predict(self, frames):
        out = []
        for rgb, _intr, dets in frames:
            label = self.labels[rgb[::16, ::16].tobytes()]
            results = []
            for det in dets:
                j = list(label["class_ids"]).index(det.class_id)
                R = np.asarray(label["rotations"][j]) @ axis_angle_to_matrix(self.rng.normal(0, 0.1, 3))
                d_gt = float(label["scales"][j])
                t_norm = np.asarray(label["translations"][j]) / d_gt * (1 + self.rng.normal(0, 0.08))
                s_norm = np.asarray(label["size"][j]) / np.linalg.norm(label["size"][j])
                d = d_gt * (1 + self.rng.normal(0, 0.1))
                results.append(SimpleNamespace(R=R, t_norm=t_norm, s_norm=s_norm, d=d, uncertainty={"conv": 1.0}))
            out.append(results)
        return out


@pytest.mark.slow
@pytest.mark.skipif(not SAMPLE.is_dir(), reason="bundled sample missing")
def test_fusion_on_the_sample_gives_one_world_pose_per_object(tmp_path, caplog):
    seq = _sample_subset(tmp_path)
    out = tmp_path / "out"
    cfg = RunConfig(input=str(seq), out=str(out), gt_masks=True, checkpoint=__file__, overlays=False,
                    video=False, progress="none")
    summary = run_pipeline(cfg, estimator=NoisyTruth(seq))
    assert not summary.failed and summary.fusion["used"], summary.fusion
    world = read_world(out / "world.json")
    validate_world(json.loads((out / "world.json").read_text()))
    assert world.sfm["registered"] == len(SUBSET) and world.scale_source == "scale_net"
    assert len(world.objects) == 4
    truth = json.loads((SAMPLE / "sequence.json").read_text())
    frames = read_poses(out / "poses.jsonl")
    for line in (out / "poses.jsonl").read_text().splitlines():
        validate_with_jsonschema(json.loads(line))
    fused_rot, frame_rot = [], []
    for fp in frames:
        T_true_wc = np.asarray(truth["T_world_cam"][SUBSET[fp.frame]])   # frame = index in the subset
        for inst in fp.instances:
            assert inst.source == "fused" and set(inst.extra["per_frame"]) == {"R", "t_norm", "s_norm", "d"}
            # the fused pose is the world pose seen from this frame: the same object in every frame
            R_w, t_w = world.object_in_camera(inst.track_id, fp.frame)
            np.testing.assert_allclose(inst.R, R_w, atol=1e-9)
            np.testing.assert_allclose(inst.t, t_w, atol=1e-9)
            gt = next(o for o in truth["objects"] if o["category"] == inst.category)
            R_gt = np.linalg.inv(T_true_wc)[:3, :3] @ np.asarray(gt["T_world_obj"])[:3, :3]
            fused_rot.append(float(geodesic_angle_deg(inst.R, R_gt)))
            frame_rot.append(float(geodesic_angle_deg(np.asarray(inst.extra["per_frame"]["R"]), R_gt)))
    # full rotation angles (the noise is applied to every axis; the sample's GT rotations are exact)
    assert np.median(fused_rot) < 0.5 * np.median(frame_rot), (np.median(fused_rot), np.median(frame_rot))

    # resume after a "kill" in the post stage: the finished SfM is reused, outputs are the same
    before = json.loads((out / "world.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["status"] = "running"
    (out / "manifest.json").write_text(json.dumps(manifest))
    again = run_pipeline(RunConfig(**{**cfg.__dict__, "resume": True}), estimator=NoisyTruth(seq))
    assert again.fusion["sfm_reused"] and json.loads((out / "world.json").read_text()) == before

    # --fuse off on the same run: per-frame poses again and no stale world.json
    off = run_pipeline(RunConfig(**{**cfg.__dict__, "resume": True, "fuse": "off"}), estimator=NoisyTruth(seq))
    assert not off.fusion["used"] and not (out / "world.json").exists()
    assert all(i.source == "model" for f in read_poses(out / "poses.jsonl") for i in f.instances)


@pytest.mark.slow
@pytest.mark.skipif(not SAMPLE.is_dir(), reason="bundled sample missing")
def test_video_frames_are_decoded_for_the_sfm(tmp_path):
    from pipeline.run.inputs import FrameReader, list_frames
    from pipeline.run.sfm import solve_camera_path

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    for k in SUBSET:
        frame = cv2.imread(str(SAMPLE / "frames" / f"{k:06d}.jpg"))
        writer.write(frame)
        if k == 9:
            writer.write(frame)   # a stutter: the same picture twice
    writer.release()
    refs = list_frames(str(video))
    assert len(refs) == len(SUBSET) + 1
    K = np.asarray(json.loads((SAMPLE / "camera.json").read_text())["K"])
    with FrameReader() as reader:
        result = solve_camera_path([(r.index, (lambda r=r: reader.read(r))) for r in refs], K, tmp_path / "sfm")
    assert result.ok and result.stats["distinct_frames"] == len(SUBSET)
    assert result.frame_status[4] == "repeat of frame 3" and np.allclose(result.cameras[4], result.cameras[3])
    assert len(result.cameras) == len(refs)
    assert not (tmp_path / "sfm" / "images").exists()   # COLMAP's inputs are not kept


def test_sfm_clears_only_its_own_scratch_files(tmp_path):
    from pipeline.run.sfm import RESULT_NAME, SCRATCH_NAMES, solve_camera_path

    work = tmp_path / "sfm"
    work.mkdir()
    (work / "notes.txt").write_text("a user's file")
    (work / "images").mkdir()                      # an earlier attempt's scratch
    (work / "images" / "old.png").write_bytes(b"x")
    blank = np.full((48, 64, 3), 128, np.uint8)
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    result = solve_camera_path([(i, (lambda: blank.copy())) for i in range(3)], K, work)
    assert not result.ok
    assert (work / "notes.txt").read_text() == "a user's file"
    assert (work / RESULT_NAME).is_file()
    assert not any((work / name).exists() for name in SCRATCH_NAMES)
