"""world.json: schema, built-in checker vs jsonschema, world ↔ camera round trips, atomic writes."""
import json

import jsonschema
import numpy as np
import pytest

from lapose.categories import CATEGORIES
from lapose.formats import world as W
from lapose.geometry import invert_rigid, look_at_cv, make_transform, rot_x, rot_y


def _world(n_frames=5, registered=(0, 1, 2, 4)):
    frames = []
    for k in range(n_frames):
        T = look_at_cv(np.array([np.cos(k / 3), np.sin(k / 3), 0.5]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
        frames.append(W.WorldFrame(k, f"frames/{k:06d}.png", T if k in registered else None,
                                   status="registered" if k in registered else "not registered"))
    objects = [W.WorldObject(1, "mug", make_transform(rot_y(30), [0.1, 0.0, 0.05]), [0.12, 0.09, 0.1], 0.18,
                             [0, 1, 2], "fused", {"fusion": {"views": 3}}),
               W.WorldObject(2, "bottle", make_transform(rot_x(90), [-0.1, 0.1, 0.1]), [0.07, 0.25, 0.07])]
    return W.World(frames, objects, "scale_net", {"frames": n_frames, "registered": len(registered)})


def test_schema_is_valid_and_lists_the_categories():
    schema = W.load_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    assert tuple(schema["$defs"]["object"]["properties"]["category"]["enum"]) == CATEGORIES


def test_round_trip_is_exact_and_valid(tmp_path):
    world = _world()
    path = W.write_world(tmp_path / "world.json", world)
    data = json.loads(path.read_text())
    W.validate_with_jsonschema(data)
    back = W.read_world(path)
    assert back.to_json() == world.to_json()
    assert back.camera(3) is None and back.frame(3).status == "not registered"
    assert back.object(2).d == pytest.approx(np.linalg.norm([0.07, 0.25, 0.07]))
    np.testing.assert_allclose(back.object(1).s_norm * back.object(1).d, [0.12, 0.09, 0.1])


def test_object_in_camera_round_trips_world_and_camera_frames():
    world = _world()
    for k in (0, 1, 2, 4):
        R, t = world.object_in_camera(1, k)
        T_cam_obj = make_transform(R, t)
        # Back to the world through the camera: the object's world pose again.
        np.testing.assert_allclose(world.camera(k) @ T_cam_obj, world.object(1).T_world_obj, atol=1e-12)
        np.testing.assert_allclose(invert_rigid(world.camera(k)) @ world.object(1).T_world_obj, T_cam_obj, atol=1e-12)
    assert world.object_in_camera(1, 3) is None and world.object_in_camera(9, 0) is None


@pytest.mark.parametrize("breakage, message", [
    (lambda d: d["frames"][0]["T_world_cam"][0].__setitem__(0, 2.0), "not a rotation"),
    (lambda d: d["frames"][1]["T_world_cam"][3].__setitem__(3, 2.0), "last row"),
    (lambda d: d["frames"].append(dict(d["frames"][0])), "appears twice"),
    (lambda d: d["objects"][0].__setitem__("size", [0.1, -0.1, 0.1]), "greater than 0"),
    (lambda d: d["objects"][0].__setitem__("category", "cup"), "is not one of"),
    (lambda d: d.__setitem__("scale_source", "guess"), "is not one of"),
    (lambda d: d.pop("sfm"), "missing required field 'sfm'"),
    (lambda d: d.__setitem__("schema_version", "2.0.0"), "schema_version"),
])
def test_bad_files_are_rejected_naming_the_field(tmp_path, breakage, message):
    data = _world().to_json()
    breakage(data)
    path = tmp_path / "world.json"
    path.write_text(json.dumps(data))
    with pytest.raises(W.WorldFormatError, match=message):
        W.read_world(path)
    # the writer refuses the same data and leaves nothing behind
    with pytest.raises(W.WorldFormatError):
        W.write_world(tmp_path / "new.json", data)
    assert not (tmp_path / "new.json").exists()


def test_checker_agrees_with_jsonschema():
    good = _world().to_json()
    assert W.world_errors(good) == []
    W.validate_with_jsonschema(good)
    bad = _world().to_json()
    bad["objects"][0]["extra_field"] = 1
    assert W.world_errors(bad)
    with pytest.raises(jsonschema.ValidationError):
        W.validate_with_jsonschema(bad)


def test_write_refuses_to_overwrite_when_asked(tmp_path):
    path = W.write_world(tmp_path / "world.json", _world())
    with pytest.raises(FileExistsError):
        W.write_world(path, _world(), overwrite=False)
    with pytest.raises(FileNotFoundError):
        W.read_world(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(W.WorldFormatError, match="not valid JSON"):
        W.read_world(tmp_path / "broken.json")
