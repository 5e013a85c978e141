"""User meshes (``--meshes``): mug handle split, ±20 % size variation, the mesh's own materials."""
import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree
from synth_testkit import HAS_BPY, SMALL_CAMERA

from lapose.categories import mean_diagonal
from lapose.formats import nocs_dataset as nd
from lapose.geometry.axes import make_transform
from pipeline.synth.generate import GenerateConfig, ShapeLibrary
from pipeline.synth.scene import UPRIGHT, LightSpec, ObjectSpec, SceneSpec, camera_pose, object_materials
from pipeline.synth.shapes import load_user_mesh, make_shape


def _one_part_mug(index: int = 1, split: str = "test") -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """(the whole procedural mug as one mesh, its handle alone), both in the normalised frame."""
    mug = make_shape("mug", split, index)
    handle = next(p for p in mug.parts if p.role == "handle").mesh
    return trimesh.util.concatenate([p.mesh for p in mug.parts]), handle


def _write_mug(folder, name="mug_a.obj", mesh=None):
    (folder / "mug").mkdir(parents=True, exist_ok=True)
    path = folder / "mug" / name
    (mesh if mesh is not None else _one_part_mug()[0]).export(path)
    return path


@pytest.mark.parametrize("index", [0, 3, 7])
def test_a_one_part_user_mug_is_split_into_body_and_handle(tmp_path, index):
    whole, handle = _one_part_mug(index, "train")
    whole.export(tmp_path / "mug.obj")
    shape = load_user_mesh(tmp_path / "mug.obj", "mug")
    assert [p.role for p in shape.parts] == ["body", "handle"]
    found = shape.parts[1].mesh
    # Faces are matched by their centroids (the exported file keeps the geometry exactly).
    precision = np.mean(cKDTree(handle.triangles_center).query(found.triangles_center)[0] < 1e-6)
    recall = np.mean(cKDTree(found.triangles_center).query(handle.triangles_center)[0] < 1e-6)
    assert precision >= 0.98, "no body face is taken for the handle"
    assert recall >= 0.75, "the handle is found, all but its attachment to the wall"
    assert len(shape.parts[0].mesh.faces) + len(found.faces) == len(whole.faces)


def test_a_user_mug_without_a_handle_at_plus_x_is_refused(tmp_path):
    body = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # y up
    body.export(tmp_path / "cup.obj")
    with pytest.raises(ValueError, match="no mug handle found"):
        load_user_mesh(tmp_path / "cup.obj", "mug")
    load_user_mesh(tmp_path / "cup.obj", "can")  # other categories have no handle to find


def test_user_meshes_vary_in_size_like_procedural_shapes(tmp_path):
    _write_mug(tmp_path)
    library = ShapeLibrary("train", 10, meshes=str(tmp_path))
    rng = np.random.default_rng(0)
    diagonals = np.array([library("mug", rng).diagonal for _ in range(200)]) / mean_diagonal("mug")
    assert 0.8 <= diagonals.min() < 0.84 and 1.16 < diagonals.max() <= 1.2
    assert abs(diagonals.mean() - 1.0) < 0.03
    assert len(library._loaded) == 1, "the file is loaded once"


def test_user_mesh_settings_are_recorded():
    assert "user_meshes" not in GenerateConfig(out="x", images=1).fingerprint()
    recorded = GenerateConfig(out="x", images=1, meshes="m", mesh_materials=False).fingerprint()["user_meshes"]
    assert recorded == {"version": 2, "materials": False}


def _coloured_mug(tmp_path):
    """The test mug with blue faces (PLY) and with a half red, half green texture wrapped round it (GLB)."""
    whole, _ = _one_part_mug()
    blue = whole.copy()
    blue.visual = trimesh.visual.ColorVisuals(blue, face_colors=np.tile([20, 40, 230, 255], (len(blue.faces), 1)))
    texture = np.zeros((8, 16, 3), np.uint8)
    texture[:, :8] = (230, 20, 20)
    texture[:, 8:] = (20, 200, 20)
    v = whole.vertices
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5, v[:, 1] + 0.5], axis=1)
    textured = trimesh.Trimesh(v, whole.faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture)))
    _write_mug(tmp_path / "obj", "tex.obj", textured)  # OBJ + MTL + PNG: map_Kd replaces trimesh's grey Kd
    return _write_mug(tmp_path / "blue", "blue.ply", blue), _write_mug(tmp_path / "tex", "tex.glb", textured)


def test_own_materials_are_kept_or_dropped(tmp_path):
    blue, textured = _coloured_mug(tmp_path)
    assert all(p.own_look for p in load_user_mesh(blue, "mug").parts)
    assert all(p.own_look for p in load_user_mesh(textured, "mug").parts)
    assert not any(p.own_look for p in load_user_mesh(blue, "mug", keep_materials=False).parts)
    plain = _write_mug(tmp_path / "plain")
    assert not any(p.own_look for p in load_user_mesh(plain, "mug").parts), "no material in the file: drawn looks"


# --------------------------------------------------------------------------------------
# Rendered
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def renderer(tmp_path_factory):
    if not HAS_BPY:
        pytest.skip("bpy is not installed")
    from pipeline.synth.render import RenderConfig, Renderer

    return Renderer(RenderConfig(samples=1, denoise=False, threads=1, min_label_pixels=16),
                    str(tmp_path_factory.mktemp("staging")))


def _scene(shape, azimuth_deg: float) -> SceneSpec:
    scale = 0.15
    lift = -scale * shape.mesh().vertices[:, 1].min()
    obj = ObjectSpec(1, 6, shape, make_transform(UPRIGHT, [0.0, 0.0, lift]), scale,
                     object_materials(np.random.default_rng(3), "mug"))
    T_world_cam = camera_pose(np.array([0.0, 0.0, lift]), 0.6, 20.0, azimuth_deg)
    return SceneSpec(SMALL_CAMERA, [obj], T_world_cam, [LightSpec("SUN", np.array([0.3, 0.2, 0.9]), 3.0, (1, 1, 1))],
                     {"kind": "plain", "color_a": (0.5, 0.5, 0.5), "color_b": (0.2, 0.2, 0.2), "scale": 1.0,
                      "roughness": 0.5, "rotation_deg": 0.0}, {"color": (1.0, 1.0, 1.0), "strength": 0.5})


@pytest.mark.blender
@pytest.mark.parametrize("azimuth, visible", [(0.0, 1), (180.0, 0)])
def test_user_mug_handle_visibility_follows_the_render(renderer, tmp_path, azimuth, visible):
    shape = load_user_mesh(_write_mug(tmp_path), "mug")
    renderer.build(_scene(shape, azimuth))
    renderer.render_to_prefix(str(tmp_path / "0000"))
    label = nd.read_label(tmp_path / "0000_label.pkl")
    assert label["model_list"] == ["mug_user_mug_a"] and int(label["handle_visibility"][0]) == visible


@pytest.mark.blender
def test_user_mesh_colours_and_textures_are_rendered(renderer, tmp_path):
    blue, textured = _coloured_mug(tmp_path)

    def mug_pixels(shape, azimuth=90.0):
        renderer.build(_scene(shape, azimuth))
        renderer.render_to_prefix(str(tmp_path / "0000"))
        rgb = nd.read_color(tmp_path / "0000_color.png").astype(float)
        return rgb[nd.read_mask(tmp_path / "0000_mask.png") == 1]

    pixels = mug_pixels(load_user_mesh(blue, "mug"))
    assert np.median(pixels[:, 2]) > 2 * np.median(pixels[:, 0]) + 10, "face colours: a blue mug"
    drawn = mug_pixels(load_user_mesh(blue, "mug", keep_materials=False))
    assert not np.median(drawn[:, 2]) > 2 * np.median(drawn[:, 0]) + 10, "random look: not the file's blue"
    # Texture on the file's UVs: one half of the wrap red, the other green; seen from the side, both.
    pixels = mug_pixels(load_user_mesh(textured, "mug"), azimuth=0.0)
    red = (pixels[:, 0] > 1.5 * pixels[:, 1] + 10).mean()
    green = (pixels[:, 1] > 1.5 * pixels[:, 0] + 10).mean()
    assert red > 0.1 and green > 0.1, (red, green)
    obj_pixels = mug_pixels(load_user_mesh(tmp_path / "obj" / "mug" / "tex.obj", "mug"), azimuth=0.0)
    # trimesh writes its grey default (0.4) as the OBJ's Kd and the GLB's baseColorFactor: glTF multiplies
    # the texture by the factor, OBJ's map_Kd replaces Kd, so the OBJ mug is the brighter one.
    assert np.median(obj_pixels.max(axis=1)) > 1.5 * np.median(pixels.max(axis=1)), "OBJ texture darkened by Kd"
    assert (obj_pixels[:, 0] > 1.5 * obj_pixels[:, 1] + 10).mean() > 0.1
