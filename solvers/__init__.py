"""Correspondences -> geometry. Knows nothing of images or cities; imports no other project package."""
from solvers._pycolmap import make_camera as make_colmap_camera
from solvers._pycolmap import to_colmap_pixels
from solvers.absolute import ABSOLUTE_METHODS, estimate_absolute_pose
from solvers.bundle import (Observations, PosePriors, bundle_adjust_images, bundle_adjust_with_priors, refine_structure,
                            triangulate_ml, triangulate_tracks)
from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.geometry import (LiftedMatches, LiftSource, angle_diff_deg, camera_rotation, intersect_rays, lift_matches,
                              link_by_votes, rotation_mean, triangulate_pair, wrap_deg, yaw_pitch_roll_deg)
from solvers.pose import (PENG_ROTATION_WEIGHTS, Pose, rotation_error_deg, rotation_to_pitch_roll_yaw_deg,
                          translation_direction_error_deg, weighted_rotation_error_deg)
from solvers.ray_scale import RayScale, scale_along_ray
from solvers.relative import RELATIVE_METHODS, estimate_relative_pose
from solvers.results import AbsolutePoseResult, RelativePoseResult
from solvers.triangulation import reprojection_errors_px, triangulate, triangulation_angles_deg
from solvers.vanishing import AttitudeEstimate, vertical_attitude

__all__ = ["Camera", "Pose", "SolverInputError", "PENG_ROTATION_WEIGHTS", "rotation_error_deg",
           "rotation_to_pitch_roll_yaw_deg", "translation_direction_error_deg", "weighted_rotation_error_deg",
           "estimate_relative_pose", "RELATIVE_METHODS", "RelativePoseResult",
           "estimate_absolute_pose", "ABSOLUTE_METHODS", "AbsolutePoseResult",
           "triangulate", "reprojection_errors_px", "triangulation_angles_deg",
           "Observations", "PosePriors", "bundle_adjust_images", "bundle_adjust_with_priors", "refine_structure",
           "triangulate_ml", "triangulate_tracks",
           "wrap_deg", "angle_diff_deg", "camera_rotation", "yaw_pitch_roll_deg", "rotation_mean", "intersect_rays",
           "triangulate_pair", "LiftSource", "LiftedMatches", "lift_matches", "link_by_votes",
           "AttitudeEstimate", "vertical_attitude", "RayScale", "scale_along_ray",
           "make_colmap_camera", "to_colmap_pixels"]  # COLMAP export: a pycolmap camera, pixels in its convention
