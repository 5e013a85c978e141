"""LaPose losses: NOCS uncertainty losses, pose losses, symmetry handling, the total objective."""
from .nocs import gaussian_nocs_loss, laplace_nocs_loss, plain_nocs_loss
from .pose import box_points, point_matching_loss, rotation_loss, size_loss, translation_loss
from .symmetry import closest_symmetric_rotation, rotate_nocs, symmetry_flags, y_rotations
from .total import LossWeights, PoseTargets, lapose_loss

__all__ = [name for name in dir() if not name.startswith("_")]
