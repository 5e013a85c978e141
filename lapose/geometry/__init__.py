"""Geometry conventions shared by every part of LaPose Studio (pure numpy, no torch).

* :mod:`.camera` — pinhole intrinsics, projection, K ↔ Blender camera.
* :mod:`.axes` — OpenCV ↔ Blender/OpenGL camera axes and rigid transforms.
* :mod:`.rotation` — rot6d, allocentric ↔ egocentric, rotation errors.
* :mod:`.nocs` — NOCS normalisation and the ``_coord.png`` encoding.
* :mod:`.boxes` — 3D box corners, edges and projection.
* :mod:`.masks` — per-pixel operations on instance masks.
"""
from .axes import (CV_TO_GL, GL_TO_CV, blender_camera_matrix_world, cv_camera_from_blender_matrix_world,
                   invert_rigid, look_at_cv, make_transform, points_cv_to_gl, points_gl_to_cv,
                   pose_cv_to_gl, pose_gl_to_cv)
from .boxes import BOX_EDGES, box_corners, box_iou, mask_to_bbox, posed_box_corners, project_box
from .camera import (CAMERA25, REAL275, BlenderCameraParams, Intrinsics, K_from_blender_camera, backproject,
                     blender_camera_from_K, depth_to_points, project)
from .masks import extend_values
from .nocs import (camera_to_nocs, decode_coord_png, encode_coord_png, nocs_to_camera, normalise_points,
                   tight_box)
from .rotation import (align_about_y, allocentric_to_egocentric, closest_y_symmetric_rotation, egocentric_to_allocentric,
                       axis_angle_to_matrix, geodesic_angle_deg, matrix_to_rot6d, rot6d_to_matrix, rot_x, rot_y, rot_z,
                       y_axis_angle_deg, project_to_rotation)

__all__ = [name for name in dir() if not name.startswith("_")]
