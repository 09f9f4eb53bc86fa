"""The only module that calls pycolmap. Supported: pycolmap 4.2.1 (tested); 3.x names are handled where they differ.

What this adapter absorbs:

* **pixel convention**: pycolmap puts the centre of the top-left pixel at (0.5, 0.5), OpenCV (and this project) at
  (0, 0). Keypoints and the principal point get +0.5 here, and only here. (For a pinhole camera both shifts cancel in
  the geometry, but doing it keeps every pycolmap object a correct COLMAP camera.)
* **names that moved**: 4.x ``estimate_and_refine_absolute_pose`` / 3.x ``absolute_pose_estimation``;
  4.x ``estimate_relative_pose`` + ``refine_relative_pose`` (tangent Sampson error, pixels) / 3.x
  ``estimate_essential_matrix``; result keys ``inlier_mask`` / ``inliers``; ``Rigid3d.rotation.matrix()``.
* **thresholds**: COLMAP's ``RANSACOptions.max_error`` is in pixels for every call used here (COLMAP converts it to
  normalised units with each camera's focal length internally), so the caller's ``max_error_px`` goes in as is.
* **failures**: pycolmap returns None (or raises) when it finds no model; both become :class:`BackendFailure`.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from solvers._validation import BackendFailure
from solvers.camera import Camera

_PIXEL_SHIFT = 0.5  # OpenCV pixel centre (0, 0) -> COLMAP pixel centre (0.5, 0.5)


def _module() -> Any:
    import pycolmap  # lazy: importing solvers must not load pycolmap unless it is used
    return pycolmap


def version() -> str:
    return str(getattr(_module(), "__version__", "unknown"))


def to_colmap_pixels(points: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates (N, 2) -> COLMAP pixel coordinates (N, 2)."""
    return np.ascontiguousarray(points, dtype=np.float64) + _PIXEL_SHIFT


def make_camera(camera: Camera) -> Any:
    """A pycolmap PINHOLE camera equal to ``camera`` (principal point shifted to COLMAP's convention)."""
    pycolmap = _module()
    params = [camera.fx, camera.fy, camera.cx + _PIXEL_SHIFT, camera.cy + _PIXEL_SHIFT]
    try:
        return pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height, params=params)
    except TypeError:  # very old bindings took positional arguments only
        return pycolmap.Camera("PINHOLE", camera.width, camera.height, params)


def _set_if_present(obj: Any, name: str, value: Any) -> None:
    if hasattr(obj, name):
        setattr(obj, name, value)


def _ransac_options(ransac: Any, max_error_px: float, confidence: float, max_iterations: int,
                    seed: int | None) -> Any:
    ransac.max_error = float(max_error_px)
    ransac.confidence = float(confidence)
    ransac.max_num_trials = int(max_iterations)
    _set_if_present(ransac, "min_num_trials", min(int(getattr(ransac, "min_num_trials", 0)), int(max_iterations)))
    if seed is not None:
        _set_if_present(ransac, "random_seed", int(seed))  # absent in old versions: runs are then not repeatable
    return ransac


def _rigid_to_Rt(rigid: Any) -> tuple[np.ndarray, np.ndarray]:
    """pycolmap Rigid3d (any 3.x/4.x spelling) -> (R (3, 3), t (3,))."""
    if hasattr(rigid, "rotation") and hasattr(rigid.rotation, "matrix"):
        return np.array(rigid.rotation.matrix(), dtype=float), np.array(rigid.translation, dtype=float).reshape(3)
    T = np.asarray(rigid.matrix(), dtype=float)
    return T[:3, :3], T[:3, 3]


def _inlier_mask(answer: dict, n: int) -> np.ndarray:
    mask = answer.get("inlier_mask", answer.get("inliers"))
    if mask is None:
        raise BackendFailure("pycolmap returned no inlier mask")
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    if mask.shape != (n,):
        raise BackendFailure(f"pycolmap returned an inlier mask of shape {mask.shape} for {n} points")
    return mask


def _pose_of(answer: dict | None, key: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    if answer is None or answer.get("success", True) is False:
        raise BackendFailure(f"pycolmap found no {what} (RANSAC returned no model)")
    if key in answer:
        return _rigid_to_Rt(answer[key])
    raise BackendFailure(f"pycolmap {what} answer lacks '{key}' (keys: {sorted(answer)})")


def relative_pose(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, camera1: Camera, *, max_error_px: float,
                  confidence: float, max_iterations: int, seed: int | None, refine: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cam1_from_cam0 (R (3, 3), t (3,)) and inliers (N,) from pixel correspondences (N, 2) in OpenCV convention."""
    pycolmap = _module()
    p0, p1 = to_colmap_pixels(kpts0), to_colmap_pixels(kpts1)
    c0, c1 = make_camera(camera0), make_camera(camera1)
    options = _ransac_options(pycolmap.RANSACOptions(), max_error_px, confidence, max_iterations, seed)
    if hasattr(pycolmap, "refine_relative_pose"):  # 4.x: direct relative pose + final refinement on the inliers
        answer = pycolmap.estimate_relative_pose(c0, p0, c1, p1, options)
        R, t = _pose_of(answer, "cam2_from_cam1", "relative pose")
        mask = _inlier_mask(answer, len(p0))
        if refine:  # the estimator's LO refines intermediate models but not the returned one
            refined = pycolmap.refine_relative_pose(answer["cam2_from_cam1"], c0, p0, c1, p1, mask)
            if refined is not None and "cam2_from_cam1" in refined:
                R, t = _rigid_to_Rt(refined["cam2_from_cam1"])
        return R, t, mask
    answer = pycolmap.estimate_essential_matrix(p0, p1, c0, c1, options)  # 3.x
    R, t = _pose_of(answer, "cam2_from_cam1", "essential matrix")
    return R, t, _inlier_mask(answer, len(p0))


def absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: Camera, *, max_error_px: float,
                  confidence: float, max_iterations: int, seed: int | None, refine: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cam_from_world (R (3, 3), t (3,)) and inliers (N,) from pixels (N, 2, OpenCV convention) and points (N, 3)."""
    pycolmap = _module()
    p2d, p3d = to_colmap_pixels(points2D), np.ascontiguousarray(points3D, dtype=np.float64)
    cam = make_camera(camera)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    _ransac_options(estimation.ransac, max_error_px, confidence, max_iterations, seed)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    if not refine:
        answer = pycolmap.estimate_absolute_pose(p2d, p3d, cam, estimation)
    elif hasattr(pycolmap, "estimate_and_refine_absolute_pose"):  # 3.11+ / 4.x name
        answer = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, cam, estimation, refinement)
    else:  # 3.x before the rename
        answer = pycolmap.absolute_pose_estimation(p2d, p3d, cam, estimation, refinement)
    R, t = _pose_of(answer, "cam_from_world", "absolute pose")
    return R, t, _inlier_mask(answer, len(p2d))


def bundle_adjust(points: np.ndarray, point_of: np.ndarray, view_of: np.ndarray, pixels: np.ndarray,
                  cameras: list[Camera], poses: list[tuple[np.ndarray, np.ndarray]], loss_scale_px: float,
                  max_iterations: int) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """COLMAP's (Ceres, Schur-complement) bundle adjustment of poses and points from pixels alone: intrinsics held,
    the gauge fixed by two cameras (``TWO_CAMS_FROM_WORLD``: the first view's pose and the second's distance to it),
    Cauchy loss of scale ``loss_scale_px``. ``points`` (N, 3); observation m sees point ``point_of[m]`` in view
    ``view_of[m]`` at OpenCV ``pixels[m]``; ``poses`` (R, t) world-to-camera per view. Returns the adjusted points
    (N, 3; unobserved ones unchanged) and poses."""
    pycolmap = _module()
    rec = pycolmap.Reconstruction()
    config = pycolmap.BundleAdjustmentConfig()
    rows_of: list[np.ndarray] = []
    for v, (camera, (R, t)) in enumerate(zip(cameras, poses)):
        cam = make_camera(camera)
        cam.camera_id = v + 1
        rec.add_camera_with_trivial_rig(cam)
        rows = np.flatnonzero(view_of == v)
        rows_of.append(rows)
        image = pycolmap.Image(name=f"view{v}", keypoints=to_colmap_pixels(pixels[rows]), camera_id=v + 1,
                               image_id=v + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, float)),
                                                                 np.asarray(t, float)))
        config.add_image(v + 1)
        config.set_constant_cam_intrinsics(v + 1)
    element_of = {int(m): (int(view_of[m]) + 1, k) for rows in rows_of for k, m in enumerate(rows)}
    point_ids = {}
    for p in np.unique(point_of):
        track = pycolmap.Track()
        for m in np.flatnonzero(point_of == p):
            track.add_element(*element_of[int(m)])
        point_ids[int(p)] = rec.add_point3D(np.asarray(points[p], float), track, np.zeros(3, np.uint8))
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    options.ceres.solver_options.num_threads = 1
    # Ceres logs (glog WARNING) each rejected Levenberg-Marquardt step ("Unable to perform dense Cholesky
    # factorization") and retries with more damping: normal for far points, noise on the user's terminal.
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    finally:
        pycolmap.logging.minloglevel = level
    out_points = np.array(points, float, copy=True)
    for p, pid in point_ids.items():
        out_points[p] = np.asarray(rec.points3D[pid].xyz, float)
    out_poses = [_rigid_to_Rt(rec.images[v + 1].cam_from_world()) for v in range(len(cameras))]
    return out_points, out_poses
