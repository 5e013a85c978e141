"""Tracking ids, per-track metric scale and symmetry-aware smoothing."""
import numpy as np
import pytest

from lapose.geometry import closest_y_symmetric_rotation, geodesic_angle_deg, rot_x, rot_y, rot_z
from pipeline.run.scale import KnownSize, parse_object_sizes, parse_track_sizes, track_scale
from pipeline.run.smoothing import align_about_y, smooth_track
from pipeline.run.tracking import TrackerConfig, TrackInput, merge_duplicates, track_objects, track_sequence


def _box(x, y, cid=1, w=20, h=20, score=1.0):
    return TrackInput(cid, np.array([y, x, y + h, x + w]), None, score)


def test_tracks_follow_moving_objects_and_categories():
    frames = [[_box(10 + 3 * i, 10), _box(60 - 3 * i, 10, cid=6)] for i in range(6)]
    frames[3] = list(reversed(frames[3]))  # detection order must not matter
    ids = track_sequence(frames)
    assert [sorted(f) for f in ids] == [[1, 2]] * 6
    assert ids[0] == [1, 2] and ids[3] == [2, 1]


def test_same_category_objects_crossing_keep_ids_by_overlap():
    frames = [[_box(10 + 2 * i, 10), _box(60, 10 + 2 * i)] for i in range(5)]
    ids = track_sequence(frames)
    assert all(f == [1, 2] for f in ids)


def test_gap_then_new_object():
    cfg = TrackerConfig(min_iou=0.3, max_gap=2)
    frames = [[_box(10, 10)], [], [], [_box(11, 10)], [], [], [], [_box(11, 10)], [_box(100, 80)]]
    ids = track_sequence(frames, config=cfg)
    assert ids[3] == [1]          # two missed frames: same track
    assert ids[7] == [2]          # three missed frames: the track ended
    assert ids[8] == [3]          # no overlap: new track


def test_masks_are_used_when_present():
    a = np.zeros((20, 20), bool)
    a[:, :10] = True
    b = np.zeros((20, 20), bool)
    b[:, 10:] = True
    box = np.array([0, 0, 20, 20])
    frames = [[TrackInput(1, box, a), TrackInput(1, box, b)], [TrackInput(1, box, b), TrackInput(1, box, a)]]
    assert track_sequence(frames) == [[1, 2], [2, 1]]  # identical boxes, told apart by masks


def _mask_box(x, y, cid, score, w=20, h=20, size=(100, 200)):
    mask = np.zeros(size, bool)
    mask[y:y + h, x:x + w] = True
    return TrackInput(cid, np.array([y, x, y + h, x + w]), mask, score)


def test_duplicates_of_one_object_are_merged_whatever_their_category():
    """A bowl also found as a bottle (mask IoU 0.8) and a part of it found as a can (inside it): one object."""
    bowl, bottle = _mask_box(10, 10, 2, 0.9), _mask_box(12, 10, 1, 0.7)
    part, neighbour = _mask_box(14, 14, 4, 0.5, w=8, h=8), _mask_box(60, 10, 6, 0.4)
    assert merge_duplicates([bottle, bowl, part, neighbour], 0.5, 0.7) == [1, 3]  # best score wins
    assert merge_duplicates([bottle, bowl], 0.9, 1.0) == [0, 1]  # below both thresholds: two objects
    result = track_objects([[bottle, bowl, part, neighbour]] * 4, min_score=0.3)
    assert result.tracks == 2 and result.dropped["duplicate"] == 8
    assert result.ids[0] == [None, 1, None, 2] and result.categories == {1: 2, 2: 6}


def test_track_category_by_score_vote_across_detector_flips():
    """A camera seen as a can in two frames of five stays one camera track."""
    frames = [[_mask_box(10 + i, 10, 3 if i not in (1, 3) else 4, 0.6)] for i in range(5)]
    result = track_objects(frames, min_score=0.3)
    assert [f[0] for f in result.ids] == [1] * 5 and result.categories == {1: 3}
    # Summed score decides: three weak cans lose to two confident cameras.
    frames = [[_mask_box(10, 10, cid, score)] for cid, score in [(4, 0.3), (3, 0.9), (4, 0.3), (3, 0.9), (4, 0.3)]]
    assert track_objects(frames, min_score=0.3).categories == {1: 3}


def test_hysteresis_keeps_a_weakly_seen_object_and_drops_one_never_confident():
    seen = [0.1, 0.2, 0.5, 0.2, 0.06, 0.2]  # reaches --min-score 0.3 once
    never = [0.2] * 6
    frames = [[_mask_box(10, 10, 6, a), _mask_box(100, 50, 1, b)] for a, b in zip(seen, never)]
    result = track_objects(frames, config=TrackerConfig(low_score=0.05), min_score=0.3)
    assert [f for f in result.ids] == [[1, None]] * 6 and result.dropped["unconfirmed"] == 6
    # Below the lower score a detection is not used at all (the frame is a gap in the track).
    strict = track_objects(frames, config=TrackerConfig(low_score=0.15), min_score=0.3)
    assert [f[0] for f in strict.ids] == [None, 1, 1, 1, None, 1] and strict.dropped["below_low_score"] == 2
    # --min-score 0 (detections files, GT masks): every detection counts.
    assert track_objects(frames, min_score=0.0).tracks == 2


def test_short_lived_tracks_are_dropped_unless_the_sequence_is_short():
    frames = [[_mask_box(10 + i, 10, 2, 0.9)] for i in range(8)]
    frames[4] = frames[4] + [_mask_box(150, 60, 4, 0.8)]  # a one-frame false positive
    result = track_objects(frames, min_score=0.3)
    assert result.tracks == 1 and result.ids[4] == [1, None] and result.dropped["short"] == 1
    assert track_objects(frames, config=TrackerConfig(min_track_frames=1), min_score=0.3).tracks == 2
    single = track_objects([[_mask_box(10, 10, 2, 0.9)]], min_score=0.3)  # one photo: its objects stay
    assert single.tracks == 1
    with pytest.raises(ValueError, match="min_track_frames"):
        TrackerConfig(min_track_frames=0)


def test_size_options_parse_and_reject():
    sizes = parse_object_sizes(["mug=0.17", "Bottle.y=0.25"])
    assert sizes["mug"] == KnownSize(0.17) and sizes["bottle"] == KnownSize(0.25, "y")
    assert parse_track_sizes(["3.z=0.1"])[3] == KnownSize(0.1, "z")
    for bad, msg in [(["cup=0.1"], "unknown category 'cup'"), (["mug"], "expected KEY=METRES"),
                     (["mug=-1"], "positive"), (["mug.w=0.1"], "axis 'w'"), (["mug=abc"], "not a number"),
                     (["mug=120"], "plausible"), (["mug=0.1", "mug=0.2"], "given twice")]:
        with pytest.raises(ValueError, match=msg):
            parse_object_sizes(bad)
    with pytest.raises(ValueError, match="not a non-negative integer"):
        parse_track_sizes(["a=0.1"])


def test_track_scale_is_robust_and_honours_known_sizes():
    d = np.array([0.20, 0.21, 0.19, 0.20, 2.0])  # one wild frame
    s = np.tile([0.6, 0.7, 0.4], (5, 1))
    scale = track_scale(1, "mug", d, s)
    assert scale.d == pytest.approx(0.20) and scale.source == "scale_net"
    by_cat = track_scale(1, "mug", d, s, object_sizes={"mug": KnownSize(0.07, "y")})
    assert by_cat.d * by_cat.s_norm[1] == pytest.approx(0.07) and by_cat.source == "object_size"
    by_track = track_scale(1, "mug", d, s, object_sizes={"mug": KnownSize(0.07)}, track_sizes={1: KnownSize(0.3)})
    assert by_track.d * np.linalg.norm(by_track.s_norm) == pytest.approx(0.3) and by_track.source == "track_size"


def test_align_about_y_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(10):
        R_ref = rot_z(rng.uniform(-180, 180)) @ rot_x(rng.uniform(-90, 90)) @ rot_y(rng.uniform(-180, 180))
        R = rot_x(rng.uniform(-20, 20)) @ R_ref @ rot_y(rng.uniform(-180, 180))
        fast = align_about_y(R, R_ref)
        brute = closest_y_symmetric_rotation(R, R_ref, steps=3600)
        assert geodesic_angle_deg(fast, brute) < 0.2
        assert np.allclose(fast[:, 1], R[:, 1])  # the symmetry axis is untouched


def test_smoothing_reduces_jitter_and_respects_symmetry():
    rng = np.random.default_rng(3)
    n = 30
    frames = np.arange(n)
    base = rot_x(20.0) @ rot_z(10.0)
    noisy_R = np.stack([rot_x(rng.normal(0, 3)) @ base @ rot_y(rng.uniform(-180, 180)) for _ in range(n)])
    t = np.tile([0.1, 0.0, 5.0], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    R_s, t_s = smooth_track(frames, noisy_R, t, sigma=3.0, symmetric=True)
    y_err = lambda Rs: np.degrees(np.arccos(np.clip(Rs[:, :, 1] @ base[:, 1], -1, 1)))  # noqa: E731
    assert y_err(R_s).mean() < 0.5 * y_err(noisy_R).mean()
    assert np.abs(t_s - [0.1, 0.0, 5.0]).mean() < 0.5 * np.abs(t - [0.1, 0.0, 5.0]).mean()
    # without symmetry handling, random spins average into a wrong (tilted / degenerate) rotation
    R_naive, _ = smooth_track(frames, noisy_R, t, sigma=3.0, symmetric=False)
    assert y_err(R_naive).mean() > y_err(R_s).mean()
    same_R, same_t = smooth_track(frames, noisy_R, t, sigma=0.0, symmetric=True)
    assert np.array_equal(same_R, noisy_R) and np.array_equal(same_t, t)


def test_fast_motion_without_overlap_continues_by_centre_distance():
    frames = [[_box(10, 10), _box(200, 10, cid=6)], [_box(32, 10), _box(200, 12, cid=6)], [_box(300, 200)]]
    ids = track_sequence(frames)
    assert ids[1] == [1, 2]            # 22 px jump, no overlap, still track 1
    assert ids[2] == [3]               # far away: a new object
    strict = track_sequence(frames, config=TrackerConfig(max_centre_shift=0.0))
    assert strict[1][0] == 3


def test_unusable_scale_net_outputs_fall_back_to_category_mean():
    from lapose.categories import mean_diagonal

    s = np.tile([0.6, 0.7, 0.4], (3, 1))
    scale = track_scale(1, "mug", np.array([-0.04, np.nan, 0.0]), s)
    assert scale.source == "category_mean" and scale.d * np.linalg.norm(scale.s_norm) == pytest.approx(mean_diagonal("mug"))
    mixed = track_scale(1, "mug", np.array([-0.04, 0.2, 0.22]), np.array([[0.6, 0.7, 0.4], [-1, 1, 1], [0.6, 0.7, 0.4]]))
    assert mixed.d == pytest.approx(0.21) and np.all(mixed.s_norm > 0)


class _FlippingDetector:
    """Finds the sequence's bottle (class 1) as a can (class 4) in frames 1 and 3, adds a duplicate of the mug
    as a bowl (not in frame 2, where the mug alone scores below --min-score) and a one-frame false positive in frame 4."""

    def __init__(self, masks):
        self.masks, self.frame = masks, 0

    def detect(self, images):
        from pipeline.run.detections import InstanceDetection
        from lapose.geometry import mask_to_bbox

        out = []
        for _ in images:
            bottle, mug = self.masks[self.frame]
            dets = [InstanceDetection(4 if self.frame in (1, 3) else 1, mask_to_bbox(bottle), bottle, 0.8),
                    InstanceDetection(6, mask_to_bbox(mug), mug, 0.15 if self.frame == 2 else 0.9)]
            if self.frame != 2:
                dets.append(InstanceDetection(2, mask_to_bbox(mug), mug, 0.5))
            if self.frame == 4:
                fp = np.zeros_like(bottle)
                fp[100:115, 120:150] = True
                dets.append(InstanceDetection(5, mask_to_bbox(fp), fp, 0.7))
            out.append(dets)
            self.frame += 1
        return out


class _RecordingEstimator:
    """Wraps the real estimator and records the categories it was asked to pose, per call."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.model_id, self.version = inner.model_id, inner.version

    def predict(self, frames):
        self.calls.append([[d.class_id for d in dets] for _, _, dets in frames])
        return self.inner.predict(frames)


def test_run_repairs_detector_noise_and_reposes_relabelled_objects(tmp_path, seq_factory, tiny_checkpoint):
    from lapose.formats.poses import read_poses
    from lapose.model.inference import PoseEstimator
    from pipeline.run.runner import RunConfig, run_pipeline

    seq = seq_factory(tmp_path, frames=6)
    estimator = _RecordingEstimator(PoseEstimator.from_checkpoint(tiny_checkpoint))
    cfg = RunConfig(input=str(seq["frames"]), out=str(tmp_path / "out"), min_score=0.3, chunk_frames=8,
                    overlays=False, progress="none")
    summary = run_pipeline(cfg, estimator=estimator, detector=_FlippingDetector(seq["masks"]))
    assert summary.tracks == 2 and summary.objects == 12 and not summary.failed
    frames = read_poses(tmp_path / "out" / "poses.jsonl")
    for fp in frames:
        assert [(i.track_id, i.category) for i in fp.instances] == [(1, "mug"), (2, "bottle")]  # ids by score
    assert frames[1].instances[1].extra["detected_category"] == "can"
    assert "detected_category" not in frames[0].instances[1].extra
    assert frames[2].instances[0].score == pytest.approx(0.15)  # kept by hysteresis
    # The chunk posed each frame's objects once (the bowl duplicate merged away, not posed); then only the two
    # relabelled cans were posed again, as bottles.
    first, again = estimator.calls
    assert [len(f) for f in first] == [2, 2, 2, 2, 3, 2] and again == [[1], [1]]


class _FailingOnRepose(_RecordingEstimator):
    def predict(self, frames):
        if self.calls:
            raise RuntimeError("out of memory")
        return super().predict(frames)


def test_failed_reposing_keeps_the_cached_poses(tmp_path, seq_factory, tiny_checkpoint):
    from lapose.formats.poses import read_poses
    from lapose.model.inference import PoseEstimator
    from pipeline.run.runner import RunConfig, run_pipeline

    seq = seq_factory(tmp_path, frames=6)
    estimator = _FailingOnRepose(PoseEstimator.from_checkpoint(tiny_checkpoint))
    cfg = RunConfig(input=str(seq["frames"]), out=str(tmp_path / "out"), min_score=0.3, overlays=False,
                    progress="none")
    summary = run_pipeline(cfg, estimator=estimator, detector=_FlippingDetector(seq["masks"]))
    assert summary.tracks == 2 and not summary.failed
    frames = read_poses(tmp_path / "out" / "poses.jsonl")
    assert frames[1].instances[1].category == "bottle" and frames[1].instances[1].extra["detected_category"] == "can"
