"""Procedural shape library of the six NOCS categories (trimesh, no Blender).

Every shape is built in its category's canonical NOCS frame and normalised (see
:func:`normalise_parts`):

* y up for all categories; the object stands on the plane ``y = -size_y/2``.
* bottle, bowl, can: surfaces of revolution about y.
* mug: revolved body about y, handle on the **+x** side in the plane z = 0 (the side the SPD
  re-centring formula assumes).  The frame origin is on the **body axis** (x = z = 0), not on
  the tight box of body + handle, and the scale makes the symmetric box ``2·max|xyz|`` unit
  diagonal: this is the frame the official SPD preparation re-centres CAMERA/REAL mugs to, so
  our mug labels and coord maps are already in the frame the LaPose losses expect
  (``mug_meta`` is then the identity, see docs/data_generator.md).
* camera: lens along **+z** (the camera looks towards +z), top (shutter, viewfinder) at +y.
* laptop: base in the xz plane, hinge along x at the back (−z), keyboard facing +y, the open
  screen facing **+z** (towards the user).
* All other shapes: centred on their tight box, unit box diagonal (``2·max|xyz|`` equals the
  tight extents then).

Shapes are drawn from ``SeedSequence([library_seed, split, category, index])``: train and
test pools come from different seed streams, so their instance sets are disjoint by
construction (ids differ, and so do the parameter vectors; tests check both).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np
import trimesh

from lapose.categories import CATEGORIES, category, mean_diagonal
from lapose.geometry.rotation import rot_x

#: Seed-stream code per split (part of every shape's seed, so pools never share a stream).
SPLIT_CODES: dict[str, int] = {"train": 1, "test": 2}
#: Default number of distinct shapes per category and split.
DEFAULT_POOL_SIZE: dict[str, int] = {"train": 200, "test": 25}
#: Roles of parts; the renderer picks a material per role.
ROLES: tuple[str, ...] = ("body", "handle", "lens", "glass", "detail", "screen", "keys", "label")
USER_MESH_EXTENSIONS: tuple[str, ...] = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")


@dataclass
class ShapePart:
    """One part of a shape: a mesh in the normalised NOCS frame and its material ``role``."""

    name: str
    role: str
    mesh: trimesh.Trimesh
    smooth: bool = False
    #: Render with the mesh's own material/texture/colours (``mesh.visual``) instead of a drawn look.
    own_look: bool = False


@dataclass
class Shape:
    """A normalised shape: parts in the NOCS frame, normalised extents ``size`` (unit norm)."""

    shape_id: str
    category: str
    parts: list[ShapePart]
    size: np.ndarray
    params: dict = field(default_factory=dict)
    #: Metric box diagonal (metres) suggested for this instance (the scene may jitter it).
    diagonal: float = 0.2

    def mesh(self) -> trimesh.Trimesh:
        """All parts as one mesh (NOCS frame)."""
        return trimesh.util.concatenate([p.mesh for p in self.parts])

    def fingerprint(self) -> str:
        """SHA-1 of the rounded vertex coordinates: equal only for identical geometry."""
        digest = hashlib.sha1()
        for part in self.parts:
            digest.update(np.round(part.mesh.vertices, 6).astype(np.float32).tobytes())
        return digest.hexdigest()


# --------------------------------------------------------------------------------------
# Mesh helpers
# --------------------------------------------------------------------------------------
_Y_UP = np.eye(4)
_Y_UP[:3, :3] = rot_x(-90.0)  # trimesh revolves about z; maps z → y


def _revolve(profile: list[tuple[float, float]], sections: int = 48) -> trimesh.Trimesh:
    """Closed surface of revolution of a (radius, height) profile about the y axis."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)
    mesh.apply_transform(_Y_UP)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _box(extents, centre) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64))
    mesh.apply_translation(np.asarray(centre, dtype=np.float64))
    return mesh


def _cylinder_z(radius: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0,
                sections: int = 40) -> trimesh.Trimesh:
    """Cylinder along z from z0 to z1 centred on (x, y)."""
    mesh = trimesh.creation.cylinder(radius=radius, height=abs(z1 - z0), sections=sections)
    mesh.apply_translation([x, y, (z0 + z1) / 2.0])
    return mesh


def _cylinder_y(radius: float, y0: float, y1: float, x: float = 0.0, z: float = 0.0,
                sections: int = 24) -> trimesh.Trimesh:
    mesh = trimesh.creation.cylinder(radius=radius, height=abs(y1 - y0), sections=sections)
    mesh.apply_transform(_Y_UP)
    mesh.apply_translation([x, (y0 + y1) / 2.0, z])
    return mesh


def _tube(path: np.ndarray, radius: float, sides: int = 16) -> trimesh.Trimesh:
    """Closed tube of circular cross-section along a path lying in the z = 0 plane."""
    path = np.asarray(path, dtype=np.float64)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.array([0.0, 0.0, 1.0])
    normal = np.cross(binormal, tangent)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    phi = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = (np.cos(phi)[None, :, None] * normal[:, None, :] + np.sin(phi)[None, :, None] * binormal)
    vertices = (path[:, None, :] + radius * ring).reshape(-1, 3)
    n = len(path)
    faces = []
    for i in range(n - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            c, d = a + sides, b + sides
            faces += [[a, b, d], [a, d, c]]
    # End caps (fans around the path end points).
    start, end = len(vertices), len(vertices) + 1
    vertices = np.vstack([vertices, path[0], path[-1]])
    for j in range(sides):
        faces.append([start, (j + 1) % sides, j])
        faces.append([end, (n - 1) * sides + j, (n - 1) * sides + (j + 1) % sides])
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


# --------------------------------------------------------------------------------------
# Category builders (arbitrary units; normalised afterwards)
# --------------------------------------------------------------------------------------
def _bottle(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(radius=rng.uniform(0.14, 0.3), shoulder=rng.uniform(0.42, 0.72), neck_ratio=rng.uniform(0.22, 0.45),
             neck_len=rng.uniform(0.1, 0.25), belly=rng.uniform(-0.12, 0.12), lip=rng.uniform(1.05, 1.25))
    r, hs = p["radius"], p["shoulder"]
    rn = r * p["neck_ratio"]
    hn = min(hs + p["neck_len"], 0.93)
    profile = [(0.0, 0.0), (0.92 * r, 0.0), (r, 0.025)]
    for y in np.linspace(0.05, hs, 8):  # body, with a slight belly or waist
        profile.append((r * (1 + p["belly"] * np.sin(np.pi * y / hs)), y))
    for s in np.linspace(0, 1, 10)[1:]:
        profile.append((r + (rn - r) * _smoothstep(s), hs + (hn - hs) * s))
    profile += [(rn, 0.965), (rn * p["lip"], 0.968), (rn * p["lip"], 1.0), (0.0, 1.0)]
    body = _revolve(profile)
    parts = [ShapePart("body", "body", body, smooth=True)]
    if rng.uniform() < 0.6:  # a label band on the body
        y0 = rng.uniform(0.1, 0.25) * hs
        y1 = y0 + rng.uniform(0.35, 0.6) * hs
        rl = r * (1 + p["belly"] * np.sin(np.pi * (y0 + y1) / 2 / hs)) * 1.012
        band = _revolve([(0.0, y0), (rl, y0), (rl, y1), (0.0, y1)])
        parts.append(ShapePart("label", "label", band, smooth=True))
    return parts, p


def _can(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(aspect=rng.uniform(1.1, 2.3), neck=rng.uniform(0.8, 0.92), rim=rng.uniform(0.02, 0.05))
    r, h = 0.5, 1.0 * p["aspect"]
    profile = [(0.0, 0.0), (0.86 * r, 0.0), (r, 0.04 * h), (r, 0.88 * h), (p["neck"] * r, 0.97 * h),
               (p["neck"] * r * 1.02, h), (p["neck"] * r * 0.94, h), (p["neck"] * r * 0.9, (1 - p["rim"]) * h),
               (0.0, (1 - p["rim"]) * h)]
    return [ShapePart("body", "body", _revolve(profile), smooth=True)], p


def _bowl(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(height=rng.uniform(0.55, 1.1), foot=rng.uniform(0.28, 0.5), power=rng.uniform(1.4, 3.2),
             thickness=rng.uniform(0.025, 0.055), flare=rng.uniform(0.0, 0.12))
    h, rf, t = p["height"], p["foot"], p["thickness"]
    foot_h = 0.05 * h
    ys = np.linspace(foot_h, h, 14)
    s = (ys - foot_h) / (h - foot_h)
    outer = rf + (1 - rf) * s ** (1 / p["power"]) + p["flare"] * s ** 4
    profile = [(0.0, 0.0), (rf, 0.0), (rf, foot_h)] + list(zip(outer, ys))
    inner_r = np.maximum(outer[::-1] - t, 0.0)
    inner_y = np.maximum(ys[::-1], foot_h + t)
    profile += [(outer[-1] - t, h)] + list(zip(inner_r[1:], inner_y[1:])) + [(0.0, foot_h + t)]
    return [ShapePart("body", "body", _revolve(profile, sections=56), smooth=True)], p


def _mug(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(aspect=rng.uniform(0.75, 1.4), taper=rng.uniform(0.82, 1.12), thickness=rng.uniform(0.03, 0.06),
             reach=rng.uniform(0.3, 0.6), handle_top=rng.uniform(0.68, 0.88), handle_bottom=rng.uniform(0.15, 0.35),
             handle_radius=rng.uniform(0.045, 0.085), handle_power=rng.uniform(0.6, 1.4))
    r_top = 0.5
    r_bot = r_top * p["taper"]
    h = 1.0 * p["aspect"]
    t = p["thickness"]
    profile = [(0.0, 0.0), (r_bot * 0.95, 0.0), (r_bot, 0.02 * h), (r_top, h), (r_top - t, h),
               (r_bot - t, 0.08 * h), (0.0, 0.08 * h)]
    body = _revolve(profile, sections=56)

    def wall(y):
        return r_bot + (r_top - r_bot) * np.clip(y / h, 0, 1)

    y1, y2 = p["handle_top"] * h, p["handle_bottom"] * h
    s = np.linspace(0, 1, 24)
    ys = y1 + (y2 - y1) * (1 - np.cos(np.pi * s)) / 2
    reach = p["reach"] * 2 * r_top
    xs = wall(ys) - 0.5 * t + reach * np.sin(np.pi * s) ** p["handle_power"]
    handle = _tube(np.stack([xs, ys, np.zeros_like(xs)], axis=1), p["handle_radius"] * h)
    return [ShapePart("body", "body", body, smooth=True), ShapePart("handle", "handle", handle, smooth=True)], p


def _camera(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(width=rng.uniform(1.0, 1.6), depth=rng.uniform(0.35, 0.7), lens_len=rng.uniform(0.25, 1.2),
             lens_radius=rng.uniform(0.22, 0.4), lens_dx=rng.uniform(-0.15, 0.15), hump=rng.uniform(0.0, 1.0),
             grip=rng.uniform(0.0, 1.0))
    w, hgt, d = p["width"], 1.0, p["depth"]
    rl, L = p["lens_radius"] * hgt, p["lens_len"] * hgt
    lx, ly = p["lens_dx"] * w, -0.05 * hgt
    parts = [ShapePart("body", "body", _box([w, hgt, d], [0, 0, 0]))]
    parts.append(ShapePart("lens", "lens", _cylinder_z(rl, d / 2, d / 2 + L, lx, ly), smooth=True))
    parts.append(ShapePart("ring", "detail", _cylinder_z(rl * 1.08, d / 2 + 0.7 * L, d / 2 + 0.85 * L, lx, ly),
                           smooth=True))
    parts.append(ShapePart("glass", "glass", _cylinder_z(rl * 0.8, d / 2 + L, d / 2 + L + 0.01, lx, ly),
                           smooth=True))
    if p["hump"] > 0.35:  # viewfinder hump
        hw, hh = 0.35 * w, 0.22 * hgt
        parts.append(ShapePart("hump", "body", _box([hw, hh, 0.8 * d], [lx, hgt / 2 + hh / 2, 0])))
    parts.append(ShapePart("shutter", "detail",
                           _cylinder_y(0.06 * hgt, hgt / 2, hgt / 2 + 0.06 * hgt, x=-0.33 * w, z=0.1 * d),
                           smooth=True))
    if p["grip"] > 0.4:
        parts.append(ShapePart("grip", "detail", _box([0.2 * w, 0.85 * hgt, 0.3 * d],
                                                      [-0.4 * w, -0.05 * hgt, d / 2 + 0.1 * d])))
    return parts, p


def _laptop(rng: np.random.Generator) -> tuple[list[ShapePart], dict]:
    p = dict(depth=rng.uniform(0.62, 0.8), base_t=rng.uniform(0.025, 0.05), lid_t=rng.uniform(0.015, 0.03),
             lid_ratio=rng.uniform(0.9, 1.0), opening=rng.uniform(75.0, 135.0))
    w, dz, tb, tl = 1.0, p["depth"], p["base_t"], p["lid_t"]
    dl = dz * p["lid_ratio"]
    parts = [ShapePart("base", "body", _box([w, tb, dz], [0, tb / 2, 0])),
             ShapePart("keys", "keys", _box([0.86 * w, 0.004, 0.45 * dz], [0, tb + 0.002, -0.12 * dz]))]
    # Lid built closed (lying on the base, screen facing down), then rotated about the hinge.
    lid = _box([w, tl, dl], [0, tb + tl / 2, -dz / 2 + dl / 2])
    screen = _box([0.9 * w, 0.004, 0.86 * dl], [0, tb - 0.002 + 0.0005, -dz / 2 + dl / 2])
    screen.apply_translation([0, 0.0, 0])
    hinge = np.array([0.0, tb, -dz / 2])
    T = np.eye(4)
    # Rotating the closed lid (pointing +z) by −opening about x lifts it to point +y (90°) and back.
    T[:3, :3] = rot_x(-p["opening"])
    T[:3, 3] = hinge - T[:3, :3] @ hinge
    lid.apply_transform(T)
    screen.apply_transform(T)
    parts += [ShapePart("lid", "body", lid), ShapePart("screen", "screen", screen)]
    return parts, p


_BUILDERS = {"bottle": _bottle, "bowl": _bowl, "camera": _camera, "can": _can, "laptop": _laptop, "mug": _mug}


# --------------------------------------------------------------------------------------
# Normalisation
# --------------------------------------------------------------------------------------
def frame_centre(vertices: np.ndarray, category_name: str) -> np.ndarray:
    """Origin of the NOCS frame in construction coordinates.

    Tight-box centre, except mugs: x and z on the body axis, estimated as SPD does for
    handle-at-+x models (body centre x = min x + (max z − min z)/2), y on the tight box.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre = (lo + hi) / 2.0
    if category_name == "mug":
        centre[0] = lo[0] + (hi[2] - lo[2]) / 2.0
    return centre


def normalise_parts(parts: list[ShapePart], category_name: str) -> np.ndarray:
    """Move ``parts`` into the normalised NOCS frame in place; returns normalised extents (unit norm).

    ``v ← (v − c)/‖2·max|v − c|‖``: for tight-box-centred shapes the symmetric extents
    ``2·max|v − c|`` are the tight extents, so this is "centre on the tight box, unit diagonal".
    """
    vertices = np.vstack([p.mesh.vertices for p in parts])
    centre = frame_centre(vertices, category_name)
    extents = 2.0 * np.abs(vertices - centre).max(axis=0)
    scale = float(np.linalg.norm(extents))
    if scale <= 0:
        raise ValueError("degenerate shape (zero extent)")
    for part in parts:
        part.mesh.apply_translation(-centre)
        part.mesh.apply_scale(1.0 / scale)
    return extents / scale


def make_shape(category_name: str, split: str, index: int, library_seed: int = 0) -> Shape:
    """Shape number ``index`` of the ``split`` pool of ``category_name`` (deterministic)."""
    cat = category(category_name)
    if split not in SPLIT_CODES:
        raise ValueError(f"split must be one of {', '.join(SPLIT_CODES)}, got {split!r}")
    if index < 0:
        raise ValueError(f"shape index must be >= 0, got {index}")
    seq = np.random.SeedSequence([int(library_seed), SPLIT_CODES[split], cat.index, int(index)])
    rng = np.random.default_rng(seq)
    parts, params = _BUILDERS[cat.name](rng)
    size = normalise_parts(parts, cat.name)
    diagonal = mean_diagonal(cat.name) * float(rng.uniform(0.8, 1.2))
    return Shape(f"{cat.name}_{split}_{index:04d}", cat.name, parts, size, params, diagonal)


def parse_shape_id(shape_id: str) -> tuple[str, str, int]:
    """``"mug_train_0007"`` → ("mug", "train", 7); raises ``ValueError`` for other ids."""
    try:
        name, split, number = shape_id.rsplit("_", 2)
        category(name)
        if split not in SPLIT_CODES:
            raise ValueError
        return name, split, int(number)
    except ValueError as exc:
        raise ValueError(f"{shape_id!r} is not a procedural shape id (<category>_<split>_<nnnn>)") from exc


def make_distractor(rng: np.random.Generator, index: int) -> Shape:
    """A simple non-category object (box, sphere, cylinder or capsule), normalised like the others."""
    kind = ["box", "sphere", "cylinder", "capsule"][int(rng.integers(4))]
    if kind == "box":
        mesh = trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3))
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    elif kind == "cylinder":
        mesh = _cylinder_y(rng.uniform(0.15, 0.5), 0.0, rng.uniform(0.3, 1.0), sections=32)
    else:
        mesh = trimesh.creation.capsule(height=rng.uniform(0.2, 0.8), radius=rng.uniform(0.1, 0.3))
        mesh.apply_transform(_Y_UP)
    parts = [ShapePart("body", "body", mesh, smooth=kind != "box")]
    size = normalise_parts(parts, "bottle")
    return Shape(f"distractor_{index}_{kind}", "distractor", parts, size, {"kind": kind},
                 float(rng.uniform(0.06, 0.16)))


# --------------------------------------------------------------------------------------
# User meshes
# --------------------------------------------------------------------------------------
#: Handle faces: centroid farther from the body axis than the body wall by this much (NOCS units,
#: unit box diagonal) on the +x side.
HANDLE_MARGIN = 0.02
#: Height bins of the body-radius profile used to find a mug handle.
_PROFILE_BINS = 24


def split_mug_handle(mesh: trimesh.Trimesh, margin: float = HANDLE_MARGIN) -> np.ndarray:
    """Boolean per face: True for the handle of a mug mesh in the normalised mug frame.

    Heuristic (a user mug arrives as one part): the body is (nearly) a surface of revolution
    about the y axis and the handle sticks out towards +x (the canonical frame).  The body
    radius profile r(y) is measured on the side away from the handle (vertices with x ≤ 0:
    the largest distance from the y axis per height bin, empty bins interpolated); a face is
    handle when its centroid lies at x > 0 and more than ``margin`` beyond r(y) from the axis.
    Handle faces that touch the wall (the last millimetres of the attachment) count as body.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    radial = np.hypot(v[:, 0], v[:, 2])
    back = v[:, 0] <= 0.0
    if back.sum() < 3:
        return np.zeros(len(mesh.faces), dtype=bool)
    lo, hi = v[:, 1].min(), v[:, 1].max()
    edges = np.linspace(lo, hi, _PROFILE_BINS + 1)
    which = np.clip(np.searchsorted(edges, v[back, 1], side="right") - 1, 0, _PROFILE_BINS - 1)
    profile = np.full(_PROFILE_BINS, np.nan)
    np.fmax.at(profile, which, radial[back])
    centres = (edges[:-1] + edges[1:]) / 2
    known = ~np.isnan(profile)
    # A bin's radius is the larger of its own and its neighbours' (long wall triangles span bins).
    profile = np.interp(centres, centres[known], profile[known])
    profile = np.maximum(profile, np.maximum(np.r_[profile[0], profile[:-1]], np.r_[profile[1:], profile[-1]]))
    c = v[mesh.faces].mean(axis=1)
    wall = np.interp(c[:, 1], centres, profile)
    return (c[:, 0] > 0.0) & (np.hypot(c[:, 0], c[:, 2]) > wall + margin)


def _has_own_look(mesh: trimesh.Trimesh) -> bool:
    """True when the file gave the mesh a texture, a material colour or vertex/face colours."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        return visual.material is not None
    return bool(getattr(visual, "defined", False))


def load_user_mesh(path: str | os.PathLike, category_name: str, diagonal: float | None = None,
                   keep_materials: bool = True) -> Shape:
    """Load a user mesh (obj/glb/ply/...) and normalise it like the procedural shapes.

    The mesh must already be in the category's canonical orientation (y up; mug handle
    towards +x; camera lens and laptop screen towards +z).  ``diagonal`` (metres) defaults to
    the category mean (:class:`~pipeline.synth.generate.ShapeLibrary` varies it ±20 % per
    instance, as for procedural shapes).  A mug is split into body and handle parts
    (:func:`split_mug_handle`), so its handle visibility is rendered like the procedural mugs';
    a mug with no handle found at +x is refused.  With ``keep_materials`` the file's
    material, texture or vertex colours are rendered (``ShapePart.own_look``).
    """
    cat = category(category_name)
    path = os.fspath(path)
    if os.path.splitext(path)[1].lower() not in USER_MESH_EXTENSIONS:
        raise ValueError(f"{path}: unsupported mesh type (use {', '.join(USER_MESH_EXTENSIONS)})")
    loaded = trimesh.load(path, force="mesh")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path}: contains no triangles")
    own = keep_materials and _has_own_look(loaded)
    parts = [ShapePart("body", "body", loaded, own_look=own)]
    size = normalise_parts(parts, cat.name)
    if cat.name == "mug":
        handle = split_mug_handle(loaded)
        if handle.sum() < 4:
            raise ValueError(f"{path}: no mug handle found on the +x side (mugs must stand y up with the handle "
                             f"towards +x)")
        parts = [ShapePart("body", "body", loaded.submesh([np.flatnonzero(~handle)], append=True), own_look=own),
                 ShapePart("handle", "handle", loaded.submesh([np.flatnonzero(handle)], append=True), own_look=own)]
    stem = os.path.splitext(os.path.basename(path))[0].replace(" ", "_")
    return Shape(f"{cat.name}_user_{stem}", cat.name, parts, size, {"path": path},
                 float(diagonal) if diagonal else mean_diagonal(cat.name))


def find_user_meshes(folder: str | os.PathLike) -> dict[str, list[str]]:
    """``folder/<category>/*.{obj,glb,ply,...}`` → {category: sorted paths}; raises for unknown sub-folders."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"mesh folder {folder!r} does not exist")
    found: dict[str, list[str]] = {}
    for name in sorted(os.listdir(folder)):
        sub = os.path.join(folder, name)
        if not os.path.isdir(sub):
            continue
        if name not in CATEGORIES:
            raise ValueError(f"mesh folder {sub!r}: sub-folders must be category names ({', '.join(CATEGORIES)})")
        paths = sorted(os.path.join(sub, f) for f in os.listdir(sub)
                       if os.path.splitext(f)[1].lower() in USER_MESH_EXTENSIONS)
        if paths:
            found[name] = paths
    if not found:
        raise ValueError(f"mesh folder {folder!r} has no <category>/<mesh> files")
    return found
