"""Two-view triangulation with known cameras and poses, vectorised over points.

Linear (DLT) triangulation in normalised coordinates, optionally followed by Gauss-Newton steps on the pixel
reprojection error of both views (``refine_iterations``, off by default: DLT's algebraic error weights views by depth,
which suits SIFT tracks better, see docs/solvers.md), then three filters: cheirality, reprojection error,
triangulation angle.
"""
from __future__ import annotations

import numpy as np

from solvers._validation import as_camera, as_points, as_pose, check_number, same_length
from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose


def _dlt(n0: np.ndarray, n1: np.ndarray, P0: np.ndarray, P1: np.ndarray) -> np.ndarray:
    """Normalised points (N, 2) x2 and 3x4 poses -> homogeneous points (N, 4), one 4x4 SVD per point.

    The poses must be expressed in a frame centred near the cameras (see ``triangulate``): with world coordinates
    tens of metres from the origin the translation column dominates the linear system and the algebraic error no
    longer tracks the image error (measured on KITTI: 4x worse PnP downstream). Rows are *not* rescaled, for the
    same reason.
    """
    A = np.stack([n0[:, :1] * P0[2] - P0[0], n0[:, 1:] * P0[2] - P0[1],
                  n1[:, :1] * P1[2] - P1[0], n1[:, 1:] * P1[2] - P1[1]], axis=1)  # (N, 4, 4)
    return np.linalg.svd(A)[2][:, -1, :]


def _residuals_and_jacobian(X: np.ndarray, camera: Camera, pose: Pose,
                            pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel residuals (N, 2) of points X (N, 3) and their Jacobians (N, 2, 3) w.r.t. X."""
    Xc = X @ pose.R.T + pose.t
    z = Xc[:, 2]
    u = camera.fx * Xc[:, 0] / z + camera.cx
    v = camera.fy * Xc[:, 1] / z + camera.cy
    r = np.stack([u - pixels[:, 0], v - pixels[:, 1]], axis=1)
    d_proj = np.zeros((len(X), 2, 3))  # d(u, v) / d(Xc)
    d_proj[:, 0, 0] = camera.fx / z
    d_proj[:, 0, 2] = -camera.fx * Xc[:, 0] / z**2
    d_proj[:, 1, 1] = camera.fy / z
    d_proj[:, 1, 2] = -camera.fy * Xc[:, 1] / z**2
    return r, d_proj @ pose.R


def _sq_error(X: np.ndarray, views: list[tuple[Camera, Pose, np.ndarray]]) -> np.ndarray:
    """Summed squared pixel error (N,) over the views; inf where a point is behind a camera or non-finite."""
    total = np.zeros(len(X))
    for cam, pose, px in views:
        total += reprojection_errors_px(X, cam, pose, px) ** 2
    return np.where(np.isfinite(total), total, np.inf)


def _refine(X: np.ndarray, views: list[tuple[Camera, Pose, np.ndarray]], iterations: int) -> np.ndarray:
    """Safeguarded Gauss-Newton on the summed squared pixel error of every view, per point.

    A step is kept only where it lowers that point's error, otherwise the point keeps its value and its damping
    grows (Levenberg-Marquardt style): points near the epipole have a nearly flat cost along the ray, where plain
    Gauss-Newton overshoots and can fly off to the far side of a camera.
    """
    cost = _sq_error(X, views)
    damping = np.full(len(X), 1e-3)
    for _ in range(iterations):
        parts = [_residuals_and_jacobian(X, cam, pose, px) for cam, pose, px in views]
        r = np.concatenate([p[0] for p in parts], axis=1)  # (N, 2V)
        J = np.concatenate([p[1] for p in parts], axis=1)  # (N, 2V, 3)
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtr = np.einsum("nki,nk->ni", J, r)
        ok = np.isfinite(cost) & np.all(np.isfinite(JtJ), axis=(1, 2)) & np.all(np.isfinite(Jtr), axis=1)
        if not ok.any():
            break
        diag = np.einsum("nii->ni", JtJ[ok])
        H = JtJ[ok] + damping[ok, None, None] * np.einsum("ni,ij->nij", diag, np.eye(3))
        step = np.zeros_like(X)
        try:
            step[ok] = np.linalg.solve(H, -Jtr[ok][..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular point somewhere: fall back to one point at a time
            step[ok] = [_solve_or_zero(h, -g) for h, g in zip(H, Jtr[ok])]
        candidate = X + step
        new_cost = _sq_error(candidate, views)
        better = new_cost < cost
        X = np.where(better[:, None], candidate, X)
        cost = np.where(better, new_cost, cost)
        damping = np.where(better, damping * 0.1, damping * 10.0)
    return X


def _solve_or_zero(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return np.zeros(3)


def reprojection_errors_px(points3D: np.ndarray, camera: Camera, pose: Pose, pixels: np.ndarray) -> np.ndarray:
    """Euclidean reprojection error (N,) in pixels; inf for points behind the camera or non-finite."""
    Xc = pose.transform(points3D)
    err = np.linalg.norm(camera.project(Xc) - pixels, axis=1)
    return np.where(np.isfinite(err) & (Xc[:, 2] > 0), err, np.inf)


def triangulation_angles_deg(points3D: np.ndarray, center0: np.ndarray, center1: np.ndarray) -> np.ndarray:
    """Angle (N,) in degrees at each point between the rays to the two camera centres."""
    a, b = center0 - points3D, center1 - points3D
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def triangulate(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, pose0: Pose, camera1: Camera, pose1: Pose,
                *, max_reprojection_error_px: float = 4.0, min_triangulation_angle_deg: float = 1.0,
                min_depth: float = 0.0, refine_iterations: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate matched keypoints seen by two posed cameras.

    Args:
        kpts0, kpts1: (N, 2) matching pixel coordinates (OpenCV convention) in images 0 and 1.
        camera0, camera1: the pinhole cameras; pose0, pose1: their world-to-camera poses.
        max_reprojection_error_px: a point is kept only if its error is at most this in *both* images.
        min_triangulation_angle_deg: minimum angle between the two viewing rays at the point; small angles give
            depth that noise dominates (points near the epipole, far away, or a short baseline).
        min_depth: the point must lie at least this far in front of both cameras (cheirality), world units.
        refine_iterations: Gauss-Newton steps on the pixel error after DLT (0 = plain DLT).

    Returns:
        points3D (N, 3) in world coordinates, NaN where invalid; valid (N,) bool. Rows with non-finite keypoints are
        invalid. Degenerate geometry (e.g. identical camera centres) makes points invalid; it never raises.

    Raises:
        SolverInputError: wrong shapes or types, or negative / non-finite filter values.
    """
    k0, k1 = as_points(kpts0, "kpts0", 2), as_points(kpts1, "kpts1", 2)
    same_length(k0, "kpts0", k1, "kpts1")
    cam0, cam1 = as_camera(camera0, "camera0"), as_camera(camera1, "camera1")
    p0, p1 = as_pose(pose0, "pose0"), as_pose(pose1, "pose1")
    _check_filters(max_reprojection_error_px, min_triangulation_angle_deg, min_depth, refine_iterations)

    points = np.full((len(k0), 3), np.nan)
    finite = np.all(np.isfinite(k0), axis=1) & np.all(np.isfinite(k1), axis=1)
    if not finite.any():
        return points, np.zeros(len(k0), dtype=bool)
    a, b = k0[finite], k1[finite]
    # Solve in a frame centred between the cameras (x_cam = R (X' + c) + t): conditions the linear system.
    c = 0.5 * (p0.center + p1.center)
    P0 = np.column_stack([p0.R, p0.t + p0.R @ c])
    P1 = np.column_stack([p1.R, p1.t + p1.R @ c])
    Xh = _dlt(cam0.unproject(a)[:, :2], cam1.unproject(b)[:, :2], P0, P1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        X = Xh[:, :3] / Xh[:, 3:] + c  # w = 0: a point at infinity, non-finite, rejected below
        X = _refine(X, [(cam0, p0, a), (cam1, p1, b)], refine_iterations)
        ok = _filters(X, a, b, cam0, p0, cam1, p1, max_reprojection_error_px, min_triangulation_angle_deg,
                      min_depth)
    valid = np.zeros(len(k0), dtype=bool)
    valid[np.flatnonzero(finite)[ok]] = True
    points[valid] = X[ok]
    return points, valid


def _filters(X: np.ndarray, a: np.ndarray, b: np.ndarray, cam0: Camera, p0: Pose, cam1: Camera, p1: Pose,
             max_err: float, min_angle: float, min_depth: float) -> np.ndarray:
    ok = np.all(np.isfinite(X), axis=1)
    ok &= (p0.transform(X)[:, 2] > min_depth) & (p1.transform(X)[:, 2] > min_depth)  # cheirality
    ok &= reprojection_errors_px(X, cam0, p0, a) <= max_err
    ok &= reprojection_errors_px(X, cam1, p1, b) <= max_err
    ok &= triangulation_angles_deg(X, p0.center, p1.center) >= min_angle
    return ok


def _check_filters(max_err: float, min_angle: float, min_depth: float, iterations: int) -> None:
    check_number(max_err, "max_reprojection_error_px")
    check_number(min_angle, "min_triangulation_angle_deg", low_inclusive=True, high=180.0)
    check_number(min_depth, "min_depth", low=-np.inf)
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise SolverInputError(f"refine_iterations must be a non-negative integer, got {iterations!r}")
