"""The metric distance along a known ray: a camera whose rotation and direction of travel from a known centre are
given (a relative pose to one posed reference: 5 of its 6 degrees of freedom), placed by a few 2D-3D points.

A relative pose fixes the query's rotation ``R`` and the unit direction ``d`` from the reference's centre ``c`` to
the query's; only the distance ``s`` (the query at ``c + s d``) is unobservable from the two images. Each metric
point ``X`` seen at pixel ``u`` fixes it: with ``a = R (X - c)`` and ``b = R d`` the point is at ``a - s b`` in the
camera, and its projection equals ``u`` where ``s (b_x - u_n b_z) = a_x - u_n a_z`` (and the same in y), linear in
``s``. One point is a minimal sample: a one-dimensional RANSAC over the points' own solutions, then a Gauss-Newton
refinement of ``s`` on the reprojection errors of the consensus. Where a full PnP needs a dozen consistent points,
this needs a handful, because the other five degrees of freedom come from the image pair's many 2D-2D matches.

Knows nothing of cities or references.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose

__all__ = ["RayScale", "scale_along_ray"]


@dataclass(frozen=True)
class RayScale:
    """The distance ``scale`` (metres) along the ray, the camera ``pose`` there (None on failure), the inlier mask
    (N,) of the points, their reprojection errors (N,; px) at ``scale``, and its standard deviation ``scale_sigma``
    (metres, from the inliers' Gauss-Newton curvature and their own scatter), or a ``reason`` on failure."""

    success: bool
    scale: float = float("nan")
    pose: Pose | None = None
    inliers: np.ndarray | None = None
    errors: np.ndarray | None = None
    scale_sigma: float = float("inf")
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return 0 if self.inliers is None else int(self.inliers.sum())


def _camera_coordinates(R: np.ndarray, origin: np.ndarray, direction: np.ndarray, points: np.ndarray) -> \
        tuple[np.ndarray, np.ndarray]:
    """(a (N, 3), b (3,)): a point's camera coordinates at distance s are ``a - s b``."""
    return (points - origin) @ R.T, R @ direction


def _errors(a: np.ndarray, b: np.ndarray, s: float, normalised: np.ndarray, camera: Camera) -> np.ndarray:
    x = a - s * b
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = x[:, :2] / x[:, 2:3]
    err = np.hypot((proj[:, 0] - normalised[:, 0]) * camera.fx, (proj[:, 1] - normalised[:, 1]) * camera.fy)
    return np.where(x[:, 2] > 0, err, np.inf)       # a point behind the camera explains nothing


def _point_solutions(a: np.ndarray, b: np.ndarray, normalised: np.ndarray) -> np.ndarray:
    """Per point the least-squares s of its two linear equations (NaN where they do not constrain s)."""
    coef = np.stack([b[0] - normalised[:, 0] * b[2], b[1] - normalised[:, 1] * b[2]], axis=1)
    rhs = np.stack([a[:, 0] - normalised[:, 0] * a[:, 2], a[:, 1] - normalised[:, 1] * a[:, 2]], axis=1)
    den = np.sum(coef ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 1e-12, np.sum(coef * rhs, axis=1) / den, np.nan)


def scale_along_ray(R: np.ndarray, origin: np.ndarray, direction: np.ndarray, pixels: np.ndarray,
                    points: np.ndarray, camera: Camera, max_error_px: float = 4.0, min_inliers: int = 4,
                    max_scale: float = 1e3) -> RayScale:
    """The distance along ``direction`` from ``origin`` at which a camera of rotation ``R`` sees ``points`` at
    ``pixels`` (see the module docstring).

    Args:
        R: (3, 3) world-to-camera rotation of the camera; origin: (3,) where the ray starts (world); direction:
            (3,) the ray (world; normalised here); pixels: (N, 2) OpenCV pixels of the points in the camera;
            points: (N, 3) their world coordinates; camera: its intrinsics (undistorted pinhole).
        max_error_px: a point is an inlier when it reprojects within this; min_inliers: fewer is a failure;
        max_scale: solutions beyond this distance (metres) or behind the origin (s <= 0) are not hypotheses.

    Returns:
        :class:`RayScale`.

    Raises:
        SolverInputError: wrong shapes, a zero direction.
    """
    R = np.asarray(R, float)
    origin, direction = np.asarray(origin, float).reshape(3), np.asarray(direction, float).reshape(3)
    pixels, points = np.asarray(pixels, float).reshape(-1, 2), np.asarray(points, float).reshape(-1, 3)
    if R.shape != (3, 3) or len(pixels) != len(points):
        raise SolverInputError(f"R must be 3x3 and pixels/points the same rows, got {R.shape}, {len(pixels)}, "
                               f"{len(points)}")
    norm = float(np.linalg.norm(direction))
    if not np.isfinite(norm) or norm == 0.0:
        raise SolverInputError(f"direction must be a finite non-zero vector, got {direction}")
    direction = direction / norm
    if len(points) < min_inliers:
        return RayScale(False, reason=f"{len(points)} 2D-3D points ({min_inliers} needed)")
    normalised = np.column_stack([(pixels[:, 0] - camera.cx) / camera.fx, (pixels[:, 1] - camera.cy) / camera.fy])
    a, b = _camera_coordinates(R, origin, direction, points)
    hypotheses = _point_solutions(a, b, normalised)
    hypotheses = np.unique(hypotheses[np.isfinite(hypotheses) & (hypotheses > 0) & (hypotheses <= max_scale)])
    best: tuple[int, float, float] | None = None          # (inliers, -sum of inlier errors, s)
    for s in hypotheses:
        err = _errors(a, b, float(s), normalised, camera)
        ok = err <= max_error_px
        key = (int(ok.sum()), -float(err[ok].sum()), float(s))
        if best is None or key[:2] > best[:2]:
            best = key
    if best is None or best[0] < min_inliers:
        return RayScale(False, reason=f"no distance along the ray explains {min_inliers} of {len(points)} points "
                        f"within {max_error_px} px (best {0 if best is None else best[0]})")
    s = best[2]
    for _ in range(10):                    # Gauss-Newton on the inliers' reprojections, d(err)/ds numerically
        inl = _errors(a, b, s, normalised, camera) <= max_error_px
        s, sigma = _refined_scale(a[inl], b, s, normalised[inl], camera)
    err = _errors(a, b, s, normalised, camera)
    inl = err <= max_error_px
    if inl.sum() < min_inliers:
        return RayScale(False, reason=f"the refined distance keeps {int(inl.sum())} points ({min_inliers} needed)")
    _, sigma = _refined_scale(a[inl], b, s, normalised[inl], camera)
    return RayScale(True, s, Pose.from_center(R, origin + s * direction), inl, err, sigma)


def _refined_scale(a: np.ndarray, b: np.ndarray, s: float, normalised: np.ndarray, camera: Camera) -> \
        tuple[float, float]:
    """One Gauss-Newton step of s on the stacked (x, y) pixel residuals of ``a``, and its sigma (the residuals'
    scatter over N - 1 degrees of freedom, floored at 0.3 px, times the curvature's inverse square root)."""
    def residuals(sv: float) -> np.ndarray:
        x = a - sv * b
        return np.concatenate([(x[:, 0] / x[:, 2] - normalised[:, 0]) * camera.fx,
                               (x[:, 1] / x[:, 2] - normalised[:, 1]) * camera.fy])
    h = 1e-4 * max(1.0, abs(s))
    r = residuals(s)
    J = (residuals(s + h) - residuals(s - h)) / (2 * h)
    JtJ = float(J @ J)
    if not JtJ > 0:
        return s, float("inf")
    s_new = s - float(J @ r) / JtJ
    r_new = residuals(s_new)
    if not np.all(np.isfinite(r_new)) or float(r_new @ r_new) > float(r @ r):
        s_new, r_new = s, r
    dof = max(len(r_new) - 1, 1)
    sigma_px = max(float(np.sqrt(r_new @ r_new / dof)), 0.3)
    return s_new, sigma_px / float(np.sqrt(JtJ))

