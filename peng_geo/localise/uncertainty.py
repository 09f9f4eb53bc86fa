"""How far off a fix may be: its 2 x 2 horizontal covariance and yaw sigma (issue 21).

A fix stands on two things that can be wrong, and its covariance adds both (independent sources):

1. **The pose solver's own uncertainty**: the Gauss-Newton covariance of the camera pose given its 2D-3D inliers,
   ``sigma_px^2 (J^T J)^-1`` with J the Jacobian (2N, 6) of the inliers' reprojections with respect to a rotation
   increment (3, radians) and the camera centre (3, metres), at the final pose. ``sigma_px`` is the inliers' own
   reprojection scatter (``sqrt(sum r^2 / (2N - 6))``), floored at ``MIN_REPROJECTION_SIGMA_PX``: the points' own
   triangulation error shows up in that scatter, which is why it is measured rather than assumed.
2. **The references' uncertainty**: every point the query is matched to was triangulated from the references' poses,
   so an error of the references moves the fix with them. The store keeps per node the covariance (3, 3) of its
   adjusted (x, y, yaw) (the per-edge adjustment's marginal, :func:`peng_geo.references.priors.adjust_edge`; the
   metadata's own sigmas where nothing was adjusted, zero for exact metadata; a refined city's are refine's). The
   references a fix uses are neighbours whose errors are strongly correlated (one adjustment, a GNSS error correlated
   along the drive), so the fix inherits their *mean* covariance, not a reduced one (an upper bound that is exact for
   fully correlated errors). A yaw error of the references turns their structure about them: the fix moves by
   ``dyaw x (fix - references' centre)``, added with the references' yaw variance. Yaw sigmas add the same way.

The covariance is in the local frame (x east, y north), metres squared; ``peng_geo.evaluate`` checks its calibration
(the fraction of truths inside the 1-, 2- and 3-sigma regions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from peng_geo.errors import ConfigError
from solvers import Camera, Pose

#: The smallest reprojection sigma a covariance is computed with (pixels): keypoints are localised to a few tenths
#: of a pixel at best, and a handful of inliers can fit each other better than that by chance.
MIN_REPROJECTION_SIGMA_PX = 0.3


@dataclass(frozen=True)
class FixUncertainty:
    """A fix's uncertainty: the total horizontal covariance ``covariance_en`` (2, 2; m^2, east/north) and yaw sigma
    (degrees), with the two parts it adds (``pose_covariance_en`` from the pose solver, ``reference_covariance_en``
    from the references) and the inliers' reprojection sigma it was computed with (pixels)."""

    covariance_en: np.ndarray
    yaw_sigma_deg: float
    pose_covariance_en: np.ndarray
    reference_covariance_en: np.ndarray
    reprojection_sigma_px: float


def _project(R: np.ndarray, C: np.ndarray, points: np.ndarray, camera: Camera) -> np.ndarray:
    x = (points - C) @ R.T
    z = x[:, 2]
    return np.stack([camera.fx * x[:, 0] / z + camera.cx, camera.fy * x[:, 1] / z + camera.cy], axis=1)


def _rotate(R: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """R with a small rotation ``omega`` (3, radians, camera axes) applied after it (Rodrigues)."""
    import cv2
    return cv2.Rodrigues(np.asarray(omega, float).reshape(3, 1))[0] @ R


def _yaw_deg(R: np.ndarray) -> float:
    f = R[2]                      # the optical axis in the world frame
    return math.degrees(math.atan2(f[0], f[1]))


def pose_covariance(pose: Pose, pixels: np.ndarray, points: np.ndarray, camera: Camera) -> \
        tuple[np.ndarray, float, float]:
    """The pose solver's covariance at ``pose`` from its inlier correspondences ``pixels`` (N, 2) / ``points``
    (N, 3): (horizontal covariance (2, 2) m^2, yaw variance deg^2, reprojection sigma px). Needs N >= 4 points in
    front of the camera; fewer give an infinite covariance."""
    pixels = np.asarray(pixels, float).reshape(-1, 2)
    points = np.asarray(points, float).reshape(-1, 3)
    R, C = pose.R, pose.center
    if len(points) < 4 or np.any(((points - C) @ R.T)[:, 2] <= 0):
        return np.full((2, 2), np.inf), math.inf, math.nan
    resid = _project(R, C, points, camera) - pixels
    dof = max(2 * len(points) - 6, 1)
    sigma_px = max(math.sqrt(float(np.sum(resid ** 2)) / dof), MIN_REPROJECTION_SIGMA_PX)
    # Central differences: rotation increments of 1e-6 rad and centre steps of 1 mm are far inside the linear range.
    J = np.empty((2 * len(points), 6))
    steps = (1e-6, 1e-6, 1e-6, 1e-3, 1e-3, 1e-3)
    for k, h in enumerate(steps):
        d = np.zeros(6)
        d[k] = h
        plus = _project(_rotate(R, d[:3]), C + d[3:], points, camera)
        minus = _project(_rotate(R, -d[:3]), C - d[3:], points, camera)
        J[:, k] = ((plus - minus) / (2 * h)).ravel()
    H = J.T @ J
    try:
        cov = sigma_px ** 2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full((2, 2), np.inf), math.inf, sigma_px
    g = np.zeros(6)                # d yaw / d omega (degrees per radian)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        g[k] = (((_yaw_deg(_rotate(R, d)) - _yaw_deg(_rotate(R, -d)) + 180.0) % 360.0) - 180.0) / 2e-6
    yaw_var = float(g @ cov @ g)
    return 0.5 * (cov[3:5, 3:5] + cov[3:5, 3:5].T), yaw_var, sigma_px


def reference_covariance(node_covariances: list[np.ndarray], reference_xy: np.ndarray, fix_xy: np.ndarray) -> \
        tuple[np.ndarray, float]:
    """What the references give a fix at ``fix_xy`` (2,): (horizontal covariance (2, 2) m^2, yaw variance deg^2),
    from the covariances (3, 3) of the (x, y, yaw) of the nodes whose references it uses and those references'
    centres ``reference_xy`` (K, 2): their mean covariance (neighbours' errors are correlated: see the module
    docstring), plus the lever of their mean yaw variance about their centre."""
    if not node_covariances:
        return np.zeros((2, 2)), 0.0
    mean = np.mean(np.asarray(node_covariances, float).reshape(-1, 3, 3), axis=0)
    lever = np.asarray(fix_xy, float)[:2] - np.mean(np.asarray(reference_xy, float).reshape(-1, 2), axis=0)
    perp = np.array([-lever[1], lever[0]])            # d(fix) / d(yaw) for a rotation about the references' centre
    yaw_var_rad = math.radians(1.0) ** 2 * mean[2, 2]
    return mean[:2, :2] + yaw_var_rad * np.outer(perp, perp), float(mean[2, 2])


def fix_uncertainty(pose: Pose, pixels: np.ndarray, points: np.ndarray, camera: Camera,
                    node_covariances: list[np.ndarray], reference_xy: np.ndarray) -> FixUncertainty:
    """The uncertainty of a PnP fix: :func:`pose_covariance` of its inliers plus :func:`reference_covariance` of the
    references it stands on (see the module docstring)."""
    pose_cov, pose_yaw_var, sigma_px = pose_covariance(pose, pixels, points, camera)
    ref_cov, ref_yaw_var = reference_covariance(node_covariances, reference_xy, pose.center[:2])
    return FixUncertainty(pose_cov + ref_cov, math.sqrt(pose_yaw_var + ref_yaw_var), pose_cov, ref_cov, sigma_px)


#: The probability of the k-sigma region of a 1-D Gaussian, k = 1, 2, 3: the "k-sigma ellipse" of a 2-D fix is read
#: as the region holding the same probability (Mahalanobis radius sqrt(-2 ln(1 - p)) = 1.515, 2.486, 3.439), the
#: usual reading of a "2-sigma" (95 %) horizontal error ellipse. (The ellipse of Mahalanobis radius k itself holds
#: only 39 / 86 / 99 % of a 2-D Gaussian.)
SIGMA_LEVELS = {1: 0.6827, 2: 0.9545, 3: 0.9973}


def chi2_2_quantile(probability: float) -> float:
    """The ``probability`` quantile of the chi-square distribution with 2 degrees of freedom: -2 ln(1 - p) (the
    squared Mahalanobis radius of a 2-D Gaussian's region holding ``probability``)."""
    if not 0.0 < probability < 1.0:
        raise ConfigError(f"a probability must lie in (0, 1), got {probability!r}")
    return -2.0 * math.log1p(-probability)


def mahalanobis_radius(probability: float) -> float:
    """The Mahalanobis radius of the 2-D Gaussian region holding ``probability`` (:func:`chi2_2_quantile`)."""
    return math.sqrt(chi2_2_quantile(probability))


def mahalanobis_distance(error_xy: np.ndarray, covariance: np.ndarray) -> float:
    """sqrt(e^T C^-1 e) of a horizontal error (2,) under a covariance (2, 2); inf for a singular covariance."""
    e = np.asarray(error_xy, float)[:2]
    try:
        return float(math.sqrt(max(float(e @ np.linalg.solve(np.asarray(covariance, float), e)), 0.0)))
    except np.linalg.LinAlgError:
        return math.inf


def ellipse_axes(covariance: np.ndarray, probability: float = SIGMA_LEVELS[2]) -> tuple[float, float, float]:
    """(semi-major m, semi-minor m, bearing of the major axis in degrees clockwise from north) of the ellipse holding
    ``probability`` of a 2-D Gaussian with ``covariance`` (2, 2; east/north)."""
    w, v = np.linalg.eigh(np.asarray(covariance, float))
    r = mahalanobis_radius(probability)
    major = v[:, 1]
    return (r * math.sqrt(max(w[1], 0.0)), r * math.sqrt(max(w[0], 0.0)),
            math.degrees(math.atan2(major[0], major[1])) % 180.0)


__all__ = ["FixUncertainty", "MIN_REPROJECTION_SIGMA_PX", "SIGMA_LEVELS", "chi2_2_quantile", "ellipse_axes",
           "fix_uncertainty",
           "mahalanobis_distance", "mahalanobis_radius", "pose_covariance", "reference_covariance"]
