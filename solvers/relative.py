"""Relative pose (camera0 -> camera1) from 2D-2D correspondences, over OpenCV, PoseLib and pycolmap.

``estimate_relative_pose(kpts0, kpts1, camera0, camera1, method=..., **options)`` returns a
:class:`RelativePoseResult` whose pose maps camera0 coordinates to camera1 coordinates, ``x1 = R x0 + t``,
``|t| = 1``. Thresholds are in pixels for every back end (see each back end for how they are converted).

Add a back end by adding a function ``(kpts0, kpts1, camera0, camera1, options) -> (R, t, inliers)`` to
``RELATIVE_METHODS``; it raises ``BackendFailure`` when it finds no model.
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
from solvers.results import RelativePoseResult

MIN_POINTS = 5  # the five-point solver's sample; every back end here needs it

#: Options understood by every method (pixels, probability, iterations).
DEFAULT_OPTIONS: dict[str, Any] = {
    "max_error_px": 1.0,     # epipolar (Sampson-type) error threshold in pixels
    "confidence": 0.9999,    # RANSAC success probability
    "max_iterations": 10000,  # RANSAC iteration cap
    "seed": None,            # int for repeatable sampling where the back end allows it
    "min_inliers": 15,       # fewer inliers than this is a failure (COLMAP's two-view default)
    "refine": True,          # non-linear refinement of the pose on the inliers (every back end)
    "min_parallax_deg": 0.1,  # median rotation-compensated ray angle of the inliers below this is a failure
}

_Backend = Callable[[np.ndarray, np.ndarray, Camera, Camera, dict], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _opencv_backend(flag_name: str) -> _Backend:
    """findEssentialMat with RANSAC flag ``flag_name`` on normalised coordinates, then recoverPose.

    Points are normalised with each camera's own K (so two different cameras work; OpenCV's K-taking overload
    assumes one shared K), and the pixel threshold becomes ``max_error_px / f`` with ``f`` the mean of the four
    focal lengths - the same conversion PoseLib and COLMAP apply internally.
    """

    def run(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera,
            options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import cv2  # lazy, like the other back ends

        n0 = np.ascontiguousarray(camera0.unproject(kpts0)[:, :2])
        n1 = np.ascontiguousarray(camera1.unproject(kpts1)[:, :2])
        focal = np.mean([camera0.fx, camera0.fy, camera1.fx, camera1.fy])
        if options["seed"] is not None:
            cv2.setRNGSeed(int(options["seed"]))  # OpenCV's RANSAC draws from the global RNG
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=getattr(cv2, flag_name),
                                       prob=options["confidence"], threshold=options["max_error_px"] / focal,
                                       maxIters=int(options["max_iterations"]))
        if E is None or mask is None or E.size == 0:
            raise BackendFailure(f"OpenCV findEssentialMat ({flag_name}) found no essential matrix")
        R, t, inliers = _best_decomposition(cv2, E.reshape(-1, 3, 3), n0, n1, mask)
        if options["refine"]:
            R, t, inliers = _refine_and_reselect(R, t, n0, n1, inliers, options["max_error_px"] / focal)
        return R, t, inliers

    return run


def _best_decomposition(cv2: Any, candidates: np.ndarray, n0: np.ndarray, n1: np.ndarray,
                        mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """recoverPose on each E candidate (the 5-point solver can return up to 10); keep the one most points agree with."""
    best = None
    for E in candidates:
        count, R, t, pose_mask = cv2.recoverPose(E, n0, n1, np.eye(3), mask=mask.copy())
        if best is None or count > best[0]:
            best = (count, R, t.reshape(3), pose_mask.reshape(-1) > 0)
    if best is None or best[0] == 0:
        raise BackendFailure("OpenCV recoverPose: no decomposition of E puts the inliers in front of both cameras")
    return best[1], best[2], best[3]


def _sampson_residuals(R: np.ndarray, t: np.ndarray, n0: np.ndarray, n1: np.ndarray) -> np.ndarray:
    """Sampson distances (N,) of normalised correspondences (N, 2) to the epipolar geometry E = [t]x R."""
    E = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R
    x0 = np.column_stack([n0, np.ones(len(n0))])
    x1 = np.column_stack([n1, np.ones(len(n1))])
    Ex0, Etx1 = x0 @ E.T, x1 @ E
    num = np.sum(x1 * Ex0, axis=1)
    den = np.sqrt(Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _refine_and_reselect(R: np.ndarray, t: np.ndarray, n0: np.ndarray, n1: np.ndarray, inliers: np.ndarray,
                         threshold: float, rounds: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refit the pose robustly to every correspondence in front of both cameras, then re-select the inliers.

    OpenCV returns the best minimal-sample model and that model's inliers, without refitting. Refitting to those
    inliers only is biased: a 1 px band around a wrong model keeps the noise that agrees with it (measured: 0.3 deg
    off on 0.5 px noise). A Cauchy loss over all points (scale half the threshold, PoseLib's choice) is not,
    given a start this close. ``threshold`` is in normalised units.
    """
    for _ in range(rounds):
        support = _in_front(R, t, n0, n1)
        if support.sum() < MIN_POINTS:
            break
        R, t = refine_relative_pose_sampson(R, t, n0[support], n1[support], threshold)
        updated = (np.abs(_sampson_residuals(R, t, n0, n1)) <= threshold) & _in_front(R, t, n0, n1)
        if updated.sum() < MIN_POINTS:
            break
        converged = np.array_equal(updated, inliers)
        inliers = updated
        if converged:
            break
    return R, t, inliers


def _in_front(R: np.ndarray, t: np.ndarray, n0: np.ndarray, n1: np.ndarray) -> np.ndarray:
    """(N,) bool: the two rays meet in front of both cameras (depths of the closest points of the rays > 0)."""
    a = np.column_stack([n0, np.ones(len(n0))]) @ R.T  # ray 0 in camera-1 coordinates
    b = np.column_stack([n1, np.ones(len(n1))])
    # Solve d0 a - d1 b = -t in the least-squares sense per point (2x2 normal equations).
    aa, bb, ab = np.sum(a * a, 1), np.sum(b * b, 1), np.sum(a * b, 1)
    at, bt = a @ t, b @ t
    det = aa * bb - ab**2
    with np.errstate(divide="ignore", invalid="ignore"):
        d0 = (-at * bb + ab * bt) / det
        d1 = (ab * at - aa * bt) / -det
    return (d0 > 0) & (d1 > 0)


def refine_relative_pose_sampson(R: np.ndarray, t: np.ndarray, n0: np.ndarray, n1: np.ndarray,
                                 threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimise a robust (Cauchy, scale ``threshold / 2``) Sampson error over the 5-DoF relative pose.

    R (3, 3), t (3,) the start; n0, n1 (N, 2) normalised coordinates; ``threshold`` the inlier threshold in
    normalised units. The rotation is updated by an axis-angle increment, the unit translation within its tangent
    plane. Returns the refined (R, t), or the start if the optimiser does not lower the cost.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    t0 = t / np.linalg.norm(t)
    basis = np.linalg.svd(t0[None, :])[2][1:].T  # (3, 2): two unit vectors orthogonal to t0

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tx = t0 + basis @ x[3:]
        return Rotation.from_rotvec(x[:3]).as_matrix() @ R, tx / np.linalg.norm(tx)

    def residuals(x: np.ndarray) -> np.ndarray:
        return _sampson_residuals(*unpack(x), n0, n1) / threshold  # in threshold units: well scaled

    start_cost = _cauchy_cost(residuals(np.zeros(5)), 0.5)
    fit = least_squares(residuals, np.zeros(5), loss="cauchy", f_scale=0.5, method="trf", max_nfev=200)
    if not np.all(np.isfinite(fit.x)) or not fit.cost <= start_cost:
        return R, t0
    return unpack(fit.x)


def _cauchy_cost(r: np.ndarray, scale: float) -> float:
    """scipy's cost for loss='cauchy': 0.5 * scale^2 * sum(log(1 + (r / scale)^2))."""
    return float(0.5 * scale**2 * np.sum(np.log1p((r / scale) ** 2)))


def _poselib_backend(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera,
                     options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PoseLib estimate_relative_pose: LO-RANSAC with the 5-point solver and a robust final refinement."""
    return _poselib.relative_pose(kpts0, kpts1, camera0, camera1, max_error_px=options["max_error_px"],
                                  confidence=options["confidence"], max_iterations=options["max_iterations"],
                                  seed=options["seed"], refine=options["refine"])


def _pycolmap_backend(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera,
                      options: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pycolmap relative pose (4.x; essential matrix on 3.x), LO-RANSAC + refinement on the inliers."""
    return _pycolmap.relative_pose(kpts0, kpts1, camera0, camera1, max_error_px=options["max_error_px"],
                                   confidence=options["confidence"], max_iterations=options["max_iterations"],
                                   seed=options["seed"], refine=options["refine"])


#: Registry: method name -> back end. Plain data, so a user can add one.
RELATIVE_METHODS: dict[str, _Backend] = {
    "opencv-ransac": _opencv_backend("RANSAC"),
    "opencv-magsac": _opencv_backend("USAC_MAGSAC"),
    "poselib": _poselib_backend,
    "pycolmap": _pycolmap_backend,
}


def estimate_relative_pose(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera,
                           method: str = "opencv-magsac", **options: Any) -> RelativePoseResult:
    """Estimate the pose of camera1 relative to camera0 from matched keypoints.

    Args:
        kpts0: (N, 2) pixel coordinates in image 0, OpenCV convention (top-left pixel centre at (0, 0)).
        kpts1: (N, 2) matching pixel coordinates in image 1.
        camera0, camera1: the two pinhole cameras (may differ).
        method: one of ``RELATIVE_METHODS`` ('opencv-ransac', 'opencv-magsac', 'poselib', 'pycolmap').
        **options: ``max_error_px`` (pixels, every back end), ``confidence``, ``max_iterations``, ``seed``,
            ``min_inliers``; see ``DEFAULT_OPTIONS``.

    Returns:
        RelativePoseResult: ``pose`` = cam1_from_cam0 with unit translation, ``inliers`` (N,) bool. Rows with
        non-finite coordinates are dropped (inlier False). Too few points, collinear points, too few inliers or a
        back-end error give ``success=False`` with a ``reason``.

    Raises:
        SolverInputError: wrong shapes or types, unknown method or option.
    """
    start = time.perf_counter()
    backend = _lookup(method)
    k0, k1 = as_points(kpts0, "kpts0", 2), as_points(kpts1, "kpts1", 2)
    same_length(k0, "kpts0", k1, "kpts1")
    cam0, cam1 = as_camera(camera0, "camera0"), as_camera(camera1, "camera1")
    opts = check_options(options, DEFAULT_OPTIONS, f"relative pose method '{method}'")

    keep = finite_rows(k0, k1)
    inliers = np.zeros(len(k0), dtype=bool)

    def fail(reason: str) -> RelativePoseResult:
        return RelativePoseResult(False, None, inliers, reason, time.perf_counter() - start, method)

    needed = max(MIN_POINTS, int(opts["min_inliers"]))
    if keep.sum() < needed:
        return fail(f"{int(keep.sum())} finite correspondences (of {len(k0)}); at least {needed} are needed "
                    f"(5 for the solver, min_inliers={opts['min_inliers']})")
    if is_collinear(k0[keep]) or is_collinear(k1[keep]):
        return fail("the keypoints are collinear in one image: the essential matrix is not determined")
    try:
        R, t, mask = backend(k0[keep], k1[keep], cam0, cam1, opts)
    except BackendFailure as exc:
        return fail(str(exc))
    except Exception as exc:  # a back end crashing on odd input must not kill a batch
        return fail(f"{method} raised {type(exc).__name__}: {exc}")
    inliers[np.flatnonzero(keep)[mask]] = True
    parallax = _median_parallax_deg(R, cam0.unproject(k0[inliers]), cam1.unproject(k1[inliers]))
    return _finish(R, t, inliers, opts, fail, start, method, parallax)


def _median_parallax_deg(R: np.ndarray, rays0: np.ndarray, rays1: np.ndarray) -> float:
    """Median angle (degrees) between camera-1 rays and the rotated camera-0 rays; 0 for a pure rotation."""
    if len(rays0) == 0 or not np.all(np.isfinite(R)):
        return float("nan")
    a = rays0 @ R.T
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = rays1 / np.linalg.norm(rays1, axis=1, keepdims=True)
    return float(np.degrees(np.median(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))))


def _finish(R: np.ndarray, t: np.ndarray, inliers: np.ndarray, opts: dict, fail: Callable[[str], RelativePoseResult],
            start: float, method: str, parallax_deg: float) -> RelativePoseResult:
    """Post-checks shared by every back end: enough inliers, enough parallax, a finite pose, a non-zero t."""
    if inliers.sum() < opts["min_inliers"]:
        return fail(f"only {int(inliers.sum())} inliers at {opts['max_error_px']} px "
                    f"(min_inliers={opts['min_inliers']}): no consistent two-view geometry")
    if not parallax_deg >= opts["min_parallax_deg"]:
        # A (near) pure rotation: R is fine but t is noise, and any returned t would be a silent guess.
        return fail(f"median parallax of the inliers is {parallax_deg:.3g} deg (< min_parallax_deg="
                    f"{opts['min_parallax_deg']}): no baseline, the translation is not determined")
    norm = float(np.linalg.norm(t))
    if not (np.all(np.isfinite(R)) and np.isfinite(norm) and norm > 1e-12):
        return fail(f"{method} returned a non-finite pose or a zero translation")
    try:
        pose = Pose(R, t / norm)
    except SolverInputError as exc:
        return fail(f"{method} returned an invalid rotation: {exc}")
    return RelativePoseResult(True, pose, inliers, "", time.perf_counter() - start, method,
                              {"median_parallax_deg": parallax_deg})


def _lookup(method: str) -> _Backend:
    if not isinstance(method, str) or method not in RELATIVE_METHODS:
        raise SolverInputError(f"unknown relative pose method {method!r}; valid methods: {sorted(RELATIVE_METHODS)}")
    return RELATIVE_METHODS[method]
