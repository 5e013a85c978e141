"""poses.jsonl: schema, built-in checker vs jsonschema, round trips, atomic writes."""
import copy
import json

import jsonschema
import numpy as np
import pytest

from lapose.categories import CATEGORIES
from lapose.formats import poses as P
from lapose.geometry import CAMERA25, rot_x, rot_y


def _frame(index=0, n=2, seed=0):
    rng = np.random.default_rng(seed + index)
    insts = []
    for k in range(n):
        R = rot_y(rng.uniform(-180, 180)) @ rot_x(rng.uniform(-40, 40))
        insts.append(P.PoseInstance(
            track_id=k, category=CATEGORIES[k % 6], R=R, t_norm=rng.normal(size=3) * [0.5, 0.5, 0.1] + [0, 0, 3],
            s_norm=np.abs(rng.normal(size=3)) + 0.2, d=rng.uniform(0.1, 0.4), score=0.9,
            bbox=[10.0, 20.5, 100.0, 120.0], uncertainty={"conv": 1e-3 * (k + 1), "dino": 2e-3},
            model=P.ModelInfo("lapose-tiny", "0.1.0")))
    return P.FramePoses(index, f"frames/{index:06d}.png", CAMERA25.K, 640, 480, insts)


def test_category_enum_matches_categories():
    enum = P.load_schema()["$defs"]["instance"]["properties"]["category"]["enum"]
    assert tuple(enum) == CATEGORIES
    jsonschema.Draft202012Validator.check_schema(P.load_schema())


def test_valid_record_passes_both_validators():
    rec = _frame().to_json()
    assert P.record_errors(rec) == []
    P.validate_with_jsonschema(rec)


def _mutations(rec):
    """Broken variants of a valid record, each with a label."""
    def m(label, fn):
        r = copy.deepcopy(rec)
        fn(r)
        return label, r
    i0 = lambda r: r["instances"][0]  # noqa: E731
    return [
        m("missing frame", lambda r: r.pop("frame")),
        m("negative frame", lambda r: r.update(frame=-1)),
        m("frame as float", lambda r: r.update(frame=1.5)),
        m("bool width", lambda r: r.update(width=True)),
        m("bad version", lambda r: r.update(schema_version="one")),
        m("K 2 rows", lambda r: r.update(K=r["K"][:2])),
        m("unknown top-level", lambda r: r.update(foo=1)),
        m("unknown category", lambda r: i0(r).update(category="chair")),
        m("score > 1", lambda r: i0(r).update(score=1.5)),
        m("bbox 3", lambda r: i0(r).update(bbox=[1, 2, 3])),
        m("size negative", lambda r: i0(r).update(size=[-1, 1, 1])),
        m("d zero", lambda r: i0(r).update(d=0)),
        m("bad source", lambda r: i0(r).update(source="robot")),
        m("model no version", lambda r: i0(r).update(model={"id": "x"})),
        m("uncertainty negative", lambda r: i0(r).update(uncertainty={"conv": -1.0})),
        m("uncertainty empty", lambda r: i0(r).update(uncertainty={})),
        m("verified missing", lambda r: i0(r).pop("verified")),
        m("R string", lambda r: i0(r).update(R="eye")),
        m("unknown instance field", lambda r: i0(r).update(colour="red")),
    ]


def test_checker_agrees_with_jsonschema_on_broken_records():
    rec = _frame().to_json()
    validator = jsonschema.Draft202012Validator(P.load_schema())
    for label, broken in _mutations(rec):
        assert not validator.is_valid(broken), label
        assert P.record_errors(broken), label
        with pytest.raises(P.PoseFormatError):
            P.check_record(broken)


@pytest.mark.parametrize("label,fn", [
    ("t inconsistent", lambda i: i.update(t=[v + 0.01 for v in i["t"]])),
    ("size inconsistent", lambda i: i.update(size=[v * 1.1 for v in i["size"]])),
    ("reflection", lambda i: i.update(R=(np.diag([1, 1, -1.0]) @ np.asarray(i["R"])).tolist())),
    ("scaled rotation", lambda i: i.update(R=(1.2 * np.asarray(i["R"])).tolist())),
])
def test_invariants_are_checked(label, fn):
    rec = _frame().to_json()
    fn(rec["instances"][0])
    P.validate_with_jsonschema(rec)  # structurally fine ...
    errors = P.record_errors(rec)    # ... but the invariants catch it
    assert errors and "instances[0]" in errors[0], label


def test_duplicate_track_and_skewed_K_rejected():
    rec = _frame().to_json()
    rec["instances"][1]["track_id"] = rec["instances"][0]["track_id"]
    assert any("twice" in e for e in P.record_errors(rec))
    rec = _frame().to_json()
    rec["K"][0][1] = 1.0
    assert any(e.startswith("K") for e in P.record_errors(rec))


def test_round_trip_is_exact(tmp_path):
    frames = [_frame(i) for i in (2, 0, 1)]
    path = P.write_poses(tmp_path / "poses.jsonl", frames)
    back = P.read_poses(path)
    assert [f.frame for f in back] == [0, 1, 2]
    for line in path.read_text().splitlines():
        P.validate_with_jsonschema(json.loads(line))
    for a, b in zip(sorted(frames, key=lambda f: f.frame), back):
        assert a.to_json() == b.to_json()
        np.testing.assert_array_equal(a.instances[0].t, b.instances[0].t)
    assert back[0].image_path(path) == (tmp_path / "frames/000000.png")


def test_metric_helpers():
    inst = P.PoseInstance.from_metric(3, "mug", np.eye(3), [0.1, 0.0, 0.8], [0.12, 0.09, 0.1])
    np.testing.assert_allclose(np.linalg.norm(inst.s_norm), 1.0)
    np.testing.assert_allclose(inst.size, [0.12, 0.09, 0.1])
    bigger = inst.with_scale(2 * inst.d)
    np.testing.assert_allclose(bigger.t, 2 * inst.t)
    np.testing.assert_allclose(bigger.size, 2 * inst.size)
    assert inst.uncertainty_score() == float("-inf")
    with pytest.raises(ValueError):
        inst.with_scale(0.0)


def test_write_refuses_overwrite_and_invalid_leaves_file_intact(tmp_path):
    path = P.write_poses(tmp_path / "poses.jsonl", [_frame(0)])
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        P.write_poses(path, [_frame(1)], overwrite=False)
    bad = _frame(1).to_json()
    bad["instances"][0]["category"] = "chair"
    with pytest.raises(P.PoseFormatError, match="chair"):
        P.write_poses(path, [_frame(0), bad])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["poses.jsonl"]  # no temp files left


def test_reader_errors_name_line(tmp_path):
    path = tmp_path / "poses.jsonl"
    good = P.dumps_record(_frame(0))
    path.write_text(good + "\n{not json\n")
    with pytest.raises(P.PoseFormatError, match=r"poses.jsonl:2"):
        P.read_poses(path)
    path.write_text(good + "\n" + good + "\n")
    with pytest.raises(P.PoseFormatError, match="appears twice"):
        P.read_poses(path)
    future = json.loads(good)
    future["schema_version"] = "2.0.0"
    path.write_text(json.dumps(future) + "\n")
    with pytest.raises(P.PoseFormatError, match="schema_version"):
        P.read_poses(path)
    with pytest.raises(FileNotFoundError):
        P.read_poses(tmp_path / "missing.jsonl")


def test_module_is_numpy_only():
    import ast
    import pathlib
    tree = ast.parse(pathlib.Path(P.__file__).read_text())
    mods = {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
    mods |= {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert mods <= {"__future__", "json", "math", "os", "re", "tempfile", "dataclasses", "functools", "pathlib",
                    "typing", "numpy", "jsonschema"}, mods
