"""Input checks shared by the solvers.

Two kinds of bad input are told apart (see ``solvers.errors``):

* wrong *shape or type* (keypoints (N, 3), lengths that differ, a K matrix where a ``Camera`` is needed) can never
  work, so it raises :class:`SolverInputError` naming the argument;
* well-formed arrays whose *values* are unusable (NaN rows, too few points, collinear points) are geometry problems:
  the callers turn them into a failed result with a reason.

NaN policy: a correspondence with any non-finite coordinate is **dropped** before estimation (its inlier flag is
False). Triangulation marks its rejected points with NaN, so its output can be fed straight into PnP.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose


def as_points(value: Any, name: str, dim: int) -> np.ndarray:
    """``value`` as a float64 (N, dim) array, or SolverInputError naming ``name``."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise SolverInputError(f"{name} must be an array of shape (N, {dim}), got an unconvertible "
                               f"{type(value).__name__}: {exc}") from exc
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise SolverInputError(f"{name} must hold real numbers (int or float), got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise SolverInputError(f"{name} must have shape (N, {dim}), got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def same_length(a: np.ndarray, a_name: str, b: np.ndarray, b_name: str) -> None:
    if len(a) != len(b):
        raise SolverInputError(f"{a_name} and {b_name} must have the same number of rows (one per correspondence), "
                               f"got {len(a)} and {len(b)}")


def as_camera(value: Any, name: str) -> Camera:
    if not isinstance(value, Camera):
        raise SolverInputError(f"{name} must be a solvers.Camera (e.g. Camera.from_matrix(K, width, height)), "
                               f"got {type(value).__name__}")
    return value


def as_pose(value: Any, name: str) -> Pose:
    if not isinstance(value, Pose):
        raise SolverInputError(f"{name} must be a solvers.Pose (world-to-camera R, t), got {type(value).__name__}")
    return value


def finite_rows(*arrays: np.ndarray) -> np.ndarray:
    """(N,) bool: rows finite in every array."""
    mask = np.ones(len(arrays[0]), dtype=bool)
    for arr in arrays:
        mask &= np.all(np.isfinite(arr), axis=1)
    return mask


def is_collinear(points: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """True when (N, D) points lie (numerically) on one line or one point.

    The second singular value of the centred points is the RMS distance to the best-fit line (times sqrt(N)); it is
    compared with the first, so the test is scale free. ``rel_tol`` 1e-6 flags exact degeneracy only: noisy
    near-collinear data still reaches the solver, whose inlier count then decides.
    """
    if len(points) < 3:
        return True
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[0] == 0.0 or s[1] <= rel_tol * s[0])


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _is_integer(value: Any) -> bool:
    return _is_number(value) and float(value).is_integer()


def check_number(value: Any, name: str, *, low: float = 0.0, low_inclusive: bool = False,
                 high: float = np.inf) -> float:
    """``value`` as a finite float in ``(low, high)`` (``[low, high)`` if ``low_inclusive``), else SolverInputError."""
    above = _is_number(value) and (value >= low if low_inclusive else value > low)
    if not (above and np.isfinite(value) and value < high):
        bounds = f"{'[' if low_inclusive else '('}{low:g}, {high:g})"
        raise SolverInputError(f"{name} must be a finite number in {bounds}, got {value!r}")
    return float(value)


def check_options(options: dict, defaults: dict, what: str) -> dict:
    """Merge user ``options`` over ``defaults``; unknown names raise, listing the valid ones; bad values raise."""
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise SolverInputError(f"unknown option(s) {unknown} for {what}; valid options: {sorted(defaults)}")
    merged = {**defaults, **options}
    check_number(merged["max_error_px"], "option max_error_px")
    check_number(merged["confidence"], "option confidence", high=1.0)
    if "min_parallax_deg" in merged:
        check_number(merged["min_parallax_deg"], "option min_parallax_deg", low_inclusive=True, high=180.0)
    for key, low in (("max_iterations", 1), ("min_inliers", 0)):
        if not (_is_integer(merged[key]) and merged[key] >= low):
            raise SolverInputError(f"option {key} must be an integer >= {low}, got {merged[key]!r}")
    if merged["seed"] is not None and not _is_integer(merged["seed"]):
        raise SolverInputError(f"option seed must be an integer or None, got {merged['seed']!r}")
    if not isinstance(merged["refine"], (bool, np.bool_)):
        raise SolverInputError(f"option refine must be True or False, got {merged['refine']!r}")
    return merged


class BackendFailure(Exception):
    """Raised inside an adapter when a back end finds no usable model; the caller turns it into a failed result."""
