import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from lapose.blender.mesh import mesh_from_triangles  # noqa: E402

pytestmark = pytest.mark.blender


def test_mesh_from_triangles_keeps_vertices_and_faces():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    mesh = mesh_from_triangles(bpy, "tetra", vertices, faces, validate=True)
    try:
        co = np.zeros(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        assert np.allclose(co.reshape(-1, 3), vertices)
        assert [tuple(p.vertices) for p in mesh.polygons] == [tuple(f) for f in faces]
        assert len(mesh.edges) == 6
    finally:
        bpy.data.meshes.remove(mesh)


def test_mesh_from_triangles_rejects_quads():
    with pytest.raises(ValueError, match="triangles"):
        mesh_from_triangles(bpy, "bad", np.zeros((4, 3)), np.array([[0, 1, 2, 3]]))
