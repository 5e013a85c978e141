"""Scene descriptions for the generator: objects on a table, camera, lights, materials (no Blender).

A :class:`SceneSpec` holds everything the renderer needs, drawn from one
``numpy.random.Generator``, so a scene is a pure function of its seed.  World frame:
Blender's, z up, the table is the plane z = 0.  Object poses ``T_world_obj`` are rigid
(metres); the object's NOCS frame is scaled by its diagonal ``scale`` (``X = scale·R·x + t``).
Cameras are OpenCV camera-to-world transforms (:func:`lapose.geometry.look_at_cv`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from lapose.categories import CATEGORIES, category
from lapose.geometry.axes import invert_rigid, look_at_cv, make_transform
from lapose.geometry.boxes import posed_box_corners
from lapose.geometry.camera import REAL275, Intrinsics, project
from lapose.geometry.rotation import rot_x, rot_z

from . import appearance as looks
from .appearance import hsv as _hsv
from .shapes import Shape, make_distractor

#: Added to an instance id for the mug-handle parts in the object-index pass.
HANDLE_OFFSET = 128
#: Largest instance id (ids + HANDLE_OFFSET must stay below 255 = background).
MAX_INSTANCES = 100
PLANE_TEXTURES: tuple[str, ...] = ("noise", "checker", "voronoi", "wave", "bricks", "plain")
#: Sources of the varied preset's object looks (:attr:`SceneConfig.object_looks`).
OBJECT_LOOKS: tuple[str, ...] = ("scene", "object")


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn.  Distances in metres, angles in degrees."""

    intrinsics: Intrinsics = REAL275
    categories: tuple[str, ...] = CATEGORIES
    min_objects: int = 1
    max_objects: int = 5
    max_distractors: int = 2
    elevation_deg: tuple[float, float] = (18.0, 70.0)
    roll_deg: float = 6.0
    #: Extra distance factor over the smallest distance that frames every object.
    distance_factor: tuple[float, float] = (1.0, 1.5)
    #: Margin (pixels) every object box must keep from the image border.
    border_px: float = 4.0
    #: User images for the table texture (paths); empty = procedural textures only.
    backgrounds: tuple[str, ...] = ()
    #: Appearance preset (``pipeline.synth.appearance``): "plain" (the original look) or "varied".
    appearance: str = "plain"
    #: Intrinsics variety: each image's focal lengths are ``intrinsics``' × one factor drawn
    #: log-uniformly in [1/(1+j), 1+j] (same factor for fx and fy: the pixel aspect stays), and the
    #: principal point moves by up to ``principal_jitter`` × width/height.  0 = the one K for all.
    focal_jitter: float = 0.0
    principal_jitter: float = 0.0
    #: Where the varied preset's object looks come from: "scene" (drawn anew in every scene) or
    #: "object" (one look per shape, the same in every scene and sequence, as a user's own objects
    #: keep theirs; the scene's table, light, world and camera effects are those of "scene").
    object_looks: str = "scene"

    def __post_init__(self) -> None:
        if not 0.0 <= self.focal_jitter <= 2.0:
            raise ValueError(f"--focal-jitter must be in [0, 2], got {self.focal_jitter}")
        if not 0.0 <= self.principal_jitter <= 0.25:
            raise ValueError(f"--principal-jitter must be in [0, 0.25], got {self.principal_jitter}")
        if self.appearance not in looks.APPEARANCES:
            raise ValueError(f"appearance must be one of {', '.join(looks.APPEARANCES)}, got {self.appearance!r}")
        if self.object_looks not in OBJECT_LOOKS:
            raise ValueError(f"--object-looks must be one of {', '.join(OBJECT_LOOKS)}, got {self.object_looks!r}")
        if self.object_looks == "object" and self.appearance != "varied":
            raise ValueError("--object-looks object needs --appearance varied (it keeps each object's varied look)")
        if not 1 <= self.min_objects <= self.max_objects <= MAX_INSTANCES:
            raise ValueError(f"need 1 <= min_objects <= max_objects <= {MAX_INSTANCES}, "
                             f"got {self.min_objects}, {self.max_objects}")
        if self.max_distractors < 0:
            raise ValueError("max_distractors must be >= 0")
        if not self.categories:
            raise ValueError("at least one category is needed")
        for name in self.categories:
            category(name)
        lo, hi = self.elevation_deg
        if not 0.0 < lo <= hi < 90.0:
            raise ValueError(f"elevation range must lie in (0, 90) degrees, got {self.elevation_deg}")


@dataclass
class ObjectSpec:
    """One object: ``inst_id`` (mask value), ``cls_id`` 1..6 (0 = distractor), pose and looks."""

    inst_id: int
    cls_id: int
    shape: Shape
    T_world_obj: np.ndarray
    scale: float
    materials: dict[str, dict]

    @property
    def model_name(self) -> str:
        return self.shape.shape_id


@dataclass
class LightSpec:
    kind: str                 # 'SUN' or 'POINT'
    direction: np.ndarray     # SUN: unit vector towards the light; POINT: position (m)
    strength: float
    color: tuple[float, float, float]
    angle_deg: float = 2.0    # SUN softness
    radius_m: float = 0.1     # POINT: radius of the emitting sphere (soft shadows)


@dataclass
class SceneSpec:
    """A full scene: objects, one camera, lights, table and world."""

    intrinsics: Intrinsics
    objects: list[ObjectSpec]
    T_world_cam: np.ndarray
    lights: list[LightSpec]
    table: dict
    world: dict
    extra: dict = field(default_factory=dict)
    #: Post-render camera effects of the colour image (``appearance.apply_camera_effects``); None = clean.
    camera_effects: dict | None = None

    def object_pose_in_camera(self, obj: ObjectSpec, T_world_cam: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of ``obj`` in the OpenCV camera frame (t in metres)."""
        T = invert_rigid(self.T_world_cam if T_world_cam is None else T_world_cam) @ obj.T_world_obj
        return T[:3, :3], T[:3, 3]


# --------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------
def _material(rng, color=None, roughness=None, metallic=0.0) -> dict:
    if color is None:
        color = _hsv(rng.uniform(), rng.uniform(0.2, 0.9), rng.uniform(0.25, 0.95))
    return {"color": tuple(float(c) for c in color),
            "roughness": float(rng.uniform(0.15, 0.8) if roughness is None else roughness),
            "metallic": float(metallic)}


def object_materials(rng: np.random.Generator, category_name: str) -> dict[str, dict]:
    """Material per part role, with category-typical looks."""
    dark = lambda: _hsv(rng.uniform(), rng.uniform(0, 0.3), rng.uniform(0.03, 0.18))  # noqa: E731
    mats = {"body": _material(rng), "detail": _material(rng, dark(), 0.5), "label": _material(rng)}
    if category_name == "can":
        mats["body"] = _material(rng, metallic=float(rng.uniform() < 0.6), roughness=rng.uniform(0.2, 0.5))
    elif category_name == "camera":
        body = dark() if rng.uniform() < 0.75 else _hsv(0, 0, rng.uniform(0.5, 0.8))
        mats["body"] = _material(rng, body, rng.uniform(0.3, 0.7))
        mats["lens"] = _material(rng, dark(), rng.uniform(0.3, 0.6))
        mats["glass"] = _material(rng, _hsv(0.6, 0.3, 0.05), 0.05)
    elif category_name == "laptop":
        v = rng.choice([rng.uniform(0.03, 0.12), rng.uniform(0.45, 0.85)])
        mats["body"] = _material(rng, _hsv(rng.uniform(), rng.uniform(0, 0.15), v), rng.uniform(0.25, 0.6),
                                 metallic=float(rng.uniform() < 0.5))
        mats["keys"] = _material(rng, dark(), 0.6)
        screen_v = rng.uniform(0.01, 0.06)
        mats["screen"] = _material(rng, _hsv(0.6, 0.2, screen_v), 0.08)
    elif category_name == "mug":
        mats["handle"] = dict(mats["body"])
    elif category_name == "bottle":
        mats["body"] = _material(rng, roughness=rng.uniform(0.05, 0.4))
    return mats


def _table(rng: np.random.Generator, backgrounds: Sequence[str]) -> dict:
    kinds = list(PLANE_TEXTURES) + (["image"] * 2 if backgrounds else [])
    kind = kinds[int(rng.integers(len(kinds)))]
    h = rng.uniform()
    table = {"kind": kind,
             "color_a": _hsv(h, rng.uniform(0.0, 0.6), rng.uniform(0.15, 0.9)),
             "color_b": _hsv(h + rng.normal(0, 0.15), rng.uniform(0.0, 0.7), rng.uniform(0.05, 0.8)),
             "scale": float(rng.uniform(1.5, 12.0)),  # pattern repeats per metre
             "roughness": float(rng.uniform(0.3, 0.95)),
             "rotation_deg": float(rng.uniform(0, 360))}
    if kind == "image":
        table["image"] = str(backgrounds[int(rng.integers(len(backgrounds)))])
        table["image_tile_m"] = float(rng.uniform(0.5, 2.0))  # side of one repeat of the image, metres
    return table


def _lights(rng: np.random.Generator) -> tuple[list[LightSpec], dict]:
    elev, azim = np.radians(rng.uniform(25, 85)), rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    warm = rng.uniform(-0.08, 0.08)
    lights = [LightSpec("SUN", sun_dir, float(rng.uniform(1.5, 4.5)),
                        (1.0 + warm, 1.0, 1.0 - warm), float(rng.uniform(0.5, 12.0)))]
    if rng.uniform() < 0.5:
        pos = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(0.8, 2.0)])
        lights.append(LightSpec("POINT", pos, float(rng.uniform(50, 250)), _hsv(rng.uniform(), 0.1, 1.0)))
    world = {"color": _hsv(rng.uniform(), rng.uniform(0, 0.3), 1.0), "strength": float(rng.uniform(0.25, 1.0))}
    return lights, world


# --------------------------------------------------------------------------------------
# Placement and camera
# --------------------------------------------------------------------------------------
def _footprint(shape: Shape, scale: float) -> tuple[float, float]:
    """(radius about the object origin in the table plane, height of the origin above the table)."""
    v = np.vstack([p.mesh.vertices for p in shape.parts])
    radius = float(np.hypot(v[:, 0], v[:, 2]).max()) * scale
    return radius, float(-v[:, 1].min()) * scale


#: Object NOCS frame (y up) → world (z up): x stays, y → z, z → −y.
UPRIGHT = rot_x(90.0)


def place_objects(rng: np.random.Generator, shapes: Sequence[Shape], scales: Sequence[float],
                  gap: float = 0.01, max_tries: int = 200) -> list[np.ndarray]:
    """Upright, randomly turned, non-overlapping poses on the table (conservative footprint circles).

    Returns one 4×4 ``T_world_obj`` per shape that could be placed (shapes that do not fit after
    ``max_tries`` are skipped, so the result may be shorter).
    """
    placed: list[tuple[np.ndarray, float]] = []
    poses = []
    footprints = [_footprint(s, d) for s, d in zip(shapes, scales)]
    # Half-side of the square the objects are dropped in: about twice their total footprint area,
    # growing a little after every rejected try so that crowded scenes still fit.
    area = sum(np.pi * (r + gap) ** 2 for r, _ in footprints)
    spread = max(0.08, 0.5 * np.sqrt(2.0 * area))
    for (radius, lift) in footprints:
        for _ in range(max_tries):
            spread *= 1.01
            xy = rng.uniform(-spread, spread, 2)
            if all(np.linalg.norm(xy - q) > radius + r + gap for q, r in placed):
                placed.append((xy, radius))
                R = rot_z(rng.uniform(0, 360)) @ UPRIGHT
                poses.append(make_transform(R, [xy[0], xy[1], lift]))
                break
        else:
            poses.append(None)
    return poses


def boxes_in_view(objects: Sequence[ObjectSpec], T_world_cam: np.ndarray, intrinsics: Intrinsics,
                  border_px: float) -> bool:
    """True when every object's 3D box lies in front of the camera and inside the image."""
    T_cam_world = invert_rigid(T_world_cam)
    for obj in objects:
        T = T_cam_world @ obj.T_world_obj
        corners = posed_box_corners(T[:3, :3], T[:3, 3], obj.shape.size * obj.scale)
        if corners[:, 2].min() < 0.05:
            return False
        uv = project(corners, intrinsics.K)
        if (uv[:, 0].min() < border_px or uv[:, 1].min() < border_px
                or uv[:, 0].max() > intrinsics.width - 1 - border_px
                or uv[:, 1].max() > intrinsics.height - 1 - border_px):
            return False
    return True


def camera_pose(target: np.ndarray, distance: float, elevation_deg: float, azimuth_deg: float,
                roll_deg: float = 0.0) -> np.ndarray:
    """OpenCV camera-to-world transform on a sphere around ``target`` (z up), rolled about its axis."""
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    eye = np.asarray(target) + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    T = look_at_cv(eye, target)
    if roll_deg:
        T[:3, :3] = T[:3, :3] @ rot_z(roll_deg)
    return T


def frame_distance(objects: Sequence[ObjectSpec], target: np.ndarray, elevation: float, azimuth: float,
                   roll: float, intrinsics: Intrinsics, border_px: float, start: float = 0.25,
                   limit: float = 6.0) -> float | None:
    """Smallest distance (5 % steps from ``start``) at which :func:`boxes_in_view` holds, or None."""
    distance = start
    while distance < limit:
        if boxes_in_view(objects, camera_pose(target, distance, elevation, azimuth, roll), intrinsics, border_px):
            return distance
        distance *= 1.05
    return None


# --------------------------------------------------------------------------------------
# Whole scenes
# --------------------------------------------------------------------------------------
ShapeProvider = Callable[[str, np.random.Generator], Shape]


def sample_objects(rng: np.random.Generator, config: SceneConfig, shape_provider: ShapeProvider,
                   n_objects: int | None = None, categories: Sequence[str] | None = None) -> list[ObjectSpec]:
    """Draw category objects (and distractors) standing on the table without overlaps."""
    if categories is None:
        n = int(rng.integers(config.min_objects, config.max_objects + 1)) if n_objects is None else int(n_objects)
        categories = [config.categories[int(rng.integers(len(config.categories)))] for _ in range(n)]
    shapes = [shape_provider(name, rng) for name in categories]
    n_distractors = int(rng.integers(0, config.max_distractors + 1))
    shapes += [make_distractor(rng, k) for k in range(n_distractors)]
    scales = [s.diagonal for s in shapes]
    poses = place_objects(rng, shapes, scales)
    objects: list[ObjectSpec] = []
    next_id = 1
    for shape, scale, pose in zip(shapes, scales, poses):
        if pose is None:
            continue
        is_distractor = shape.category == "distractor"
        mats = ({"body": _material(rng)} if is_distractor else object_materials(rng, shape.category))
        objects.append(ObjectSpec(next_id, 0 if is_distractor else category(shape.category).class_id,
                                  shape, pose, float(scale), mats))
        next_id += 1
    if not any(o.cls_id for o in objects):
        raise RuntimeError("no category object could be placed")
    return objects


def look_target(objects: Sequence[ObjectSpec], rng: np.random.Generator) -> np.ndarray:
    """Point the camera aims at: the objects' centroid at mid-height, slightly jittered (metres)."""
    centres = np.array([o.T_world_obj[:3, 3] for o in objects])
    target = centres.mean(axis=0)
    target[2] = float(np.mean(centres[:, 2])) * 0.8
    return target + np.array([*rng.normal(0, 0.02, 2), 0.0])


def sample_scene(rng: np.random.Generator, config: SceneConfig, shape_provider: ShapeProvider,
                 n_objects: int | None = None, categories: Sequence[str] | None = None,
                 max_tries: int = 20) -> SceneSpec:
    """Draw a whole scene whose camera frames every object (raises ``RuntimeError`` if it cannot)."""
    # The varied looks come from a stream of their own: the same seed gives the same objects,
    # poses and camera in every appearance preset (and "plain" draws exactly what it always did).
    look_rng = rng.spawn(1)[0] if config.appearance != "plain" else None
    intrinsics = image_intrinsics(rng.spawn(1)[0], config) if config.focal_jitter or config.principal_jitter \
        else config.intrinsics
    objects = sample_objects(rng, config, shape_provider, n_objects, categories)
    target = look_target(objects, rng)
    for _ in range(max_tries):
        elevation = rng.uniform(*config.elevation_deg)
        azimuth = rng.uniform(0, 360)
        roll = rng.uniform(-config.roll_deg, config.roll_deg)
        distance = frame_distance(objects, target, elevation, azimuth, roll, intrinsics, config.border_px)
        if distance is None:
            continue
        farther = distance * rng.uniform(*config.distance_factor)
        T_world_cam = camera_pose(target, farther, elevation, azimuth, roll)
        if boxes_in_view(objects, T_world_cam, intrinsics, config.border_px):
            distance = farther
        else:  # moving back can push a near object out at the bottom edge: keep the framing distance
            T_world_cam = camera_pose(target, distance, elevation, azimuth, roll)
        lights, world = _lights(rng)
        spec = SceneSpec(intrinsics, objects, T_world_cam, lights, _table(rng, config.backgrounds), world,
                         extra={"camera": {"target": target.tolist(), "distance": float(distance),
                                           "elevation_deg": float(elevation), "azimuth_deg": float(azimuth),
                                           "roll_deg": float(roll)}})
        if config.appearance == "varied":
            vary_appearance(spec, look_rng, config.backgrounds, config.object_looks)
        return spec
    raise RuntimeError("could not find a camera that frames every object")


def image_intrinsics(rng: np.random.Generator, config: SceneConfig) -> Intrinsics:
    """One image's intrinsics under ``config``'s focal and principal-point jitter (same image size)."""
    base, j, p = config.intrinsics, config.focal_jitter, config.principal_jitter
    factor = float(np.exp(rng.uniform(-np.log1p(j), np.log1p(j))))
    du, dv = rng.uniform(-p, p, 2) * (base.width, base.height)
    return Intrinsics(base.fx * factor, base.fy * factor, base.cx + float(du), base.cy + float(dv),
                      base.width, base.height)


def object_look_rng(shape: Shape) -> np.random.Generator:
    """The look stream of one shape under ``object_looks="object"``: keyed by its geometry
    (:meth:`Shape.fingerprint`), so the same object gets the same look in every scene."""
    return np.random.default_rng(np.random.SeedSequence([int(shape.fingerprint()[:16], 16), 6007]))


def vary_appearance(spec: SceneSpec, rng: np.random.Generator, backgrounds: Sequence[str] = (),
                    object_looks: str = "scene") -> None:
    """Replace the plain looks of ``spec`` (materials, table, lights, world) by varied ones, in place,
    and add post-render camera effects (``pipeline.synth.appearance``).  ``object_looks``: see
    :attr:`SceneConfig.object_looks`."""
    photos, hdris = looks.photo_library(), looks.hdri_library()
    for obj in spec.objects:
        # Drawn from the scene's stream in both modes, so the table, light and effects below stay the same.
        obj.materials = looks.varied_object_materials(rng, obj.shape, photos)
        if object_looks == "object":
            obj.materials = looks.varied_object_materials(object_look_rng(obj.shape), obj.shape, photos)
    spec.table = looks.varied_table(rng, photos, backgrounds, spec.table)
    lights, spec.world = looks.varied_lights(rng, hdris)
    spec.lights = [LightSpec(**light) for light in lights]
    spec.camera_effects = looks.sample_camera_effects(rng)
