"""NOCS-format results records: read/write round trips, layouts, and clear errors for bad input."""
import os
import pickle

import numpy as np
import pytest

from lapose.formats.nocs_results import (ResultsFormatError, convention_warnings, make_record, read_results,
                                         validate_record, write_results, write_results_folder)


def record(n_gt=2, n_pred=3, seed=0):
    rng = np.random.default_rng(seed)
    RT = np.tile(np.eye(4), (n_gt, 1, 1))
    RT[:, :3, :3] *= 0.2
    RT[:, :3, 3] = rng.uniform(-0.2, 0.2, (n_gt, 3)) + [0, 0, 1]
    pRT = np.tile(np.eye(4), (n_pred, 1, 1))
    pRT[:, :3, :3] *= 0.25
    scales = np.full((n_gt, 3), 1 / np.sqrt(3))
    return {
        "image_path": "Real/test/scene_1/0000",
        "gt_class_ids": np.arange(1, n_gt + 1), "gt_RTs": RT, "gt_scales": scales,
        "gt_handle_visibility": np.ones(n_gt, dtype=np.int64), "gt_bboxes": np.ones((n_gt, 4), dtype=np.int64),
        "pred_class_ids": np.arange(1, n_pred + 1), "pred_scores": rng.uniform(0, 1, n_pred),
        "pred_RTs": pRT, "pred_scales": np.full((n_pred, 3), 1 / np.sqrt(3)),
        "pred_bboxes": np.ones((n_pred, 4), dtype=np.int64),
    }


def assert_same(a, b):
    assert set(a) == set(b)
    for key in a:
        if isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key])
        else:
            assert a[key] == b[key]


def test_single_pickle_and_folder_round_trip(tmp_path):
    records = [record(seed=i) for i in range(3)]
    write_results(tmp_path / "pred_result.pkl", records)
    back = read_results(tmp_path / "pred_result.pkl")
    assert len(back) == 3
    for a, b in zip(records, back):
        assert_same(validate_record(a), b)
    paths = write_results_folder(tmp_path / "folder", records, names=["test_scene_1_0000", "test_scene_1_0001", "test_scene_2_0000"])
    assert paths[0].name == "results_test_scene_1_0000.pkl"
    back = read_results(tmp_path / "folder")
    assert [r["pred_scores"].tolist() for r in back] == [r["pred_scores"].tolist() for r in records]
    assert not [p for p in os.listdir(tmp_path / "folder") if p.endswith(".tmp")]


def test_nocs_style_inputs_are_accepted(tmp_path):
    # A folder file may hold a list (NOCS loader); a single dict pkl is one record; extra keys survive;
    # missing handle visibility means ones; LaPose's (0, 4, 4) empty pred_scales is normalised.
    rec = record()
    rec.pop("gt_handle_visibility")
    rec["pred_masks"] = np.zeros((4, 4, 3), dtype=bool)
    folder = tmp_path / "res"
    folder.mkdir()
    with open(folder / "results_a.pkl", "wb") as f:
        pickle.dump([rec, record(seed=1)], f, protocol=2)
    with open(folder / "results_b.pkl", "wb") as f:
        pickle.dump(record(seed=2), f)
    (folder / "notes.txt").write_text("ignored")
    back = read_results(folder)
    assert len(back) == 3
    assert back[0]["gt_handle_visibility"].tolist() == [1, 1]
    assert back[0]["pred_masks"].shape == (4, 4, 3)
    empty = record(n_pred=0)
    empty["pred_scales"] = np.zeros((0, 4, 4))
    empty["pred_RTs"] = np.zeros((0, 4, 4))
    empty["pred_class_ids"] = []
    checked = validate_record(empty)
    assert checked["pred_scales"].shape == (0, 3) and checked["pred_class_ids"].dtype == np.int64
    one = tmp_path / "one.pkl"
    with open(one, "wb") as f:
        pickle.dump(record(), f)
    assert len(read_results(one)) == 1


def test_float32_storage_is_kept():
    rec = record()
    for key in ("gt_RTs", "pred_RTs", "gt_scales", "pred_scales"):
        rec[key] = rec[key].astype(np.float32)
    assert validate_record(rec)["gt_RTs"].dtype == np.float32


@pytest.mark.parametrize("mutate, message", [
    (lambda r: r.pop("gt_RTs"), "missing field 'gt_RTs'"),
    (lambda r: r.update(gt_RTs=np.zeros((2, 3, 4))), r"field 'gt_RTs' has shape \(2, 3, 4\), expected \(n, 4, 4\)"),
    (lambda r: r.update(pred_scores=np.ones(2)), "field 'pred_scores' has 2 entries but the record has 3 predictions"),
    (lambda r: r.update(gt_class_ids=np.array([1, 7])), "field 'gt_class_ids' entry 1 is 7, expected a class id in 1..6"),
    (lambda r: r.update(pred_class_ids=np.array([1.5, 2, 3])), "field 'pred_class_ids' must hold integers"),
    (lambda r: r["gt_RTs"].__setitem__((1, 3, 0), 0.5), r"field 'gt_RTs' entry 1 has last row .* expected \[0, 0, 0, 1\]"),
    (lambda r: r["pred_RTs"].__setitem__((0, 0, 0), -0.25), r"field 'pred_RTs' entry 0 has det"),
    (lambda r: r["pred_scores"].__setitem__(2, np.nan), "field 'pred_scores' entry 2 is not finite"),
    (lambda r: r["gt_scales"].__setitem__((0, 1), 0.0), "field 'gt_scales' entry 0 has a non-positive extent"),
    (lambda r: r.update(gt_handle_visibility=np.array([0, 2])), "'gt_handle_visibility' must hold 0 or 1"),
    (lambda r: r.update(pred_scores=np.array(["a", "b", "c"])), "field 'pred_scores' must be numeric"),
    (lambda r: r.update(pred_bboxes=np.zeros((3, 5))), "field 'pred_bboxes' has shape"),
])
def test_bad_records_name_the_field(mutate, message):
    rec = record()
    mutate(rec)
    with pytest.raises(ResultsFormatError, match=message):
        validate_record(rec, "results_x.pkl")
    with pytest.raises(ValueError, match="results_x.pkl"):
        validate_record(rec, "results_x.pkl")


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="results not found"):
        read_results(tmp_path / "missing.pkl")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResultsFormatError, match="no results_\\*.pkl files"):
        read_results(tmp_path / "empty")
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"not a pickle")
    with pytest.raises(ResultsFormatError, match="garbage.pkl: not a readable NOCS results pickle"):
        read_results(garbage)
    wrong = tmp_path / "wrong.pkl"
    wrong.write_bytes(pickle.dumps(42))
    with pytest.raises(ResultsFormatError, match="wrong.pkl: expected a dict or a list of dicts"):
        read_results(wrong)
    bad_list = tmp_path / "bad_list.pkl"
    broken = record()
    broken.pop("pred_RTs")
    bad_list.write_bytes(pickle.dumps([record(), broken]))
    with pytest.raises(ResultsFormatError, match="bad_list.pkl record 1: missing field 'pred_RTs'"):
        read_results(bad_list)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickles_cannot_run_code(tmp_path):
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps([{"x": _Evil()}]))
    with pytest.raises(ResultsFormatError, match="refusing to load"):
        read_results(evil)


def test_writer_is_atomic_and_checks_first(tmp_path):
    target = tmp_path / "pred_result.pkl"
    write_results(target, [record()])
    before = target.read_bytes()
    broken = record()
    broken["gt_scales"] = np.ones((5, 3))
    with pytest.raises(ResultsFormatError, match="gt_scales"):
        write_results(target, [record(), broken])
    assert target.read_bytes() == before
    with pytest.raises(ResultsFormatError):
        write_results_folder(tmp_path / "f", [broken])
    assert not (tmp_path / "f").exists() or not list((tmp_path / "f").iterdir())
    assert os.listdir(tmp_path) == ["pred_result.pkl"]


def test_make_record_and_convention_warnings():
    rec = make_record(gt_class_ids=[1], gt_RTs=np.eye(4), gt_scales=[[0.6, 0.64, 0.48]], pred_class_ids=[1],
                      pred_scores=[0.9], pred_RTs=np.eye(4), pred_scales=[[0.6, 0.64, 0.48]])
    assert rec["gt_RTs"].shape == (1, 4, 4) and rec["gt_handle_visibility"].tolist() == [1]
    assert convention_warnings([rec]) == []
    metric = dict(rec, pred_scales=np.array([[0.06, 0.064, 0.048]]))
    warnings = convention_warnings([metric])
    assert len(warnings) == 1 and "pred_scales" in warnings[0]
