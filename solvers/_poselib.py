"""The only module that calls PoseLib. Supported: PoseLib 2.0.5 (tested); other versions handled where they differ.

What this adapter absorbs:

* **cameras**: 2.0.5 takes a ``poselib.Camera`` object (added in late 2024); older releases took a dict
  ``{"model", "width", "height", "params"}``. Both are built from a :class:`Camera`. PoseLib's pinhole model is
  ``u = fx x / z + cx``, the OpenCV pixel convention, so no pixel shift is needed.
* **option names**: 2.0.x options are plain dicts whose threshold keys are ``max_reproj_error`` (absolute) and
  ``max_epipolar_error`` (relative) and whose confidence key is ``success_prob``; newer development versions rename
  the thresholds ``max_error``. PoseLib silently ignores unknown keys, so the key is looked up in the installed
  defaults (``poselib.RansacOptions()``) instead of guessed; options that are objects rather than dicts get
  attributes set instead.
* **thresholds**: PoseLib takes both thresholds in pixels and divides them by the focal length itself (relative
  pose: by the mean focal of the two cameras), so ``max_error_px`` goes in unchanged. The refinement's robust
  ``loss_scale`` is set to half the threshold (pixels), PoseLib's own default, explicitly so it does not depend on
  the binding version.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from solvers._validation import BackendFailure
from solvers.camera import Camera


def _module() -> Any:
    import poselib  # lazy: importing solvers must not load PoseLib unless it is used
    return poselib


def version() -> str:
    return str(getattr(_module(), "__version__", "unknown"))


def make_camera(camera: Camera) -> Any:
    """A PoseLib PINHOLE camera (object where the binding has one, else the legacy dict)."""
    poselib = _module()
    params = [camera.fx, camera.fy, camera.cx, camera.cy]
    if hasattr(poselib, "Camera"):
        try:
            return poselib.Camera("PINHOLE", params, camera.width, camera.height)
        except TypeError:
            pass
    return {"model": "PINHOLE", "width": camera.width, "height": camera.height, "params": params}


def _defaults() -> Any:
    poselib = _module()
    return poselib.RansacOptions() if hasattr(poselib, "RansacOptions") else {}


def _keys(options: Any) -> set[str]:
    return set(options) if isinstance(options, dict) else {k for k in dir(options) if not k.startswith("_")}


def _pick(keys: set[str], candidates: tuple[str, ...], fallback: str) -> str:
    return next((k for k in candidates if k in keys), fallback)


def _assign(options: Any, values: dict) -> Any:
    if isinstance(options, dict):
        options.update(values)
        return options
    for key, value in values.items():
        setattr(options, key, value)
    return options


def _ransac_options(kind: str, max_error_px: float, confidence: float, max_iterations: int,
                    seed: int | None) -> Any:
    """RANSAC options for ``kind`` 'absolute' or 'relative' in the installed version's spelling."""
    options = _defaults()
    keys = _keys(options)
    threshold_names = {"absolute": ("max_reproj_error", "max_error"),
                       "relative": ("max_epipolar_error", "max_error")}[kind]
    values: dict[str, Any] = {
        _pick(keys, threshold_names, threshold_names[0]): float(max_error_px),
        _pick(keys, ("success_prob", "confidence"), "success_prob"): float(confidence),
        "max_iterations": int(max_iterations),
        "min_iterations": min(int(_get(options, "min_iterations", 1000)), int(max_iterations)),
    }
    if seed is not None:
        values["seed"] = int(seed)
    return _assign(options, values)


def _get(options: Any, key: str, default: Any) -> Any:
    return options.get(key, default) if isinstance(options, dict) else getattr(options, key, default)


def _bundle_options(max_error_px: float, refine: bool) -> Any:
    poselib = _module()
    options = poselib.BundleOptions() if hasattr(poselib, "BundleOptions") else {}
    values: dict[str, Any] = {"loss_scale": 0.5 * float(max_error_px)}
    if not refine:
        values["max_iterations"] = 0  # keep the RANSAC model as it is (LO inside RANSAC still runs)
    return _assign(options, values)


def _unpack(answer: Any, n: int, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pose, info = answer
    mask = np.asarray(_get(info, "inliers", []), dtype=bool).reshape(-1)
    if mask.shape != (n,):
        raise BackendFailure(f"PoseLib returned an inlier mask of shape {mask.shape} for {n} points ({what})")
    if int(_get(info, "num_inliers", mask.sum())) == 0:
        raise BackendFailure(f"PoseLib found no {what} (no inliers)")
    R, t = np.array(pose.R, dtype=float), np.array(pose.t, dtype=float).reshape(3)
    return R, t, mask


def relative_pose(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera, *, max_error_px: float,
                  confidence: float, max_iterations: int, seed: int | None, refine: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cam1_from_cam0 (R (3, 3), t (3,)) and inliers (N,) from pixel correspondences (N, 2)."""
    poselib = _module()
    answer = poselib.estimate_relative_pose(
        np.ascontiguousarray(kpts0), np.ascontiguousarray(kpts1), make_camera(camera0), make_camera(camera1),
        _ransac_options("relative", max_error_px, confidence, max_iterations, seed),
        _bundle_options(max_error_px, refine))
    return _unpack(answer, len(kpts0), "relative pose")


def absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: Camera, *, max_error_px: float,
                  confidence: float, max_iterations: int, seed: int | None, refine: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cam_from_world (R (3, 3), t (3,)) and inliers (N,) from pixels (N, 2) and world points (N, 3)."""
    poselib = _module()
    answer = poselib.estimate_absolute_pose(
        np.ascontiguousarray(points2D), np.ascontiguousarray(points3D), make_camera(camera),
        _ransac_options("absolute", max_error_px, confidence, max_iterations, seed),
        _bundle_options(max_error_px, refine))
    return _unpack(answer, len(points2D), "absolute pose")
