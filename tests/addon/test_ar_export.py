"""AR hand-off (``lapose export``, the add-on's Export for AR viewers): USDZ and GLB read back with
usd-core and pygltflib; every object's box corners projected through the exported camera must match
the poses file to < 0.5 px on 5 frames, and the sizes to 1e-4 m."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon_testdata import write_sequence  # noqa: E402
from pipeline.extension import export_for_ar  # noqa: E402
from pipeline.cli.main import main  # noqa: E402
from lapose.formats import poses as P  # noqa: E402
from lapose.geometry import box_corners, posed_box_corners, project  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SAMPLE_POSES = REPO / "examples" / "sample_sequence" / "poses_gt.jsonl"


def five_frames(frames: list[P.FramePoses]) -> list[P.FramePoses]:
    idx = np.unique(np.linspace(0, len(frames) - 1, 5).round().astype(int))
    return [frames[i] for i in idx]


def expected(fp: P.FramePoses) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{track: (projected box corners (8, 2) px, size (3,) m)} from the poses file."""
    return {inst.track_id: (project(posed_box_corners(inst.R, inst.t, inst.size), fp.K), np.asarray(inst.size))
            for inst in fp.instances}


# ------------------------------------------------------------------------------------- readers
def usd_read(path: Path, frame: int, width: int, height: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{track: (box corners through the USD camera (8, 2) px, size (3,) m)} at USD time ``frame``."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(1.0)
    time = Usd.TimeCode(frame)
    cache = UsdGeom.XformCache(time)
    cams = [p for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
    assert len(cams) == 1
    frustum = UsdGeom.Camera(cams[0]).GetCamera(time).frustum  # USD's own camera model (aperture, offsets)
    view_proj = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    out = {}
    for prim in stage.Traverse():
        track = prim.GetAttribute("userProperties:lapose_track")
        if not track or not prim.IsA(UsdGeom.Xformable) or prim.IsA(UsdGeom.Camera):
            continue
        mesh = next(c for c in prim.GetChildren() if c.IsA(UsdGeom.Mesh))
        points = np.array(UsdGeom.Mesh(mesh).GetPointsAttr().Get(time), dtype=np.float64)
        M = np.array(cache.GetLocalToWorldTransform(mesh), dtype=np.float64)  # row vectors: p' = p M
        pix = []
        for p in points:
            q = view_proj.Transform(Gf.Vec3d(*(np.append(p, 1.0) @ M)[:3]))
            pix.append(((q[0] + 1) / 2 * width - 0.5, (1 - q[1]) / 2 * height - 0.5))  # pixel centres at integers
        size = np.linalg.norm(M[:3, :3], axis=1) * (points.max(0) - points.min(0))
        out[int(track.Get(time))] = (np.array(pix), size)
    return out


class Glb:
    """A GLB read with pygltflib: node world matrices at a frame (animation samples), meshes, camera."""

    def __init__(self, path: Path) -> None:
        import pygltflib

        self.g = pygltflib.GLTF2().load(str(path))
        self.blob = self.g.binary_blob()
        self.parent = {c: i for i, n in enumerate(self.g.nodes) for c in n.children}
        assert len(self.g.animations) == 1  # one clip: AR viewers play one animation at a time

    def array(self, accessor: int) -> np.ndarray:
        acc = self.g.accessors[accessor]
        view = self.g.bufferViews[acc.bufferView]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc.type]
        assert acc.componentType == 5126  # float32
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(self.blob, np.float32, acc.count * n, start).reshape(acc.count, n).astype(np.float64)

    def trs(self, node: int, time: float) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        n = self.g.nodes[node]
        t, r, s = list(n.translation or [0, 0, 0]), list(n.rotation or [0, 0, 0, 1]), list(n.scale or [1, 1, 1])
        for ch in self.g.animations[0].channels:
            if ch.target.node != node:
                continue
            sampler = self.g.animations[0].samplers[ch.sampler]
            times, values = self.array(sampler.input)[:, 0], self.array(sampler.output)
            k = int(np.argmin(np.abs(times - time)))
            assert abs(times[k] - time) < 1e-4
            {"translation": t, "rotation": r, "scale": s}[ch.target.path][:] = values[k]
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat(r).as_matrix() * np.asarray(s)
        M[:3, 3] = t
        return M

    def world(self, node: int, time: float) -> np.ndarray:
        M = self.trs(node, time)
        while node in self.parent:
            node = self.parent[node]
            M = self.trs(node, time) @ M
        return M


def glb_read(path: Path, frame: int, fps: float = 24.0):
    """({track: (corners through the glTF camera px, size m)}, (fx, fy) of the glTF camera, K from extras)."""
    glb = Glb(path)
    time = frame / fps
    cam_node = next(i for i, n in enumerate(glb.g.nodes) if n.camera is not None)
    persp = glb.g.cameras[glb.g.nodes[cam_node].camera].perspective
    meta = json.loads(glb.g.nodes[cam_node].extras["lapose_K"])
    K, width, height = np.array(meta["K"]), meta["width"], meta["height"]
    fy = height / (2 * np.tan(persp.yfov / 2))
    fx = width / (2 * np.tan(persp.yfov / 2) * persp.aspectRatio)
    cam_inv = np.linalg.inv(glb.world(cam_node, time))
    out = {}
    for i, n in enumerate(glb.g.nodes):
        if n.mesh is None:
            continue
        points = np.concatenate([glb.array(p.attributes.POSITION) for p in glb.g.meshes[n.mesh].primitives])
        points = np.unique(points, axis=0)
        M = glb.world(i, time)
        X = (cam_inv @ M @ np.c_[points, np.ones(len(points))].T)[:3].T  # glTF camera: x right, y up, -z forward
        pix = np.c_[K[0, 2] + fx * X[:, 0] / -X[:, 2], K[1, 2] - fy * X[:, 1] / -X[:, 2]]
        size = np.linalg.norm(M[:3, :3], axis=0) * (points.max(0) - points.min(0))
        out[int(n.extras["lapose_track"])] = (pix, size)
    return out, (fx, fy), K


def match_corners(got: np.ndarray, want: np.ndarray) -> float:
    """Largest distance (px) between each wanted corner and the nearest exported one."""
    return float(np.max(np.min(np.linalg.norm(got[None, :, :] - want[:, None, :], axis=2), axis=1)))


# ------------------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The small synthetic sequence (fx != fy, off-centre cx, a track missing on frame 0) and the
    bundled sample's ground truth, each exported once to USDZ and GLB."""
    tmp = tmp_path_factory.mktemp("ar")
    small = write_sequence(tmp / "small", n_frames=5, footage=False)
    out = {}
    for name, poses in (("small", Path(small)), ("sample", SAMPLE_POSES)):
        for fmt in ("usdz", "glb"):
            out[name, fmt] = export_for_ar(poses, tmp / f"{name}.{fmt}")
        out[name] = P.read_poses(poses)
    return out


@pytest.mark.blender
@pytest.mark.parametrize("name", ["small", "sample"])
def test_usdz_projection_and_sizes(exported, name):
    frames = exported[name]
    worst = 0.0
    for fp in five_frames(frames):
        got = usd_read(exported[name, "usdz"], fp.frame, fp.width, fp.height)
        want = expected(fp)
        assert set(want) <= set(got)
        for track, (corners, size) in want.items():
            # the proxy mesh keeps box_corners' vertex order: compare corner by corner
            worst = max(worst, float(np.abs(got[track][0] - corners).max()))
            np.testing.assert_allclose(got[track][1], size, atol=1e-4)
    assert worst < 0.5, worst


@pytest.mark.blender
@pytest.mark.parametrize("name", ["small", "sample"])
def test_glb_projection_and_sizes(exported, name):
    frames = exported[name]
    for fp in five_frames(frames):
        got, (fx, fy), K = glb_read(exported[name, "glb"], fp.frame)
        np.testing.assert_allclose(K, fp.K)
        np.testing.assert_allclose([fx, fy], [fp.K[0, 0], fp.K[1, 1]], rtol=1e-5)  # yfov + aspect carry fx, fy
        want = expected(fp)
        assert set(want) <= set(got)
        for track, (corners, size) in want.items():
            assert match_corners(got[track][0], corners) < 0.5
            np.testing.assert_allclose(np.sort(got[track][1]), np.sort(size), atol=1e-4)


@pytest.mark.blender
def test_files_pass_usd_validators_and_load_in_trimesh(exported):
    """USD's own validators (usdz package layout, stage metadata, material bindings, ...) find nothing,
    and a second glTF reader (trimesh) loads every proxy."""
    import trimesh
    from pxr import Usd, UsdValidation

    registry = UsdValidation.ValidationRegistry()
    validators = [registry.GetOrLoadValidatorByName(m.name) for m in registry.GetAllValidatorMetadata()]
    assert any("UsdzPackageValidator" in v.GetMetadata().name for v in validators)
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(exported["sample", "usdz"])))
    assert [e.GetMessage() for e in errors] == []
    scene = trimesh.load(str(exported["sample", "glb"]), force="scene")
    tracks = {i.track_id for fp in exported["sample"] for i in fp.instances}
    assert len([n for n in scene.graph.nodes_geometry]) == len(tracks)


@pytest.mark.blender
@pytest.mark.parametrize("fmt", ["usdz", "glb"])
def test_fused_world_exports_moving_camera_and_static_objects(tmp_path, fmt):
    """world.json (sequence fusion): the camera is animated along the solved path, the fused object is
    static in the world frame, and the projections still match every registered frame's poses."""
    from test_addon_world import N_FRAMES, UNREGISTERED, write_fused_run

    poses = Path(write_fused_run(tmp_path / "run"))
    path = export_for_ar(poses.with_name("world.json"), tmp_path / f"world.{fmt}")
    frames = P.read_poses(poses)
    cams, mugs = [], []
    for fp in frames:
        if fp.frame == UNREGISTERED:  # holds the previous camera; its poses are the frame's own estimate
            continue
        if fmt == "usdz":
            got = usd_read(path, fp.frame, fp.width, fp.height)
            for track, (corners, size) in expected(fp).items():
                assert np.abs(got[track][0] - corners).max() < 0.5
                np.testing.assert_allclose(got[track][1], size, atol=1e-4)
            from pxr import Usd, UsdGeom

            stage = Usd.Stage.Open(str(path))
            time = Usd.TimeCode(fp.frame)
            cache = UsdGeom.XformCache(time)
            prims = {p.GetName(): p for p in stage.Traverse()}
            cams.append(np.array(cache.GetLocalToWorldTransform(prims["LaPose_Camera"])))
            mugs.append(np.array(cache.GetLocalToWorldTransform(prims["mug_1"])))
        else:
            got, _, _ = glb_read(path, fp.frame)
            for track, (corners, size) in expected(fp).items():
                assert match_corners(got[track][0], corners) < 0.5
            glb = Glb(path)
            names = {n.name: i for i, n in enumerate(glb.g.nodes)}
            cams.append(glb.world(names["LaPose Camera"], fp.frame / 24.0))
            mugs.append(glb.world(names["mug 1"], fp.frame / 24.0))
    assert len(cams) == N_FRAMES - 1
    assert max(np.abs(c - cams[0]).max() for c in cams) > 0.05      # the camera moves
    assert max(np.abs(m - mugs[0]).max() for m in mugs) < 1e-5      # the fused mug does not


@pytest.mark.blender
def test_metadata_names_and_categories(exported):
    from pxr import Usd

    stage = Usd.Stage.Open(str(exported["sample", "usdz"]))
    usd = {int(p.GetAttribute("userProperties:lapose_track").Get(0)): str(p.GetAttribute(
        "userProperties:lapose_category").Get(0)) for p in stage.Traverse()
        if p.GetAttribute("userProperties:lapose_track")}
    truth = {i.track_id: i.category for fp in exported["sample"] for i in fp.instances}
    assert usd == truth
    glb = Glb(exported["sample", "glb"])
    nodes = {n.extras["lapose_track"]: n for n in glb.g.nodes if n.extras and "lapose_track" in n.extras}
    assert {t: n.extras["lapose_category"] for t, n in nodes.items()} == truth
    assert all(n.name == f"{truth[t]} {t}" for t, n in nodes.items())
    assert not any("lapose_frames" in (n.extras or {}) for n in glb.g.nodes)  # internal bookkeeping stays home


@pytest.mark.blender
def test_addon_button_exports_and_leaves_scene_as_it_was(lp, tmp_path):
    poses = write_sequence(tmp_path / "seq", n_frames=3, footage=False)
    assert bpy.ops.import_scene.lapose_poses(filepath=poses) == {"FINISHED"}
    proxies = lp.blender_io.proxies(bpy.context.scene)
    before = {t: dict(o[lp.blender_io.FRAMES_KEY].to_dict()) for t, o in proxies.items()}
    target = tmp_path / "scene.glb"
    assert bpy.ops.lapose.export_ar(filepath=str(tmp_path / "scene.usdz"), format="glb") == {"FINISHED"}
    assert target.is_file() and Glb(target).g.cameras
    assert {t: dict(o[lp.blender_io.FRAMES_KEY].to_dict()) for t, o in proxies.items()} == before
    # a second export does not silently replace the first
    with pytest.raises(RuntimeError, match="already exists"):
        bpy.ops.lapose.export_ar(filepath=str(target), format="glb")


def _bad_poses(tmp_path, **change) -> Path:
    frames = P.read_poses(SAMPLE_POSES)[:3]
    lines = [fp.to_json() for fp in frames]
    for rec in lines:
        for key, value in change.items():
            if value is None:
                rec.pop(key)
            else:
                rec[key] = value
    path = tmp_path / "poses.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    return path


@pytest.mark.parametrize("case, message", [
    ("no_objects", "no objects"), ("no_camera", "K"), ("missing_folder", "does not exist"),
    ("suffix", "does not end in .glb"), ("exists", "already exists"), ("missing_poses", "not found"),
    ("world_without_poses", "which does not exist")])
def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, capsys, case, message):
    poses, out = SAMPLE_POSES, tmp_path / "out.usdz"
    args = []
    if case == "no_objects":
        poses = _bad_poses(tmp_path, instances=[])
    elif case == "no_camera":
        poses = _bad_poses(tmp_path, K=None)
    elif case == "missing_folder":
        out = tmp_path / "nowhere" / "out.usdz"
    elif case == "suffix":
        args = ["--format", "glb"]
    elif case == "exists":
        out.write_bytes(b"keep me")
    elif case == "missing_poses":
        poses = tmp_path / "none.jsonl"
    elif case == "world_without_poses":
        poses = tmp_path / "shot.world.json"
        poses.write_text("{}")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["export", str(poses), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lapose: error:") and message in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    if case == "exists":
        assert out.read_bytes() == b"keep me"
