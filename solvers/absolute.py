"""Absolute pose (PnP) from 2D-3D correspondences, over OpenCV, pycolmap and PoseLib.

``estimate_absolute_pose(points2D, points3D, camera, method=..., **options)`` returns an :class:`AbsolutePoseResult`
with the world-to-camera pose. The inlier threshold is a reprojection error in pixels for every back end.

Add a back end by adding a function ``(points2D, points3D, camera, options) -> (R, t, inliers)`` to
``ABSOLUTE_METHODS``; it raises ``BackendFailure`` when it finds no model.
"""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from solvers import _poselib, _pycolmap
from solvers._validation import (BackendFailure, as_camera, as_points, check_options, finite_rows, is_collinear,
                                 same_length)
from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose
from solvers.results import AbsolutePoseResult

#: Options understood by every method.
DEFAULT_OPTIONS: dict[str, Any] = {
    "max_error_px": 4.0,      # reprojection error threshold in pixels
    "confidence": 0.9999,     # RANSAC success probability
    "max_iterations": 10000,  # RANSAC iteration cap
    "seed": None,             # int for repeatable sampling where the back end allows it
    "min_inliers": 12,        # fewer inliers than this is a failure
    "refine": True,           # non-linear refinement of the pose on the inliers (every back end)
}

#: Smallest input each back end accepts (OpenCV's RANSAC samples 4 points for P3P and 5 for the others; pycolmap
#: and PoseLib use P3P with 3 but then a 3-point "pose" explains its own sample only, so 4 are required).
MIN_POINTS: dict[str, int] = {"opencv-sqpnp": 5, "opencv-epnp": 5, "opencv-p3p": 4, "pycolmap": 4, "poselib": 4}

_Backend = Callable[[np.ndarray, np.ndarray, Camera, dict], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _opencv_backend(flag_name: str) -> _Backend:
    """solvePnPRansac with the minimal/closed-form solver ``flag_name``, then Levenberg-Marquardt on the inliers.

    OpenCV works in pixels directly (``reprojectionError`` is the pixel distance), so no conversion is needed. The
    inlier set is recomputed from the refined pose, so all back ends report "reprojection error <= threshold".
    """

    def run(points2D: np.ndarray, points3D: np.ndarray, camera: Camera,
            options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import cv2  # lazy, like the other back ends

        if options["seed"] is not None:
            cv2.setRNGSeed(int(options["seed"]))  # OpenCV's RANSAC draws from the global RNG
        K = camera.K
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            points3D, points2D, K, None, iterationsCount=int(options["max_iterations"]),
            reprojectionError=float(options["max_error_px"]), confidence=float(options["confidence"]),
            flags=getattr(cv2, flag_name))
        if not ok or idx is None or len(idx) < 3:
            raise BackendFailure(f"OpenCV solvePnPRansac ({flag_name}) found no pose")
        idx = idx.reshape(-1)
        if options["refine"]:
            rvec, tvec = cv2.solvePnPRefineLM(points3D[idx], points2D[idx], K, None, rvec, tvec)
        pose = Pose.from_rvec(rvec.reshape(3), tvec.reshape(3))
        return pose.R, pose.t, _reprojection_inliers(pose, points2D, points3D, camera, options["max_error_px"])

    return run


def _reprojection_inliers(pose: Pose, points2D: np.ndarray, points3D: np.ndarray, camera: Camera,
                          max_error_px: float) -> np.ndarray:
    Xc = pose.transform(points3D)
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(camera.project(Xc) - points2D, axis=1)
        return (Xc[:, 2] > 0) & (err <= max_error_px)


def _pycolmap_backend(points2D: np.ndarray, points3D: np.ndarray, camera: Camera,
                      options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pycolmap estimate_and_refine_absolute_pose: LO-RANSAC P3P + robust (Cauchy) refinement."""
    return _pycolmap.absolute_pose(points2D, points3D, camera, max_error_px=options["max_error_px"],
                                   confidence=options["confidence"], max_iterations=options["max_iterations"],
                                   seed=options["seed"], refine=options["refine"])


def _poselib_backend(points2D: np.ndarray, points3D: np.ndarray, camera: Camera,
                     options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PoseLib estimate_absolute_pose: LO-RANSAC P3P + robust refinement."""
    return _poselib.absolute_pose(points2D, points3D, camera, max_error_px=options["max_error_px"],
                                  confidence=options["confidence"], max_iterations=options["max_iterations"],
                                  seed=options["seed"], refine=options["refine"])


#: Registry: method name -> back end. Plain data, so a user can add one.
ABSOLUTE_METHODS: dict[str, _Backend] = {
    "opencv-sqpnp": _opencv_backend("SOLVEPNP_SQPNP"),
    "opencv-epnp": _opencv_backend("SOLVEPNP_EPNP"),
    "opencv-p3p": _opencv_backend("SOLVEPNP_P3P"),
    "pycolmap": _pycolmap_backend,
    "poselib": _poselib_backend,
}


def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: Camera, method: str = "pycolmap",
                           **options: Any) -> AbsolutePoseResult:
    """Estimate a camera's world-to-camera pose from 2D-3D correspondences.

    Args:
        points2D: (N, 2) pixel coordinates, OpenCV convention (top-left pixel centre at (0, 0)).
        points3D: (N, 3) world points; rows with NaN (e.g. rejected by ``triangulate``) are dropped.
        camera: the pinhole camera of the image.
        method: one of ``ABSOLUTE_METHODS`` ('opencv-sqpnp', 'opencv-epnp', 'opencv-p3p', 'pycolmap', 'poselib').
        **options: ``max_error_px`` (pixels, every back end), ``confidence``, ``max_iterations``, ``seed``,
            ``min_inliers``; see ``DEFAULT_OPTIONS``.

    Returns:
        AbsolutePoseResult: ``pose`` = cam_from_world, ``inliers`` (N,) bool (reprojection error within the
        threshold). Too few finite points, collinear 3D points, 2D points on one line (camera centre in the
        points' plane), too few inliers or a back-end error give ``success=False`` with a ``reason``.

    Raises:
        SolverInputError: wrong shapes or types, unknown method or option.
    """
    start = time.perf_counter()
    backend = _lookup(method)
    p2d, p3d = as_points(points2D, "points2D", 2), as_points(points3D, "points3D", 3)
    same_length(p2d, "points2D", p3d, "points3D")
    cam = as_camera(camera, "camera")
    opts = check_options(options, DEFAULT_OPTIONS, f"absolute pose method '{method}'")

    keep = finite_rows(p2d, p3d)
    inliers = np.zeros(len(p2d), dtype=bool)

    def fail(reason: str) -> AbsolutePoseResult:
        return AbsolutePoseResult(False, None, inliers, reason, time.perf_counter() - start, method)

    needed = max(MIN_POINTS.get(method, 4), int(opts["min_inliers"]))
    if keep.sum() < needed:
        return fail(f"{int(keep.sum())} finite 2D-3D correspondences (of {len(p2d)}); at least {needed} are needed "
                    f"({MIN_POINTS.get(method, 4)} for {method}, min_inliers={opts['min_inliers']})")
    reason = _degeneracy(p2d[keep], p3d[keep])
    if reason:
        return fail(reason)
    try:
        R, t, mask = backend(p2d[keep], p3d[keep], cam, opts)
    except BackendFailure as exc:
        return fail(str(exc))
    except Exception as exc:  # a back end crashing on odd input must not kill a batch
        return fail(f"{method} raised {type(exc).__name__}: {exc}")
    inliers[np.flatnonzero(keep)[mask]] = True
    return _finish(R, t, inliers, p2d, p3d, opts, fail, start, method)


def _degeneracy(p2d: np.ndarray, p3d: np.ndarray) -> str:
    """'' when the configuration can determine a pose, else why not."""
    if is_collinear(p3d):
        return "the 3D points are collinear: the rotation about their line is not determined"
    if is_collinear(p2d):
        return ("the 2D points are collinear: the camera centre lies in the plane of the 3D points "
                "(or all points lie on one line), so the pose is not determined")
    return ""


def _finish(R: np.ndarray, t: np.ndarray, inliers: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, opts: dict,
            fail: Callable[[str], AbsolutePoseResult], start: float, method: str) -> AbsolutePoseResult:
    """Post-checks shared by every back end: enough inliers, not degenerate, a finite proper pose."""
    if inliers.sum() < opts["min_inliers"]:
        return fail(f"only {int(inliers.sum())} inliers at {opts['max_error_px']} px "
                    f"(min_inliers={opts['min_inliers']}): no pose explains the correspondences")
    reason = _degeneracy(p2d[inliers], p3d[inliers])
    if reason:
        return fail(f"the inliers are degenerate: {reason}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return fail(f"{method} returned a non-finite pose")
    try:
        pose = Pose(R, t)
    except SolverInputError as exc:
        return fail(f"{method} returned an invalid rotation: {exc}")
    return AbsolutePoseResult(True, pose, inliers, "", time.perf_counter() - start, method)


def _lookup(method: str) -> _Backend:
    if not isinstance(method, str) or method not in ABSOLUTE_METHODS:
        raise SolverInputError(f"unknown absolute pose method {method!r}; valid methods: {sorted(ABSOLUTE_METHODS)}")
    return ABSOLUTE_METHODS[method]
