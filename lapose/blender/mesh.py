"""Building Blender meshes from numpy triangle arrays (the fast data API, no ``bpy.ops``)."""
from __future__ import annotations

import numpy as np


def mesh_from_triangles(bpy, name: str, vertices: np.ndarray, faces: np.ndarray, *, validate: bool = False):
    """A new ``bpy.types.Mesh`` from (V, 3) vertices (mesh units) and (F, 3) triangle indices.

    ``bpy`` is the Blender module of the caller.  ``loop_total`` is derived by Blender from
    ``loop_start``, so it is not set.  With ``validate`` the mesh is checked and repaired
    by ``Mesh.validate``.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.int32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) triangles, got {v.shape} and {f.shape}")
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(v))
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.loops.add(f.size)
    mesh.loops.foreach_set("vertex_index", f.ravel())
    mesh.polygons.add(len(f))
    mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    if validate:
        mesh.validate()
    return mesh
