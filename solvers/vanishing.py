"""A camera's pitch and roll from the vertical lines it sees (the vertical vanishing point), with the metadata's
attitude as a prior.

Why: the ground 10-20 m ahead of a camera 2.5 m up is seen 7-14 deg below the horizon, so one degree of pitch moves
it by metres; a phone's or a car rig's stored pitch and roll are about a degree off, and relative geometry (pairs,
bundle adjustment) cannot see gravity. The edges of buildings, poles and windows are vertical in the world: the
plane through the camera centre and the image of a vertical line contains the world's up direction, so every
segment is one linear constraint ``n . up = 0`` on it (``n`` the plane's unit normal in the camera frame), whatever
the camera's yaw. A segment of ``L`` pixels whose end points are ``sigma_px`` uncertain constrains the angle between
``up`` and its plane to about ``sqrt(2) sigma_px / L`` radians, which is the weight each residual gets.

The estimate is a MAP over (pitch, roll): the segments' angles under a Cauchy loss (a window's frame or a shadow
that is not vertical gets little say) plus the prior ``(pitch - pitch0) / sigma0``, ``(roll - roll0) / sigma0``,
solved by ``scipy.optimize.least_squares``; its covariance is the Gauss-Newton one at the optimum, the lines' part
rescaled by the inliers' measured residual spread (sharper or blurrier edges than the model's pixel). A photo with no vertical structure returns the prior, and
its covariance says so (the prior's). Only segments that the prior already calls near-vertical take part
(``max_angle_deg`` plus three prior sigmas), so horizontal edges, which constrain nothing, cost nothing.

Lines are those of a pinhole camera (no radial distortion: a distorted photo's curved edges are split into short
straight pieces by a segment detector, which this module treats as shorter, weaker lines).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.geometry import camera_rotation


@dataclass(frozen=True)
class AttitudeEstimate:
    """A camera's tilt: ``pitch_deg`` (up positive) and ``roll_deg`` (clockwise as the camera sees it), as
    :func:`solvers.geometry.camera_rotation` takes them; ``cov_deg2`` (2, 2) their covariance (pitch, roll);
    ``n_lines`` the segments that took part and ``n_inliers`` those within three sigmas of the fit;
    ``residual_deg`` the inliers' median angle to the fitted up direction."""

    pitch_deg: float
    roll_deg: float
    cov_deg2: np.ndarray
    n_lines: int
    n_inliers: int
    residual_deg: float

    @property
    def sigma_deg(self) -> tuple[float, float]:
        """One-sigma (pitch, roll) in degrees."""
        return float(np.sqrt(self.cov_deg2[0, 0])), float(np.sqrt(self.cov_deg2[1, 1]))


def up_direction(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The world's up direction (3,) in the frame of a camera with this pitch and roll (independent of its yaw)."""
    return camera_rotation(0.0, pitch_deg, roll_deg)[:, 2]


def segment_plane_normals(segments: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 3) of the planes through the camera centre and each segment (N, 4) ``x1, y1, x2, y2``
    (OpenCV pixels), and each segment's angular length (N,) in radians."""
    seg = np.asarray(segments, dtype=float).reshape(-1, 4)
    rays_a = np.stack([(seg[:, 0] - camera.cx) / camera.fx, (seg[:, 1] - camera.cy) / camera.fy,
                       np.ones(len(seg))], axis=1)
    rays_b = np.stack([(seg[:, 2] - camera.cx) / camera.fx, (seg[:, 3] - camera.cy) / camera.fy,
                       np.ones(len(seg))], axis=1)
    rays_a /= np.linalg.norm(rays_a, axis=1, keepdims=True)
    rays_b /= np.linalg.norm(rays_b, axis=1, keepdims=True)
    normals = np.cross(rays_a, rays_b)
    sine = np.linalg.norm(normals, axis=1)
    return normals / np.maximum(sine, 1e-12)[:, None], np.arcsin(np.clip(sine, 0.0, 1.0))


def vertical_attitude(segments: np.ndarray, camera: Camera, prior_pitch_deg: float, prior_roll_deg: float,
                      prior_sigma_deg: float = 2.0, sigma_px: float = 1.0, max_angle_deg: float = 3.0,
                      min_length_px: float = 20.0, systematic_deg: float = 0.1) -> AttitudeEstimate:
    """Pitch and roll (see the module docstring) from line segments (N, 4) ``x1, y1, x2, y2`` in the pixels of
    ``camera``, around the prior attitude (degrees) of one-sigma ``prior_sigma_deg``.

    ``max_angle_deg``: a segment takes part when its plane is within this angle of the prior's up direction (plus
    three prior sigmas); ``min_length_px``: shorter segments are dropped; ``sigma_px``: the end points' noise (the
    weights' scale: the covariance takes the inliers' measured spread); ``systematic_deg``: a floor on the sigmas."""
    seg = np.asarray(segments, dtype=float).reshape(-1, 4)
    prior = np.array([prior_pitch_deg, prior_roll_deg], dtype=float)
    if not np.all(np.isfinite(prior)) or not np.isfinite(prior_sigma_deg) or prior_sigma_deg <= 0:
        raise SolverInputError(f"the prior attitude must be finite with a positive sigma, got pitch "
                               f"{prior_pitch_deg!r}, roll {prior_roll_deg!r}, sigma {prior_sigma_deg!r}")
    if sigma_px <= 0 or max_angle_deg <= 0 or min_length_px < 0:
        raise SolverInputError(f"sigma_px and max_angle_deg must be positive and min_length_px >= 0, got "
                               f"{sigma_px!r}, {max_angle_deg!r}, {min_length_px!r}")
    seg = seg[np.all(np.isfinite(seg), axis=1)]
    length_px = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    long_enough = length_px >= max(min_length_px, 1e-6)
    seg, length_px = seg[long_enough], length_px[long_enough]
    normals, _ = segment_plane_normals(seg, camera)
    gate = np.radians(max_angle_deg + 3.0 * prior_sigma_deg)
    near = np.abs(normals @ up_direction(*prior)) < np.sin(gate)
    normals, length_px = normals[near], length_px[near]
    prior_cov = np.eye(2) * prior_sigma_deg ** 2
    if len(normals) == 0:
        return AttitudeEstimate(float(prior[0]), float(prior[1]), prior_cov, 0, 0, float("nan"))
    # One sigma of each segment's angle to up (radians): end-point noise over its length (a pixel's angle and a
    # segment's angular length shrink together away from the principal point, so their ratio is L's).
    sigma = np.sqrt(2.0) * sigma_px / length_px

    def residuals(x: np.ndarray) -> np.ndarray:
        lines = np.arcsin(np.clip(normals @ up_direction(x[0], x[1]), -1.0, 1.0)) / sigma
        return np.concatenate([lines, (x - prior) / prior_sigma_deg])

    n = len(normals)
    fit = least_squares(residuals, prior, loss="cauchy", f_scale=3.0, x_scale=np.ones(2), method="trf")
    r = fit.fun[:n]
    inliers = np.abs(r) < 3.0 * 3.0
    # Gauss-Newton covariance: the inlier lines' information, rescaled by their actual spread (rendered or
    # sharply photographed edges are better than a pixel, blurred ones worse), plus the prior's; and a floor for what
    # the lines share (intrinsics, lens), which more lines do not average away.
    J_lines, J_prior = fit.jac[:n][inliers], fit.jac[n:]
    spread = float(np.median(np.abs(r[inliers])) / 0.6745) if inliers.sum() >= 5 else 1.0
    info = J_lines.T @ J_lines / max(spread, 1e-3) ** 2 + J_prior.T @ J_prior
    cov = np.linalg.inv(info) + np.eye(2) * systematic_deg ** 2
    residual_deg = float(np.degrees(np.median(np.abs(r[inliers] * sigma[inliers])))) if inliers.any() else float("nan")
    return AttitudeEstimate(float(fit.x[0]), float(fit.x[1]), cov, n, int(inliers.sum()), residual_deg)
