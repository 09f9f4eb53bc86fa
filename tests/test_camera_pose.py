"""Camera and Pose value types and the rotation error measures, against closed-form ground truth."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from solvers import (Camera, Pose, SolverInputError, rotation_error_deg, rotation_to_pitch_roll_yaw_deg,
                     translation_direction_error_deg, weighted_rotation_error_deg)

rotations = st.builds(lambda q: Rotation.from_quat(q).as_matrix(),
                      st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
vectors = st.lists(st.floats(-100, 100), min_size=3, max_size=3).map(np.array)


def test_camera_from_fov_and_matrix():
    cam = Camera.from_fov(90.0, 640, 480)
    assert cam.fx == pytest.approx(320.0) and cam.fy == pytest.approx(320.0)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    assert cam.hfov_deg == pytest.approx(90.0)
    assert Camera.from_matrix(cam.K, 640, 480) == cam
    # A ray 45 degrees right of the axis lands on the right border of the image (x = W - 0.5).
    assert cam.project(np.array([[1.0, 0.0, 1.0]]))[0, 0] == pytest.approx(639.5)


def test_camera_scaled_follows_pixel_centre_rule():
    cam = Camera(1000.0, 1000.0, 767.5, 511.5, 1536, 1024)
    half = cam.scaled(768, 512)
    assert half.fx == 500.0 and half.cx == pytest.approx((767.5 + 0.5) * 0.5 - 0.5)
    # The same 3D point projects to the same place in both images under the pixel-centre rule.
    X = np.array([[0.3, -0.2, 2.0]])
    p_full, p_half = cam.project(X)[0], half.project(X)[0]
    np.testing.assert_allclose((p_full + 0.5) * 0.5 - 0.5, p_half)


def test_camera_rejects_bad_values():
    with pytest.raises(SolverInputError, match="focal"):
        Camera(-1.0, 1.0, 0, 0, 10, 10)
    with pytest.raises(SolverInputError, match="finite"):
        Camera(float("nan"), 1.0, 0, 0, 10, 10)
    with pytest.raises(SolverInputError, match="3x3"):
        Camera.from_matrix(np.eye(2), 10, 10)
    with pytest.raises(SolverInputError, match="hfov"):
        Camera.from_fov(180.0, 10, 10)


@settings(max_examples=50, deadline=None)
@given(R=rotations, t=vectors, X=vectors)
def test_pose_inverse_composition_and_center(R, t, X):
    pose = Pose(R, t)
    np.testing.assert_allclose((pose.inverse() @ pose).matrix(), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(pose.transform(pose.center), np.zeros((1, 3)), atol=1e-9)
    other = Pose(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [1.0, 2.0, 3.0])
    np.testing.assert_allclose((other @ pose).transform(X), other.transform(pose.transform(X)), atol=1e-9)
    np.testing.assert_allclose(Pose.from_center(pose.R, pose.center).t, pose.t, atol=1e-9)
    np.testing.assert_allclose(Pose.from_rvec(pose.rvec, pose.t).R, pose.R, atol=1e-9)
    np.testing.assert_allclose(Pose.from_matrix(pose.matrix()).t, pose.t)


def test_pose_rejects_non_rotations():
    with pytest.raises(SolverInputError, match="rotation"):
        Pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(SolverInputError, match="3 elements"):
        Pose(np.eye(3), np.zeros(4))
    with pytest.raises(SolverInputError, match="non-finite"):
        Pose(np.eye(3), [np.nan, 0, 0])


def test_rotation_and_translation_errors():
    Ra = Rotation.from_rotvec([0.0, 0.0, math.radians(7.0)]).as_matrix()
    assert rotation_error_deg(Ra, np.eye(3)) == pytest.approx(7.0)
    assert translation_direction_error_deg([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
    assert translation_direction_error_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(180.0)
    assert math.isnan(translation_direction_error_deg([0, 0, 0], [1, 0, 0]))


def test_weighted_rotation_error_discounts_roll_only():
    # Camera axes: y down (yaw axis), x right (pitch axis), z forward (roll axis).
    yaw = Rotation.from_rotvec([0, math.radians(4.0), 0]).as_matrix()
    pitch = Rotation.from_rotvec([math.radians(4.0), 0, 0]).as_matrix()
    roll = Rotation.from_rotvec([0, 0, math.radians(4.0)]).as_matrix()
    assert weighted_rotation_error_deg(yaw, np.eye(3)) == pytest.approx(4.0, abs=1e-9)
    assert weighted_rotation_error_deg(pitch, np.eye(3)) == pytest.approx(4.0, abs=1e-9)
    assert weighted_rotation_error_deg(roll, np.eye(3)) == pytest.approx(1.0, abs=1e-9)
    pry = rotation_to_pitch_roll_yaw_deg(roll)
    assert abs(pry[1]) == pytest.approx(4.0) and abs(pry[0]) < 1e-9 and abs(pry[2]) < 1e-9


def test_weighted_rotation_error_is_frame_independent():
    # The same relative rotation applied to two different absolute orientations scores the same.
    delta = Rotation.from_euler("xyz", [2.0, -3.0, 1.5], degrees=True).as_matrix()
    for seed in range(5):
        R = Rotation.random(random_state=seed).as_matrix()
        assert weighted_rotation_error_deg(delta @ R, R) == pytest.approx(
            weighted_rotation_error_deg(delta, np.eye(3)), abs=1e-9)


def test_camera_takes_numpy_numbers_and_refuses_booleans():
    cam = Camera.from_fov(np.float32(90.0), np.int64(640), np.int32(480))
    assert (type(cam.fx), type(cam.width)) == (float, int) and abs(cam.fx - 320.0) < 1e-9
    for args in ((True, 640, 480), (90.0, True, 480), ("90", 640, 480)):
        with pytest.raises(SolverInputError, match="number"):
            Camera.from_fov(*args)
