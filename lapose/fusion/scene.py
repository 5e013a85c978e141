"""Sequence fusion: one world pose per static object from its per-frame LaPose estimates.

Inputs are the camera path of structure from motion (camera-to-world, OpenCV axes, in the
reconstruction's arbitrary unit) and, per track, its per-frame scale-free estimates
(R, t_norm, s_norm) with the scale net's d and the predicted σ².  Steps:

1. **Centre and scale-free size** (:func:`~.averaging.fit_centre`): the object's centre X and
   its scale D in reconstruction units, from Cᵢ + D·R_wcᵢ·t_normᵢ ≈ X over the views.
2. **Rotation**: robust weighted average of R_wcᵢ·Rᵢ; for bottle, bowl and can only the y axis
   is averaged (:func:`~.averaging.symmetric_rotation_mean`).
3. **Shape**: the weighted per-axis median of s_norm.
4. **Static or moving**: a track whose views disagree beyond the thresholds of
   :class:`FusionConfig` (median centre residual in object sizes, median rotation residual)
   is moving and keeps its per-frame poses.
5. **Support plane** (:mod:`.plane`, when the reconstruction's points are given): the table
   under the objects.  A static object whose y axis is within ``upright_deg`` of its normal is
   stood upright on it, and (``size_from_contact``, off by default) its scale D becomes twice
   its centre's height above the plane over its s_norm height.
6. **Metric scale, one for the scene** (:func:`scene_scale`): every static object says how many
   metres one reconstruction unit is (its metric d / its D); user-given sizes outrank the
   scale net, which outranks category means; the weighted median of the best-ranked wins.
7. **World frame** (:func:`world_alignment`): z up along the support plane's normal (else the
   static objects' mean y axis, the NOCS up; the cameras' mean up when there is no object),
   origin on the plane under the objects, x along the first camera's right.  Metres.

Every view is weighted by ``1/σ²`` (the model's own predicted uncertainty), relative to the
track's median and clipped to [1/10, 10] so no single view dominates.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lapose.categories import is_symmetric
from lapose.geometry.rotation import geodesic_angle_deg

from .averaging import (fit_centre, minimal_rotation, robust_axis_mean, robust_rotation_mean, symmetric_rotation_mean,
                        weighted_median)
from .plane import Plane, support_plane

#: Order of the metric-scale sources, most trusted first (``scene_scale``).
SCALE_SOURCES: tuple[str, ...] = ("track_size", "object_size", "scale_net", "category_mean")


@dataclass(frozen=True)
class FusionConfig:
    """Fusion settings.

    ``moving_centre``: a track whose median centre residual (t_norm units: fractions of its
    size) exceeds this is moving; ``moving_rotation_deg``: likewise for the median rotation
    residual (y axis only for symmetric categories).  Set from measurement on static
    objects (docs/benchmarks.md, "Sequence fusion").  ``min_views``: fewer registered views
    leave a track per-frame.  ``depth_weight``: weight of along-ray (depth) errors against
    across-ray errors in the centre fit.  ``upright_deg``: objects whose fused y axis is within
    this of the support plane's normal are stood on it (0: never); ``size_from_contact``: their
    scale then comes from their height above the plane (off: on the bundled sample it made the
    sizes worse than the views' depths, docs/benchmarks.md).
    """

    moving_centre: float = 0.15
    moving_rotation_deg: float = 60.0
    min_views: int = 3
    depth_weight: float = 0.05
    upright_deg: float = 30.0
    size_from_contact: bool = False


@dataclass
class TrackViews:
    """The registered views of one track: frame indices (N,), camera-to-world (N, 4, 4) in
    reconstruction units, per-frame R (N, 3, 3) object→camera, t_norm (N, 3), s_norm (N, 3),
    the scale net's d (N,) in metres (NaN: none) and σ² (N,) (NaN: none)."""

    track_id: int
    category: str
    frames: np.ndarray
    T_world_cam: np.ndarray
    R: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d: np.ndarray
    sigma2: np.ndarray


@dataclass
class FusedTrack:
    """A fused track in reconstruction units: rotation object→world, centre X, scale D, shape s_norm.

    ``static`` False means moving (or too few views): the track keeps its per-frame poses and
    ``reason`` says why.  Residuals are per view, in the order of the input frames.
    """

    track_id: int
    category: str
    frames: np.ndarray
    R_world: np.ndarray
    X: np.ndarray
    D: float
    s_norm: np.ndarray
    centre_residual: np.ndarray
    rotation_residual_deg: np.ndarray
    weights: np.ndarray
    static: bool
    reason: str = ""
    #: Stood upright on the support plane (rotation snapped, scale from the contact when asked).
    upright: bool = False
    #: The scale from the views' depths (step 1), kept when the contact gave ``D``.
    D_depth: float = float("nan")

    def summary(self) -> dict:
        """JSON-able residual statistics (for world.json and the manifest)."""
        out = {"views": int(len(self.frames)), "static": bool(self.static), "reason": self.reason,
               "median_centre_residual": round(float(np.median(self.centre_residual)), 5),
               "median_rotation_residual_deg": round(float(np.median(self.rotation_residual_deg)), 4),
               "upright_on_plane": bool(self.upright)}
        if np.isfinite(self.D_depth):
            out["size_from"] = "plane contact"
            out["contact_over_depth_scale"] = round(float(self.D / self.D_depth), 4)
        return out


def view_weights(sigma2: np.ndarray) -> np.ndarray:
    """Per-view weights 1/σ², relative to the median and clipped to [0.1, 10]; 1 where σ² is unknown."""
    sigma2 = np.asarray(sigma2, dtype=np.float64).reshape(-1)
    good = np.isfinite(sigma2) & (sigma2 > 0)
    w = np.ones(len(sigma2))
    if good.any():
        w[good] = np.clip(np.median(sigma2[good]) / sigma2[good], 0.1, 10.0)
    return w


def fuse_track(views: TrackViews, config: FusionConfig = FusionConfig()) -> FusedTrack:
    """Fuse one track's registered views (see the module docstring)."""
    n = len(views.frames)
    R_cw = views.T_world_cam[:, :3, :3]
    centres = views.T_world_cam[:, :3, 3]
    weights = view_weights(views.sigma2)
    R_world_views = R_cw @ views.R
    if n == 0:
        raise ValueError(f"track {views.track_id} has no registered view")
    offsets = np.einsum("nij,nj->ni", R_cw, views.t_norm)
    X, D, centre_residual = fit_centre(centres, offsets, weights, config.depth_weight)
    symmetric = is_symmetric(views.category)
    if symmetric:
        R_world, rot_residual = symmetric_rotation_mean(R_world_views, weights)
    else:
        R_world, rot_residual = robust_rotation_mean(R_world_views, weights)
    good_s = np.all(np.isfinite(views.s_norm) & (views.s_norm > 0), axis=1)
    s_norm = np.array([weighted_median(views.s_norm[good_s, k], weights[good_s]) for k in range(3)]) \
        if good_s.any() else np.full(3, np.nan)
    static, reason = True, ""
    if n < config.min_views:
        static, reason = False, f"only {n} registered view(s) (fusion needs {config.min_views})"
    elif not D > 0:
        static, reason = False, "the views do not agree on a centre in front of the cameras"
    elif float(np.median(centre_residual)) > config.moving_centre:
        static, reason = False, (f"moving: median centre residual {np.median(centre_residual):.2f} object sizes "
                                 f"> {config.moving_centre}")
    elif float(np.median(rot_residual)) > config.moving_rotation_deg:
        static, reason = False, (f"moving: median rotation residual {np.median(rot_residual):.1f} deg "
                                 f"> {config.moving_rotation_deg}")
    return FusedTrack(views.track_id, views.category, np.asarray(views.frames), R_world, X, D, s_norm,
                      centre_residual, rot_residual, weights, static, reason)


@dataclass(frozen=True)
class SceneScale:
    """Metres per reconstruction unit, where it came from, and each static track's own vote."""

    metres_per_unit: float
    source: str
    votes: dict[int, float] = field(default_factory=dict)

    @property
    def spread(self) -> float:
        """Median absolute deviation / median of the votes (0 for one vote)."""
        v = np.array(list(self.votes.values()))
        return float(np.median(np.abs(v - self.metres_per_unit)) / self.metres_per_unit) if len(v) else float("nan")


def scene_scale(fused: list[FusedTrack], track_d: dict[int, tuple[float, str]]) -> SceneScale | None:
    """One metric scale for the scene from the static tracks' metric sizes.

    ``track_d`` maps track id → (d in metres, source) — the source one of
    :data:`SCALE_SOURCES`.  Each static track votes d / D; only the votes of the most trusted
    source present count, weighted by the track's number of views.  None without a vote.
    """
    votes: dict[str, dict[int, tuple[float, float]]] = {}
    for track in fused:
        if not track.static or track.track_id not in track_d:
            continue
        d, source = track_d[track.track_id]
        if np.isfinite(d) and d > 0 and track.D > 0:
            votes.setdefault(source, {})[track.track_id] = (d / track.D, float(len(track.frames)))
    for source in SCALE_SOURCES:
        if source in votes:
            ids = sorted(votes[source])
            value = weighted_median(np.array([votes[source][i][0] for i in ids]),
                                    np.array([votes[source][i][1] for i in ids]))
            return SceneScale(value, source, {i: votes[source][i][0] for i in ids})
    return None


def rest_on_plane(static: list[FusedTrack], plane: Plane, config: FusionConfig) -> None:
    """Stand the nearly upright static objects on the support plane (in place, see the module docstring)."""
    for t in static:
        y = t.R_world[:, 1]
        if config.upright_deg <= 0 or np.degrees(np.arccos(np.clip(y @ plane.normal, -1, 1))) > config.upright_deg:
            continue
        t.R_world = minimal_rotation(y, plane.normal) @ t.R_world
        t.upright = True
        height = float(plane.height(t.X))
        if config.size_from_contact and height > 0 and np.isfinite(t.s_norm[1]) and t.s_norm[1] > 0:
            t.D_depth, t.D = t.D, 2.0 * height / float(t.s_norm[1])


def world_alignment(T_world_cam: np.ndarray, static: list[FusedTrack], metres_per_unit: float,
                    plane: Plane | None = None) -> np.ndarray:
    """4×4 similarity taking reconstruction coordinates to the metric world frame (z up, metres).

    ``T_world_cam`` (N, 4, 4): the registered cameras in reconstruction units, first camera
    first.  Up is the static objects' robust mean y axis (their NOCS up), or the cameras'
    mean up (−y of the OpenCV camera) without objects; the origin lies under the objects'
    centroid on the plane through their lowest bottom (or at the first camera); x follows
    the first camera's right axis projected onto the ground plane.
    """
    if plane is not None:
        up = plane.normal
    elif static:
        up, _ = robust_axis_mean(np.stack([t.R_world[:, 1] for t in static]))
    else:
        up, _ = robust_axis_mean(-T_world_cam[:, :3, 1])
    right = T_world_cam[0, :3, 0] - (T_world_cam[0, :3, 0] @ up) * up
    if np.linalg.norm(right) < 1e-6:   # first camera looking straight down the up axis
        right = T_world_cam[0, :3, 2] - (T_world_cam[0, :3, 2] @ up) * up
    x = right / np.linalg.norm(right)
    y = np.cross(up, x)
    R_align = np.stack([x, y, up])     # rows: world axes in reconstruction coordinates
    if static:
        centres = np.stack([t.X for t in static])
        bottoms = [float(t.X @ up) - 0.5 * t.D * float(t.s_norm[1]) for t in static]
        origin = centres.mean(axis=0)
        origin = origin - (origin @ up - (plane.offset if plane is not None else min(bottoms))) * up
    else:
        origin = T_world_cam[0, :3, 3]
    S = np.eye(4)
    S[:3, :3] = metres_per_unit * R_align
    S[:3, 3] = -metres_per_unit * (R_align @ origin)
    return S


def apply_similarity(S: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A rigid transform (…, 4, 4) in reconstruction units mapped by the similarity S into metric world coordinates."""
    scale = float(np.cbrt(np.linalg.det(S[:3, :3])))
    R = S[:3, :3] / scale
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, :3] = R @ T[..., :3, :3]
    out[..., :3, 3] = (S[:3, :3] @ T[..., :3, 3, None])[..., 0] + S[:3, 3]
    return out


@dataclass
class WorldObjectPose:
    """A fused static object in the metric world: ``T_world_obj`` (4×4, rigid, metres), box
    ``size`` (metres), scale ``d`` (metres; size = d·s_norm) and the fused track."""

    track: FusedTrack
    T_world_obj: np.ndarray
    size: np.ndarray
    d: float


@dataclass
class SceneFusion:
    """The result of :func:`fuse_scene`: metric cameras per frame index (camera-to-world, 4×4),
    static objects, every fused track (static or not), the scale and the alignment used."""

    cameras: dict[int, np.ndarray]
    objects: list[WorldObjectPose]
    tracks: list[FusedTrack]
    scale: SceneScale | None
    alignment: np.ndarray
    message: str = ""
    plane: Plane | None = None


def fuse_scene(cameras: dict[int, np.ndarray], views: list[TrackViews], track_d: dict[int, tuple[float, str]],
               config: FusionConfig = FusionConfig(), points: np.ndarray | None = None) -> SceneFusion:
    """Fuse every track, fix one metric scale and the world frame, and express everything in metres.

    ``cameras``: frame index → camera-to-world (4×4, reconstruction units) of the registered
    frames; ``points`` (N, 3): reconstruction points for the support plane (None: no plane).
    Without any usable metric size the scene cannot be made metric: every track is then left
    per-frame (``message`` says so) and the cameras stay in reconstruction units.
    """
    tracks = [fuse_track(v, config) for v in views if len(v.frames)]
    static = [t for t in tracks if t.static]
    plane = None
    if points is not None and len(points) and static:
        hint, _ = robust_axis_mean(np.stack([t.R_world[:, 1] for t in static]))
        plane = support_plane(points, hint)
        if plane is not None and np.median(plane.height(np.stack([t.X for t in static]))) <= 0:
            plane = None   # the objects are not on it (a ceiling, a shelf above)
        if plane is not None:
            rest_on_plane(static, plane, config)
    scale = scene_scale(tracks, track_d)
    order = sorted(cameras)
    T_all = np.stack([cameras[f] for f in order]) if order else np.zeros((0, 4, 4))
    if scale is None:
        for t in tracks:
            if t.static:
                t.static, t.reason = False, "no metric size for the scene (no usable scale-net d or known size)"
        S = world_alignment(T_all, [], 1.0) if order else np.eye(4)
        return SceneFusion({f: apply_similarity(S, cameras[f]) for f in order}, [], tracks, None, S,
                           "no metric scale: cameras in reconstruction units, no object fused")
    S = world_alignment(T_all, static, scale.metres_per_unit, plane)
    objects = []
    for t in static:
        T = np.eye(4)
        T[:3, :3] = t.R_world
        T[:3, 3] = t.X
        d = scale.metres_per_unit * t.D
        objects.append(WorldObjectPose(t, apply_similarity(S, T), d * t.s_norm, d))
    return SceneFusion({f: apply_similarity(S, cameras[f]) for f in order}, objects, tracks, scale, S, plane=plane)


def camera_motion(T_world_cam: np.ndarray, scene_depth: float) -> float:
    """How far the camera travels relative to the scene depth: the largest distance of a camera
    centre from the first one, divided by ``scene_depth`` (same units).  ~0 for pure rotation."""
    centres = np.asarray(T_world_cam, dtype=np.float64)[:, :3, 3]
    if len(centres) < 2 or not scene_depth > 0:
        return 0.0
    return float(np.max(np.linalg.norm(centres - centres[0], axis=1)) / scene_depth)


def relative_rotation_deg(T_world_cam: np.ndarray) -> float:
    """The largest rotation of any camera relative to the first one, degrees."""
    R = np.asarray(T_world_cam, dtype=np.float64)[:, :3, :3]
    return float(np.max(geodesic_angle_deg(R, R[:1]))) if len(R) else 0.0
