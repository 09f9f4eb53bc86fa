"""Relative pose, triangulation and absolute pose against synthetic ground truth, for every back end.

Scenes: random 3D points in front of two or three cameras with known poses (different intrinsics per camera),
Gaussian pixel noise and uniformly random outliers. Degenerate inputs must give failed results with reasons; wrong
shapes and types must raise SolverInputError naming the argument.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, note, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from solvers import (ABSOLUTE_METHODS, RELATIVE_METHODS, Camera, Pose, SolverInputError, estimate_absolute_pose,
                     estimate_relative_pose, rotation_error_deg, translation_direction_error_deg, triangulate)
from solvers.relative import _sampson_residuals

CAM0 = Camera(600.0, 600.0, 399.5, 299.5, 800, 600)
CAM1 = Camera(750.0, 740.0, 405.0, 290.0, 800, 600)  # a different camera: back ends must normalise per camera


@dataclass
class Scene:
    X: np.ndarray          # (N, 3) world points
    pose0: Pose            # world-to-camera0 (identity)
    pose1: Pose            # world-to-camera1
    kpts0: np.ndarray      # (N, 2) noisy pixels in camera 0
    kpts1: np.ndarray      # (N, 2) noisy pixels in camera 1, outliers replaced by random pixels
    outliers: np.ndarray   # (N,) bool


def make_scene(seed: int, n: int = 300, noise_px: float = 0.5, outlier_ratio: float = 0.25,
               max_angle_rad: float = 0.3, baseline: float = 1.5) -> Scene:
    rng = np.random.default_rng(seed)
    X = rng.uniform([-4.0, -3.0, 6.0], [4.0, 3.0, 15.0], (n, 3))
    R = Rotation.from_rotvec(rng.uniform(-max_angle_rad, max_angle_rad, 3)).as_matrix()
    C = rng.normal(size=3)
    C *= baseline / np.linalg.norm(C)
    pose0, pose1 = Pose.identity(), Pose.from_center(R, C)
    k0 = CAM0.project(pose0.transform(X)) + rng.normal(0, noise_px, (n, 2))
    k1 = CAM1.project(pose1.transform(X)) + rng.normal(0, noise_px, (n, 2))
    outliers = rng.random(n) < outlier_ratio
    k1[outliers] = rng.uniform([0, 0], [800, 600], (int(outliers.sum()), 2))
    return Scene(X, pose0, pose1, k0, k1, outliers)


# ---------------------------------------------------------------------------------------------------------------------
# Relative pose
# ---------------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", sorted(RELATIVE_METHODS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relative_pose_recovers_ground_truth(method: str, seed: int) -> None:
    s = make_scene(seed)
    res = estimate_relative_pose(s.kpts0, s.kpts1, CAM0, CAM1, method, seed=seed)
    assert res.success, res.reason
    gt = s.pose1 @ s.pose0.inverse()
    assert rotation_error_deg(res.pose.R, gt.R) < 0.5
    assert translation_direction_error_deg(res.pose.t, gt.t) < 2.0
    assert np.linalg.norm(res.pose.t) == pytest.approx(1.0)
    assert res.method == method and res.reason == "" and res.runtime_s > 0
    # Inliers: almost all true inliers kept, (almost) no outlier accepted.
    assert res.num_inliers == res.inliers.sum() and res.inliers.shape == (len(s.X),)
    assert (res.inliers & ~s.outliers).sum() >= 0.9 * (~s.outliers).sum()
    assert (res.inliers & s.outliers).sum() <= 3
    # The reported essential matrix is consistent with the ground-truth correspondences (normalised coordinates).
    n0, n1 = CAM0.unproject(s.kpts0)[~s.outliers, :2], CAM1.unproject(s.kpts1)[~s.outliers, :2]
    assert np.median(np.abs(_sampson_residuals(res.pose.R, res.pose.t, n0, n1))) * 600 < 1.0
    E = res.essential_matrix
    x0, x1 = CAM0.unproject(s.kpts0[~s.outliers]), CAM1.unproject(s.kpts1[~s.outliers])
    assert np.median(np.abs(np.sum(x1 * (x0 @ E.T), axis=1))) < 2e-3  # measured <= 7e-4
    F = res.fundamental_matrix(CAM0, CAM1)
    assert F.shape == (3, 3) and np.linalg.matrix_rank(F) == 2


@pytest.mark.parametrize("method", sorted(RELATIVE_METHODS))
def test_relative_threshold_is_in_pixels_for_every_back_end(method: str) -> None:
    """Shift 40 correspondences 5 px along the epipolar normal: rejected at 1 px, accepted at 20 px, whatever f."""
    for scale in (0.5, 4.0):  # focal lengths 300 px and 2400 px: a normalised threshold would flip one of these
        cam0 = Camera(CAM0.fx * scale, CAM0.fy * scale, CAM0.cx, CAM0.cy, 800, 600)
        cam1 = Camera(CAM1.fx * scale, CAM1.fy * scale, CAM1.cx, CAM1.cy, 800, 600)
        rng = np.random.default_rng(7)
        X = rng.uniform([-1.0, -1.0, 8.0], [1.0, 1.0, 12.0], (300, 3)) * [1 / scale, 1 / scale, 1]
        pose1 = Pose.from_center(Rotation.from_rotvec([0.02, 0.1, 0.0]).as_matrix(), [1.0, 0.2, 0.1])
        k0 = cam0.project(X)
        k1 = cam1.project(pose1.transform(X))
        shifted = np.zeros(len(X), dtype=bool)
        shifted[:40] = True
        F = np.linalg.inv(cam1.K).T @ _skew(pose1.t) @ pose1.R @ np.linalg.inv(cam0.K)
        lines = np.column_stack([k0, np.ones(len(k0))]) @ F.T  # epipolar lines in image 1
        normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
        k1[shifted] += 5.0 * normal[shifted]
        tight = estimate_relative_pose(k0, k1, cam0, cam1, method, max_error_px=1.0, seed=0)
        loose = estimate_relative_pose(k0, k1, cam0, cam1, method, max_error_px=20.0, seed=0)
        assert tight.success and loose.success, (tight.reason, loose.reason)
        assert not (tight.inliers & shifted).any(), f"f x{scale}: shifted points accepted at 1 px"
        assert tight.inliers[~shifted].mean() > 0.95
        assert loose.inliers[shifted].mean() > 0.9, f"f x{scale}: shifted points rejected at 20 px"


def _pinhole(cam: Camera, Xc: np.ndarray) -> np.ndarray:
    """Projection that, unlike Camera.project, also maps points behind the camera (for cheirality tests)."""
    return np.column_stack([cam.fx * Xc[:, 0] / Xc[:, 2] + cam.cx, cam.fy * Xc[:, 1] / Xc[:, 2] + cam.cy])


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def median_parallax_deg(s: Scene) -> float:
    """Median angle at the true points between the rays to the two camera centres (independent of any estimate)."""
    a, b = s.pose0.center - s.X, s.pose1.center - s.X
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))


# Hypothesis runs under tests/conftest.py's "ci" profile (derandomised, no example database): the same examples on
# every run and machine, so this test cannot fail CI at random.
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), method=st.sampled_from(sorted(RELATIVE_METHODS)),
       angle=st.floats(0.0, 0.5), baseline=st.floats(0.5, 3.0))
def test_relative_pose_property_random_poses(seed: int, method: str, angle: float, baseline: float) -> None:
    s = make_scene(seed, n=200, noise_px=0.3, outlier_ratio=0.2, max_angle_rad=angle, baseline=baseline)
    # Parallax floor: below ~2 deg median parallax the translation direction is barely determined (the rotation-
    # translation valley of the 5-DoF cost is nearly flat and has local minima; docs/solvers.md, "Low parallax").
    # Measured over 150 scenes at 1.7 deg (baseline 0.375): every back end has a tail of 4-9 deg translation error,
    # opencv-magsac the longest. At >= 2 deg the worst of 400 random scenes was 1.9 deg (rotation 0.29 deg), so
    # the bounds have ~2.5x slack for RANSAC randomness across scenes.
    # A baseline of 0.5 gives ~2.2 deg for sideways motion; motion along the optical axis gives less, hence assume().
    assume(median_parallax_deg(s) >= 2.0)
    note(f"median parallax {median_parallax_deg(s):.2f} deg")
    res = estimate_relative_pose(s.kpts0, s.kpts1, CAM0, CAM1, method, seed=0)
    assert res.success, res.reason
    gt = s.pose1 @ s.pose0.inverse()
    assert rotation_error_deg(res.pose.R, gt.R) < 0.5
    assert translation_direction_error_deg(res.pose.t, gt.t) < 5.0


@pytest.mark.parametrize("method", sorted(RELATIVE_METHODS))
def test_relative_noise_free_is_exact(method: str) -> None:
    """No noise, 25 % outliers: every back end must return the true pose to optimiser precision and keep every true
    inlier. A systematic pixel error in an adapter (e.g. a missing or doubled +0.5 shift at the pycolmap boundary:
    6.6e-3 deg rotation, 0.11 deg translation) shows up here and nowhere near the noisy tests' bounds."""
    s = make_scene(11, noise_px=0.0)
    res = estimate_relative_pose(s.kpts0, s.kpts1, CAM0, CAM1, method, seed=0)
    assert res.success, res.reason
    gt = s.pose1 @ s.pose0.inverse()
    # Measured: PoseLib/pycolmap ~1e-6 deg; OpenCV 7e-5 / 7e-4 deg (the Sampson refinement stops at scipy's ftol).
    assert rotation_error_deg(res.pose.R, gt.R) < 1e-3
    assert translation_direction_error_deg(res.pose.t, gt.t) < 1e-2
    assert res.inliers[~s.outliers].all()


@pytest.mark.parametrize("method", sorted(RELATIVE_METHODS))
def test_fundamental_matrix_matches_ground_truth_with_two_cameras(method: str) -> None:
    """F must be K1^-T [t]x R K0^-1 (camera 1 on the left): built here from the true pose and the two (different)
    cameras, compared up to scale and sign, and checked geometrically: the noise-free projections of the true points
    lie on the estimated F's epipolar lines."""
    s = make_scene(0)
    res = estimate_relative_pose(s.kpts0, s.kpts1, CAM0, CAM1, method, seed=0)
    assert res.success, res.reason
    gt = s.pose1 @ s.pose0.inverse()
    F_true = np.linalg.inv(CAM1.K).T @ _skew(gt.t) @ gt.R @ np.linalg.inv(CAM0.K)
    F_true /= np.linalg.norm(F_true)
    F = res.fundamental_matrix(CAM0, CAM1)
    assert np.linalg.norm(F) == pytest.approx(1.0)
    # Measured 1.0-1.7e-5 (0.5 px noise); with the two intrinsics swapped 3.0e-3.
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 1e-4
    u0 = CAM0.project(s.pose0.transform(s.X))  # the true inliers, without the noise
    u1 = CAM1.project(s.pose1.transform(s.X))
    lines = np.column_stack([u0, np.ones(len(u0))]) @ F.T
    distance = np.abs(np.sum(np.column_stack([u1, np.ones(len(u1))]) * lines, axis=1)) / np.hypot(*lines[:, :2].T)
    # Measured: median 0.12-0.14 px, max 0.9-1.2 px (the pose itself is estimated from 0.5 px noise);
    # with the two intrinsics swapped: median 48 px.
    assert np.median(distance) < 0.5 and distance.max() < 2.0


def test_relative_nan_rows_are_dropped_not_fatal() -> None:
    s = make_scene(3)
    k0 = s.kpts0.copy()
    k0[::10] = np.nan
    res = estimate_relative_pose(k0, s.kpts1, CAM0, CAM1, "poselib")
    assert res.success, res.reason
    assert not res.inliers[::10].any()
    assert rotation_error_deg(res.pose.R, s.pose1.R) < 0.5


@pytest.mark.parametrize("method", sorted(RELATIVE_METHODS))
def test_relative_degenerate_inputs_fail_with_reason(method: str) -> None:
    s = make_scene(4)
    rng = np.random.default_rng(0)
    random0, random1 = rng.uniform([0, 0], [800, 600], (300, 2)), rng.uniform([0, 0], [800, 600], (300, 2))
    line = np.column_stack([np.linspace(10, 700, 50), np.linspace(20, 500, 50)])
    cases = {
        "too few": (s.kpts0[:4], s.kpts1[:4], "at least"),
        "all NaN": (np.full((50, 2), np.nan), s.kpts1[:50], "finite"),
        "all outliers": (random0, random1, "inliers"),
        "collinear": (line, line + [5.0, 0.0], "collinear"),
        # Identical images: OpenCV's E has no decomposition with the points in front; the others see no parallax.
        "no baseline": (s.kpts0, s.kpts0, "in front of both cameras" if method.startswith("opencv") else "parallax"),
        "empty": (np.empty((0, 2)), np.empty((0, 2)), "at least"),
    }
    for name, (k0, k1, word) in cases.items():
        res = estimate_relative_pose(k0, k1, CAM0, CAM0, method)
        assert not res.success, f"{name}: unexpected success"
        assert res.pose is None and res.reason and word in res.reason, f"{name}: {res.reason!r}"
        assert res.inliers.shape == (len(k0),)


# ---------------------------------------------------------------------------------------------------------------------
# Triangulation
# ---------------------------------------------------------------------------------------------------------------------

def test_triangulate_noise_free_is_exact_and_filters_outliers() -> None:
    s = make_scene(5, noise_px=0.0)
    X, valid = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1)
    assert X.shape == (len(s.X), 3) and valid.shape == (len(s.X),)
    assert valid[~s.outliers].all()
    np.testing.assert_allclose(X[~s.outliers], s.X[~s.outliers], atol=1e-6)
    assert valid[s.outliers].mean() < 0.05  # random pixels are (almost) never consistent with the epipolar geometry
    assert np.isnan(X[~valid]).all()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), refine=st.sampled_from([0, 3]))
def test_triangulate_property_noise_free(seed: int, refine: int) -> None:
    s = make_scene(seed, n=50, noise_px=0.0, outlier_ratio=0.0)
    X, valid = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1, refine_iterations=refine)
    # Points seen at an angle under 1 degree are rejected by design; every other point is recovered.
    assert valid.mean() > 0.5
    np.testing.assert_allclose(X[valid], s.X[valid], atol=1e-6)


def test_triangulate_refinement_reaches_the_reprojection_optimum_on_noisy_data() -> None:
    """1 px noise: DLT minimises an algebraic error, not the pixel error; refine_iterations must reach the pixel-error
    minimum of each point, found here independently by scipy from the true point (measured: DLT's mean summed squared
    error 0.911 px^2, the optimum 0.8415, refined 3 steps equal to the optimum within 1e-12)."""
    from scipy.optimize import least_squares

    s = make_scene(12, n=100, noise_px=1.0, outlier_ratio=0.0)
    views = [(CAM0, s.pose0, s.kpts0), (CAM1, s.pose1, s.kpts1)]

    def sq_error(X: np.ndarray) -> np.ndarray:  # summed squared pixel error of each point over both views
        return sum(np.sum((cam.project(pose.transform(X)) - px) ** 2, axis=1) for cam, pose, px in views)

    def residuals(x: np.ndarray, i: int) -> np.ndarray:
        return np.concatenate([cam.project(pose.transform(x[None]))[0] - px[i] for cam, pose, px in views])

    optimum = np.array([least_squares(residuals, s.X[i], args=(i,), xtol=1e-14, ftol=1e-14, gtol=1e-14).x
                        for i in range(len(s.X))])
    X_dlt, valid_dlt = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1)
    X_ref, valid_ref = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1, refine_iterations=3)
    assert valid_dlt.all() and valid_ref.all()
    e_dlt, e_ref, e_opt = sq_error(X_dlt), sq_error(X_ref), sq_error(optimum)
    np.testing.assert_allclose(e_ref, e_opt, atol=1e-8)
    assert np.all(e_ref <= e_dlt + 1e-12) and e_ref.mean() < 0.95 * e_dlt.mean()


def test_triangulate_filters() -> None:
    s = make_scene(6, noise_px=0.0, outlier_ratio=0.0)
    # Cheirality: points behind both cameras triangulate exactly (DLT is projective) but must be rejected.
    behind = Pose.from_center(np.eye(3), [0.0, 0.0, 30.0])  # camera 1 behind the scene, looking the same way
    Xb = s.X[:20] * [1.0, 1.0, -1.0]  # z < 0: behind camera 0 and behind camera 1
    u0 = _pinhole(CAM0, s.pose0.transform(Xb))
    u1 = _pinhole(CAM1, behind.transform(Xb))
    X, valid = triangulate(u0, u1, CAM0, s.pose0, CAM1, behind, max_reprojection_error_px=1e9)
    assert not valid.any()
    X, valid = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1, min_depth=10.0)
    assert not valid[s.X[:, 2] < 10.0 - 1e-6].any() and valid[s.X[:, 2] > 10.5].mean() > 0.9
    # Reprojection error: 3 px across the epipolar line fails a 1 px limit, passes a 10 px one. (A shift along the
    # line would only move the point in depth.)
    F = np.linalg.inv(CAM1.K).T @ _skew(s.pose1.t) @ s.pose1.R @ np.linalg.inv(CAM0.K)
    lines = np.column_stack([s.kpts0, np.ones(len(s.X))]) @ F.T
    k1 = s.kpts1.copy()
    k1[:20] += 3.0 * lines[:20, :2] / np.linalg.norm(lines[:20, :2], axis=1, keepdims=True)
    _, tight = triangulate(s.kpts0, k1, CAM0, s.pose0, CAM1, s.pose1, max_reprojection_error_px=1.0)
    _, loose = triangulate(s.kpts0, k1, CAM0, s.pose0, CAM1, s.pose1, max_reprojection_error_px=10.0)
    assert not tight[:20].any() and loose[:20].mean() > 0.9
    # Triangulation angle: demanding 60 degrees rejects everything in this scene (baseline 1.5, depth >= 6).
    _, none = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1, min_triangulation_angle_deg=60.0)
    assert not none.any()
    # Same centre twice: no baseline, every point invalid, no exception.
    _, same = triangulate(s.kpts0, s.kpts0, CAM0, s.pose0, CAM0, s.pose0)
    assert not same.any()
    # NaN keypoints: invalid rows, the rest unaffected.
    k0 = s.kpts0.copy()
    k0[:5] = np.nan
    _, with_nan = triangulate(k0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1)
    assert not with_nan[:5].any() and with_nan[5:].mean() > 0.5


# ---------------------------------------------------------------------------------------------------------------------
# Absolute pose
# ---------------------------------------------------------------------------------------------------------------------

def make_pnp(seed: int, n: int = 300, noise_px: float = 0.5, outlier_ratio: float = 0.3
             ) -> tuple[np.ndarray, np.ndarray, Pose, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform([-4.0, -3.0, 6.0], [4.0, 3.0, 15.0], (n, 3))
    pose = Pose.from_center(Rotation.from_rotvec(rng.uniform(-0.3, 0.3, 3)).as_matrix(), rng.normal(0, 0.7, 3))
    uv = CAM1.project(pose.transform(X)) + rng.normal(0, noise_px, (n, 2))
    outliers = rng.random(n) < outlier_ratio
    uv[outliers] = rng.uniform([0, 0], [800, 600], (int(outliers.sum()), 2))
    return uv, X, pose, outliers


@pytest.mark.parametrize("method", sorted(ABSOLUTE_METHODS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_absolute_pose_recovers_ground_truth(method: str, seed: int) -> None:
    uv, X, pose, outliers = make_pnp(seed)
    res = estimate_absolute_pose(uv, X, CAM1, method, seed=seed)
    assert res.success, res.reason
    assert rotation_error_deg(res.pose.R, pose.R) < 0.1
    # Scene depth 6-15 m, 0.5 px noise at f = 750: the centre is good to a few millimetres.
    assert np.linalg.norm(res.pose.center - pose.center) < 0.01
    assert (res.inliers & ~outliers).sum() >= 0.95 * (~outliers).sum()
    assert (res.inliers & outliers).sum() <= 2
    assert res.method == method and res.runtime_s > 0


@pytest.mark.parametrize("method", sorted(ABSOLUTE_METHODS))
def test_absolute_noise_free_is_exact(method: str) -> None:
    """No noise, 30 % outliers: the true pose to optimiser precision and every true inlier kept. A half-pixel shift
    of the keypoints but not of the principal point at the pycolmap boundary moves the pose by 0.05 deg / 1.9 mm,
    well inside test_absolute_pose_recovers_ground_truth's bounds, but not this test's."""
    uv, X, pose, outliers = make_pnp(11, noise_px=0.0)
    res = estimate_absolute_pose(uv, X, CAM1, method, seed=0)
    assert res.success, res.reason
    # Measured: rotation <= 1.2e-6 deg, centre <= 8e-8 m for every back end.
    assert rotation_error_deg(res.pose.R, pose.R) < 1e-4
    assert np.linalg.norm(res.pose.center - pose.center) < 1e-5
    assert res.inliers[~outliers].all()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), method=st.sampled_from(sorted(ABSOLUTE_METHODS)))
def test_absolute_pose_property_random_poses(seed: int, method: str) -> None:
    uv, X, pose, _ = make_pnp(seed, n=120, noise_px=0.3, outlier_ratio=0.2)
    res = estimate_absolute_pose(uv, X, CAM1, method, seed=0)
    assert res.success, res.reason
    # Measured over 200 random scenes: worst 0.030 deg and 5.3 mm.
    assert rotation_error_deg(res.pose.R, pose.R) < 0.1
    assert np.linalg.norm(res.pose.center - pose.center) < 0.02


@pytest.mark.parametrize("method", sorted(ABSOLUTE_METHODS))
def test_absolute_threshold_is_in_pixels(method: str) -> None:
    for scale in (0.5, 4.0):
        cam = Camera(CAM1.fx * scale, CAM1.fy * scale, CAM1.cx, CAM1.cy, 800, 600)
        uv, X, pose, _ = make_pnp(3, outlier_ratio=0.0, noise_px=0.0)
        X = pose.inverse().transform(pose.transform(X) * [1 / scale, 1 / scale, 1])  # keep points in the image
        uv = cam.project(pose.transform(X))
        shifted = np.zeros(len(X), dtype=bool)
        shifted[:40] = True
        uv[shifted] += [6.0, 0.0]
        tight = estimate_absolute_pose(uv, X, cam, method, max_error_px=3.0, seed=0)
        loose = estimate_absolute_pose(uv, X, cam, method, max_error_px=20.0, seed=0)
        assert tight.success and loose.success, (tight.reason, loose.reason)
        assert not (tight.inliers & shifted).any() and tight.inliers[~shifted].all()
        assert loose.inliers.all()


def test_absolute_nan_points_from_triangulation_are_dropped() -> None:
    s = make_scene(8, noise_px=0.3)
    X, valid = triangulate(s.kpts0, s.kpts1, CAM0, s.pose0, CAM1, s.pose1)
    assert (~valid).any()  # the outliers became NaN rows
    pose2 = Pose.from_center(Rotation.from_rotvec([0.05, -0.1, 0.0]).as_matrix(), [0.4, -0.2, 0.3])
    uv = CAM0.project(pose2.transform(s.X))
    res = estimate_absolute_pose(uv, X, CAM0, "pycolmap")
    assert res.success, res.reason
    assert not res.inliers[~valid].any()
    assert np.linalg.norm(res.pose.center - pose2.center) < 0.02


@pytest.mark.parametrize("method", sorted(ABSOLUTE_METHODS))
def test_absolute_degenerate_inputs_fail_with_reason(method: str) -> None:
    rng = np.random.default_rng(0)
    line3d = np.linspace(0, 1, 50)[:, None] * [1.0, 2.0, 3.0] + [0.0, 0.0, 10.0]
    plane_through_centre = np.column_stack([rng.uniform(-3, 3, 60), np.zeros(60), rng.uniform(5, 10, 60)])
    random3d = rng.uniform(-5, 5, (300, 3)) + [0, 0, 20]
    uv, X, _, _ = make_pnp(1)
    cases = {
        "too few": (uv[:3], X[:3], "at least"),
        "NaN": (np.full((40, 2), np.nan), X[:40], "finite"),
        "collinear 3D": (CAM0.project(line3d), line3d, "collinear"),
        "camera in the points' plane": (CAM0.project(plane_through_centre), plane_through_centre, "collinear"),
        # OpenCV's EPnP / SQPnP RANSAC give up ("found no pose"); P3P, pycolmap and PoseLib return a pose that
        # explains a handful of points, which min_inliers rejects.
        "all outliers": (rng.uniform([0, 0], [800, 600], (300, 2)), random3d,
                         "found no pose" if method in ("opencv-epnp", "opencv-sqpnp") else "inliers"),
        "empty": (np.empty((0, 2)), np.empty((0, 3)), "at least"),
    }
    for name, (p2d, p3d, word) in cases.items():
        res = estimate_absolute_pose(p2d, p3d, CAM0, method)
        assert not res.success, f"{name}: unexpected success"
        assert res.pose is None and res.reason and word in res.reason, f"{name}: {res.reason!r}"


def test_absolute_planar_scene_is_not_degenerate() -> None:
    rng = np.random.default_rng(2)
    P = np.column_stack([rng.uniform(-3, 3, 80), rng.uniform(-3, 3, 80), np.full(80, 8.0)])
    pose = Pose.from_rvec([0.3, 0.1, 0.0], [0.2, 0.0, 1.0])
    uv = CAM0.project(pose.transform(P))
    for method in ABSOLUTE_METHODS:
        res = estimate_absolute_pose(uv, P, CAM0, method)
        assert res.success, (method, res.reason)
        assert rotation_error_deg(res.pose.R, pose.R) < 1e-3


# ---------------------------------------------------------------------------------------------------------------------
# Input errors raise, naming the argument
# ---------------------------------------------------------------------------------------------------------------------

def test_shape_and_type_errors_raise() -> None:
    k = np.zeros((10, 2))
    with pytest.raises(SolverInputError, match="kpts0"):
        estimate_relative_pose(np.zeros((10, 3)), k, CAM0, CAM0)
    with pytest.raises(SolverInputError, match="kpts1"):
        estimate_relative_pose(k, np.zeros(10), CAM0, CAM0)
    with pytest.raises(SolverInputError, match="same number"):
        estimate_relative_pose(k, np.zeros((9, 2)), CAM0, CAM0)
    with pytest.raises(SolverInputError, match="camera1"):
        estimate_relative_pose(k, k, CAM0, CAM0.K)
    with pytest.raises(SolverInputError, match="dtype"):
        estimate_relative_pose(np.array([["a", "b"]] * 10), k, CAM0, CAM0)
    with pytest.raises(SolverInputError, match="valid methods"):
        estimate_relative_pose(k, k, CAM0, CAM0, method="nope")
    with pytest.raises(SolverInputError, match="valid options"):
        estimate_relative_pose(k, k, CAM0, CAM0, threshold=1.0)
    with pytest.raises(SolverInputError, match="max_error_px"):
        estimate_relative_pose(k, k, CAM0, CAM0, max_error_px=-1.0)
    with pytest.raises(SolverInputError, match="points3D"):
        estimate_absolute_pose(k, np.zeros((10, 2)), CAM0)
    with pytest.raises(SolverInputError, match="points2D"):
        estimate_absolute_pose(np.zeros((10, 3)), np.zeros((10, 3)), CAM0)
    with pytest.raises(SolverInputError, match="camera"):
        estimate_absolute_pose(k, np.zeros((10, 3)), "cam")
    with pytest.raises(SolverInputError, match="valid methods"):
        estimate_absolute_pose(k, np.zeros((10, 3)), CAM0, method="opencv-dls")
    with pytest.raises(SolverInputError, match="pose1"):
        triangulate(k, k, CAM0, Pose.identity(), CAM0, np.eye(4))
    with pytest.raises(SolverInputError, match="kpts1"):
        triangulate(k, np.zeros((10, 3)), CAM0, Pose.identity(), CAM0, Pose.identity())
    with pytest.raises(SolverInputError, match="max_reprojection_error_px"):
        triangulate(k, k, CAM0, Pose.identity(), CAM0, Pose.identity(), max_reprojection_error_px=0.0)


@pytest.mark.parametrize("option, value", [
    ("max_error_px", "2"), ("max_error_px", None), ("confidence", None), ("confidence", 1.0), ("seed", "a"),
    ("seed", 1.5), ("max_iterations", "x"), ("max_iterations", 0), ("min_inliers", "x"), ("min_inliers", -3),
    ("refine", "no"), ("min_parallax_deg", -1.0),
])
def test_bad_option_values_raise_naming_the_option(option: str, value: object) -> None:
    # Wrong types used to escape as bare TypeError/ValueError from numpy (or, for min_inliers=-3 and refine="no",
    # to pass silently into the solver).
    k = make_scene(0).kpts0
    with pytest.raises(SolverInputError, match=f"option {option} must"):
        estimate_relative_pose(k, k, CAM0, CAM0, **{option: value})
    if option != "min_parallax_deg":
        with pytest.raises(SolverInputError, match=f"option {option} must"):
            estimate_absolute_pose(k, np.ones((len(k), 3)), CAM0, **{option: value})


@pytest.mark.parametrize("kwargs", [dict(max_reprojection_error_px="4"), dict(min_triangulation_angle_deg=None),
                                    dict(min_depth="0"), dict(refine_iterations=1.5)])
def test_bad_triangulation_filters_raise_naming_the_filter(kwargs: dict) -> None:
    k = np.zeros((10, 2))
    with pytest.raises(SolverInputError, match=next(iter(kwargs))):
        triangulate(k, k, CAM0, Pose.identity(), CAM0, Pose.from_center(np.eye(3), [1.0, 0, 0]), **kwargs)


def test_results_are_values_with_one_shape() -> None:
    s = make_scene(9)
    rel = estimate_relative_pose(s.kpts0, s.kpts1, CAM0, CAM1)
    uv, X, _, _ = make_pnp(9)
    ab = estimate_absolute_pose(uv, X, CAM1)
    for res in (rel, ab):
        assert {"success", "pose", "inliers", "reason", "runtime_s", "method"} <= set(vars(res))
        assert isinstance(res.num_inliers, int) and bool(res) is res.success
    assert rel.diagnostics["median_parallax_deg"] > 1.0
    failed = estimate_relative_pose(s.kpts0[:3], s.kpts1[:3], CAM0, CAM1)
    assert failed.essential_matrix is None and failed.fundamental_matrix(CAM0, CAM1) is None


def test_solvers_imports_no_other_project_package() -> None:
    import ast
    from pathlib import Path

    import solvers

    for path in Path(solvers.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                assert name.split(".")[0] not in {"peng_geo", "matchers", "benchmarks"}, f"{path.name}: {name}"
