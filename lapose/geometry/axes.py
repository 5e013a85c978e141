"""Camera axis conventions: OpenCV ↔ Blender ↔ OpenGL.

* OpenCV (the project's canonical camera frame): +x right, +y down, +z forward.
* Blender / OpenGL camera: +x right, +y up, looks down −z.

The two differ by a rotation of 180° about x, ``diag(1, -1, -1)`` (its own inverse).
Blender's world is z-up; poses are expressed as 4×4 object-to-camera (``T_cam_obj``)
or camera-to-world (``T_world_cam``) matrices.
"""
from __future__ import annotations

import numpy as np

#: Maps OpenCV camera coordinates to Blender/OpenGL camera coordinates (and back).
CV_TO_GL = np.diag([1.0, -1.0, -1.0])
GL_TO_CV = CV_TO_GL  # the flip is an involution


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 rigid transform from a 3×3 rotation (or sR) and a 3-vector."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 rigid transform (rotation block must be orthonormal)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def points_cv_to_gl(points: np.ndarray) -> np.ndarray:
    """Convert (..., 3) points from the OpenCV camera frame to the Blender/OpenGL camera frame."""
    return np.asarray(points, dtype=np.float64) @ CV_TO_GL.T


def points_gl_to_cv(points: np.ndarray) -> np.ndarray:
    """Convert (..., 3) points from the Blender/OpenGL camera frame to the OpenCV camera frame."""
    return np.asarray(points, dtype=np.float64) @ GL_TO_CV.T


def pose_cv_to_gl(T_cv_obj: np.ndarray) -> np.ndarray:
    """Object pose in the OpenCV camera frame → the same pose in the Blender camera frame."""
    return make_transform(CV_TO_GL, np.zeros(3)) @ np.asarray(T_cv_obj, dtype=np.float64)


def pose_gl_to_cv(T_gl_obj: np.ndarray) -> np.ndarray:
    """Object pose in the Blender camera frame → the same pose in the OpenCV camera frame."""
    return make_transform(GL_TO_CV, np.zeros(3)) @ np.asarray(T_gl_obj, dtype=np.float64)


def blender_camera_matrix_world(T_world_cvcam: np.ndarray) -> np.ndarray:
    """Blender camera ``matrix_world`` from an OpenCV camera-to-world transform.

    Blender's camera object frame is the OpenGL camera frame, so its matrix_world is
    ``T_world_cvcam @ diag(1,-1,-1,1)``.
    """
    return np.asarray(T_world_cvcam, dtype=np.float64) @ make_transform(CV_TO_GL, np.zeros(3))


def cv_camera_from_blender_matrix_world(matrix_world: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world transform from a Blender camera ``matrix_world`` (inverse of above)."""
    return np.asarray(matrix_world, dtype=np.float64) @ make_transform(GL_TO_CV, np.zeros(3))


def look_at_cv(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world transform of a camera at ``eye`` looking at ``target``.

    ``up`` is the world up direction (Blender: +z); the image's "down" (+y) points
    away from it.  Raises ``ValueError`` when the view direction is parallel to ``up``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    norm = np.linalg.norm(z)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: view direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)
