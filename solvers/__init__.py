"""Correspondences -> geometry. Knows nothing of images or cities; imports no other project package."""
from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import (PENG_ROTATION_WEIGHTS, Pose, rotation_error_deg, rotation_to_pitch_roll_yaw_deg,
                          translation_direction_error_deg, weighted_rotation_error_deg)

__all__ = ["Camera", "Pose", "SolverInputError", "PENG_ROTATION_WEIGHTS", "rotation_error_deg",
           "rotation_to_pitch_roll_yaw_deg", "translation_direction_error_deg", "weighted_rotation_error_deg"]
