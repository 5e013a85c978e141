"""Sequence fusion (pure numpy): one world pose per static object from many per-frame estimates.

* :mod:`.averaging` — robust weighted means of rotations, directions and object centres.
* :mod:`.plane` — the support plane (table) from the reconstruction's points.
* :mod:`.scene` — per-track fusion, moving-object test, one metric scale, the world frame.

The camera path comes from structure from motion (``pipeline/run/sfm.py``); the result is
written as ``world.json`` (:mod:`lapose.formats.world`).
"""
from .averaging import (fit_centre, minimal_rotation, robust_axis_mean, robust_rotation_mean,
                        symmetric_rotation_mean, weighted_median)
from .plane import Plane, support_plane
from .scene import (SCALE_SOURCES, FusedTrack, FusionConfig, SceneFusion, SceneScale, TrackViews, WorldObjectPose,
                    apply_similarity, camera_motion, fuse_scene, fuse_track, rest_on_plane, scene_scale, view_weights,
                    world_alignment)

__all__ = [name for name in dir() if not name.startswith("_")]
