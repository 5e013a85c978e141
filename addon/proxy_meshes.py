"""Category proxy meshes (numpy only): simple recognisable shapes in the NOCS frame.

Each mesh is expressed in the category-canonical frame (y up, as NOCS) and normalised as the
NOCS convention prescribes (``lapose.geometry.normalise_points``: centred on its tight box, unit
box diagonal).  ``unit_box`` is the default proxy: a box of extents (1, 1, 1) that the importer
scales to the predicted size.

``lapose addon build`` stores one shape per category from the data generator's shape library
next to this module (``proxy_meshes.npz``, read-only data); those are used when present, so the
proxies are normalised exactly as the generator's objects.  The procedural shapes below are the
fallback when the generator was not importable at build time.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ._lapose.geometry import box_corners, normalise_points

_BOX_FACES = np.array([  # corners ordered as lapose.geometry.box_corners: bits (x, y, z), + first
    [0, 1, 3], [0, 3, 2],   # x = +½
    [4, 6, 7], [4, 7, 5],   # x = −½
    [0, 4, 5], [0, 5, 1],   # y = +½
    [2, 3, 7], [2, 7, 6],   # y = −½
    [0, 2, 6], [0, 6, 4],   # z = +½
    [1, 5, 7], [1, 7, 3],   # z = −½
], dtype=np.int64)


def _box(centre, size) -> tuple[np.ndarray, np.ndarray]:
    v = box_corners(np.asarray(size, dtype=np.float64)) + np.asarray(centre, dtype=np.float64)
    return v, _BOX_FACES.copy()


def unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) triangles of an axis-aligned box with extents 1, centred."""
    return _box((0, 0, 0), (1, 1, 1))


def _lathe(profile: np.ndarray, segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about +y of a (n, 2) (radius, y) profile, closed at both ends."""
    profile = np.asarray(profile, dtype=np.float64)
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    verts = [np.stack([r * ring[:, 0], np.full(segments, y), r * ring[:, 1]], 1) for r, y in profile]
    v = np.concatenate(verts + [[[0, profile[0, 1], 0]], [[0, profile[-1, 1], 0]]])
    faces = []
    n = len(profile)
    for i in range(n - 1):
        for j in range(segments):
            a0, a1 = i * segments + j, i * segments + (j + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [[a0, b0, b1], [a0, b1, a1]]
    bottom, top = n * segments, n * segments + 1
    for j in range(segments):
        faces.append([bottom, (j + 1) % segments, j])
        k = (n - 1) * segments
        faces.append([top, k + j, k + (j + 1) % segments])
    return v, np.asarray(faces, dtype=np.int64)


def _torus_arc(centre, radius, tube, start, stop, segments=12, sides=8):
    """Tube along an arc in the x-y plane (for a mug handle), closed at the ends by caps."""
    u = np.linspace(start, stop, segments)
    w = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    verts = []
    for a in u:
        c = np.array([np.cos(a), np.sin(a), 0.0])
        for b in w:
            p = (radius + tube * np.cos(b)) * c + np.array([0, 0, tube * np.sin(b)])
            verts.append(p + centre)
    faces = []
    for i in range(segments - 1):
        for j in range(sides):
            a0, a1 = i * sides + j, i * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            faces += [[a0, b0, b1], [a0, b1, a1]]
    for j in range(1, sides - 1):
        faces.append([0, j + 1, j])
        k = (segments - 1) * sides
        faces.append([k, k + j, k + j + 1])
    return np.asarray(verts), np.asarray(faces, dtype=np.int64)


def _merge(parts):
    verts, faces, offset = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _raw_category_mesh(category: str):
    if category == "bottle":
        return _lathe([[0.35, 0.0], [0.4, 0.05], [0.4, 0.6], [0.3, 0.75], [0.13, 0.85], [0.13, 1.0]])
    if category == "bowl":
        return _lathe([[0.25, 0.0], [0.35, 0.05], [0.48, 0.2], [0.5, 0.4], [0.46, 0.4], [0.3, 0.12], [0.0, 0.1]])
    if category == "can":
        return _lathe([[0.42, 0.0], [0.46, 0.04], [0.46, 0.96], [0.42, 1.0]])
    if category == "mug":
        body = _lathe([[0.38, 0.0], [0.4, 0.02], [0.4, 0.9]])
        handle = _torus_arc(np.array([0.4, 0.45, 0.0]), 0.22, 0.05, -np.pi / 2, np.pi / 2)
        return _merge([body, handle])
    if category == "camera":
        body = _box((0, 0, 0), (1.0, 0.65, 0.45))
        lens_v, lens_f = _lathe([[0.22, 0.0], [0.22, 0.35], [0.18, 0.4]], 24)
        lens_v = lens_v[:, [0, 2, 1]] * np.array([1, 1, 1]) + np.array([0.1, -0.02, 0.225])  # points +z
        grip = _box((-0.42, 0.0, 0.05), (0.16, 0.6, 0.55))
        return _merge([body, (lens_v, lens_f[:, ::-1]), grip])
    if category == "laptop":
        base = _box((0, 0.02, 0.0), (1.0, 0.04, 0.7))
        # Screen hinged at the back edge (z = −0.35), opened ~110° from the base.
        sv, sf = _box((0, 0.35, 0.0), (1.0, 0.7, 0.03))
        ang = np.radians(-20.0)
        rot = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
        sv = (sv @ rot.T) + np.array([0, 0.04, -0.35])
        return _merge([base, (sv, sf)])
    raise ValueError(f"no proxy mesh for category {category!r}")


GENERATOR_MESHES = Path(__file__).with_name("proxy_meshes.npz")


def category_mesh(category: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) triangles of the category proxy, NOCS-normalised (unit diagonal)."""
    if GENERATOR_MESHES.is_file():
        with np.load(GENERATOR_MESHES, allow_pickle=False) as data:
            if f"{category}_vertices" in data:
                return np.asarray(data[f"{category}_vertices"]), np.asarray(data[f"{category}_faces"])
    v, f = _raw_category_mesh(category)
    v, _, _ = normalise_points(v)
    return v, f


def proxy_model_name(category: str, shape: str = "MESH") -> str:
    """Model name of a proxy in NOCS-layout labels: the generator's shape id when the proxy is one."""
    if shape == "MESH" and GENERATOR_MESHES.is_file():
        with np.load(GENERATOR_MESHES, allow_pickle=False) as data:
            key = f"{category}_shape_id"
            if key in data:
                return str(data[key])
    return f"lapose_{'box' if shape == 'BOX' else 'proxy'}_{category}"


def proxy_geometry(category: str, shape: str = "MESH") -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of the proxy ``shape`` ('MESH' or 'BOX') of ``category``."""
    return category_mesh(category) if shape == "MESH" else unit_box()


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int = 1024, seed: int = 0) -> np.ndarray:
    """(count, 3) points drawn uniformly by area on the triangle mesh (deterministic for a seed)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    a, b = rng.random((2, count, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    return t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
