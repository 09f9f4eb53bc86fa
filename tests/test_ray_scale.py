"""The distance along a known ray (``solvers.scale_along_ray``) and the single-view pose it completes, on hand-made
geometry: cameras and points are placed first, pixels projected from them, so the expected distance is known
exactly. Milliseconds each."""
from __future__ import annotations

import numpy as np
import pytest

from peng_geo.localise.edge import ground_points
from solvers import (Camera, Pose, SolverInputError, camera_rotation, estimate_relative_pose, rotation_error_deg,
                     scale_along_ray)

CAM = Camera.from_fov(70.0, 640, 480)


def _project(pose: Pose, X: np.ndarray, camera: Camera = CAM) -> np.ndarray:
    return camera.project((X - pose.center) @ pose.R.T)


def _scene(seed: int = 0, n: int = 30) -> tuple[Pose, np.ndarray, np.ndarray]:
    """A camera 3 m east and 4 m north of the ray's origin, looking north-east, and points 10-30 m ahead of it."""
    rng = np.random.default_rng(seed)
    pose = Pose.from_center(camera_rotation(30.0, 4.0, -1.5), np.array([3.0, 4.0, 1.6]))
    depth = rng.uniform(10.0, 30.0, n)
    rays = CAM.unproject(np.column_stack([rng.uniform(20, 620, n), rng.uniform(20, 460, n)]))
    X = pose.center + (rays * depth[:, None]) @ pose.R
    return pose, X, _project(pose, X)


def test_the_distance_along_the_ray_is_recovered_from_noisy_points_among_outliers():
    pose, X, px = _scene()
    origin = np.array([0.0, 0.0, 1.5])
    rng = np.random.default_rng(1)
    px = px + rng.normal(0.0, 0.5, px.shape)
    px[:8] += rng.uniform(30.0, 80.0, (8, 2))                   # eight wrong matches
    fit = scale_along_ray(pose.R, origin, pose.center - origin, px, X, CAM)
    assert fit.success
    true_s = float(np.linalg.norm(pose.center - origin))
    assert abs(fit.scale - true_s) < 0.05
    assert not fit.inliers[:8].any() and fit.inliers[8:].sum() >= 20
    assert np.linalg.norm(fit.pose.center - pose.center) < 0.05
    assert 0 < fit.scale_sigma < 0.05 and abs(fit.scale - true_s) < 4 * fit.scale_sigma


def test_four_points_place_the_camera_where_a_pnp_needs_a_dozen():
    pose, X, px = _scene(seed=2, n=4)
    origin = np.array([-2.0, -6.0, 1.6])
    fit = scale_along_ray(pose.R, origin, pose.center - origin, px, X, CAM, min_inliers=4)
    assert fit.success and fit.num_inliers == 4
    assert np.linalg.norm(fit.pose.center - pose.center) < 1e-6


def test_points_that_agree_on_no_distance_are_a_failure_with_its_reason():
    pose, X, px = _scene(seed=3, n=12)
    origin = np.zeros(3)
    rng = np.random.default_rng(4)
    wrong = X[rng.permutation(len(X))]                          # every pixel paired with another point
    fit = scale_along_ray(pose.R, origin, pose.center - origin, px, wrong, CAM, max_error_px=2.0)
    assert not fit.success and fit.pose is None and "no distance along the ray" in fit.reason
    few = scale_along_ray(pose.R, origin, pose.center - origin, px[:3], X[:3], CAM, min_inliers=4)
    assert not few.success and "3 2D-3D points (4 needed)" in few.reason


def test_a_ray_that_must_run_backwards_is_no_solution():
    """The relative pose fixes the sign of the direction: a camera behind the origin is not on the ray."""
    pose, X, px = _scene(seed=5)
    origin = np.array([0.0, 0.0, 1.6])
    fit = scale_along_ray(pose.R, origin, origin - pose.center, px, X, CAM)
    assert not fit.success


def test_bad_rays_are_input_errors():
    pose, X, px = _scene()
    with pytest.raises(SolverInputError, match="direction"):
        scale_along_ray(pose.R, np.zeros(3), np.zeros(3), px, X, CAM)
    with pytest.raises(SolverInputError):
        scale_along_ray(pose.R, np.zeros(3), np.ones(3), px[:5], X, CAM)


def test_a_relative_pose_and_four_points_give_the_metric_pose():
    """The single-view pose end to end: the relative pose of a query to one posed reference (essential matrix from
    their matches) gives the rotation and the direction; four metric points the distance. Centimetres, against
    the query's placed pose."""
    ref = Pose.from_center(camera_rotation(20.0, 6.0, 1.0), np.array([10.0, 5.0, 1.6]))
    query = Pose.from_center(camera_rotation(28.0, -2.0, 0.0), np.array([8.0, -1.0, 2.4]))
    rng = np.random.default_rng(6)
    X = ref.center + (CAM.unproject(np.column_stack([rng.uniform(20, 620, 200), rng.uniform(20, 460, 200)]))
                      * rng.uniform(12.0, 40.0, (200, 1))) @ ref.R
    seen = np.all(np.isfinite(_project(query, X)), axis=1)
    X = X[seen]
    px_ref = _project(ref, X) + rng.normal(0, 0.3, (len(X), 2))
    px_q = _project(query, X) + rng.normal(0, 0.3, (len(X), 2))
    rel = estimate_relative_pose(px_ref, px_q, CAM, CAM, max_error_px=1.0, seed=0)
    assert rel.success
    R = rel.pose.R @ ref.R
    direction = ref.R.T @ (-(rel.pose.R.T @ rel.pose.t))
    fit = scale_along_ray(R, ref.center, direction, px_q[:4], X[:4], CAM)
    assert fit.success
    assert rotation_error_deg(R, query.R) < 0.3
    assert np.linalg.norm(fit.pose.center - query.center) < 0.1


def test_ground_points_are_where_a_references_rays_meet_the_ground():
    """A reference 2 m above the ground (z = 0) pitched down: pixels of ground points placed first come back to
    those points; a pixel above the horizon and one whose ground point is too far give NaN."""
    ref = Pose.from_center(camera_rotation(0.0, -10.0, 0.0), np.array([1.0, 2.0, 2.0]))
    G = np.array([[1.0, 8.0, 0.0], [3.0, 12.0, 0.0], [-2.0, 20.0, 0.0], [0.5, 60.0, 0.0]])
    px = _project(ref, G)
    sky = _project(ref, np.array([[1.0, 30.0, 8.0]]))
    out = ground_points(CAM, ref, np.vstack([px, sky]), max_distance_m=30.0)
    np.testing.assert_allclose(out[:3], G[:3], atol=1e-9)
    assert np.all(np.isnan(out[3:]))
