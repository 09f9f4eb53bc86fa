"""The geometry kernel (``solvers.geometry``) on exact, hand-made geometry: every expected value is built
independently of the function under test (points placed first, rays aimed at them; rotations built from known
angles with scipy; lifts whose answer is written out by hand). Milliseconds each."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solvers import (Camera, LiftSource, Pose, SolverInputError, angle_diff_deg, camera_rotation, intersect_rays,
                     lift_matches, rotation_mean, triangulate_pair, wrap_deg, yaw_pitch_roll_deg)


# ---------------------------------------------------------------------------------------------------- angles
def test_wrap_deg_maps_onto_the_half_open_interval():
    np.testing.assert_allclose(wrap_deg(np.array([-540.0, -180.0, -90.0, 0.0, 179.0, 180.0, 190.0, 720.5])),
                               [-180.0, -180.0, -90.0, 0.0, 179.0, -180.0, -170.0, 0.5])


def test_angle_diff_is_the_short_way_round():
    assert angle_diff_deg(350.0, 10.0) == pytest.approx(20.0)
    assert angle_diff_deg(10.0, 350.0) == pytest.approx(20.0)
    assert angle_diff_deg(0.0, 180.0) == pytest.approx(180.0)
    np.testing.assert_allclose(angle_diff_deg(np.array([90.0, 271.0]), 90.0), [0.0, 179.0])


# ---------------------------------------------------------------------------------------------------- level camera
def test_level_camera_looks_along_its_bearing_with_image_down_world_down():
    for yaw, forward in ((0.0, [0, 1, 0]), (90.0, [1, 0, 0]), (180.0, [0, -1, 0]), (270.0, [-1, 0, 0])):
        R = camera_rotation(yaw)
        np.testing.assert_allclose(R[2], forward, atol=1e-12)       # camera z = the bearing's direction
        np.testing.assert_allclose(R[1], [0, 0, -1], atol=1e-12)    # camera y (image down) = world down
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_pitch_tilts_the_view_up_and_roll_turns_the_image_clockwise():
    R = camera_rotation(0.0, pitch_deg=30.0)
    np.testing.assert_allclose(R[2], [0, np.cos(np.radians(30)), np.sin(np.radians(30))], atol=1e-12)
    # Rolled 90 deg clockwise (as the camera sees it): the image's right now points at the ground.
    np.testing.assert_allclose(camera_rotation(0.0, roll_deg=90.0)[0], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("ypr", [(0.0, 0.0, 0.0), (37.0, -12.0, 4.0), (359.5, 80.0, -170.0), (181.0, 1e-3, 0.5)])
def test_yaw_pitch_roll_inverts_the_camera_rotation(ypr):
    np.testing.assert_allclose(yaw_pitch_roll_deg(camera_rotation(*ypr)), ypr, atol=1e-9)


# ---------------------------------------------------------------------------------------------------- rotations
def test_rotation_mean_of_two_turns_about_one_axis_is_the_half_way_turn():
    Ra, Rb = (Rotation.from_euler("z", a, degrees=True).as_matrix() for a in (10.0, 30.0))
    np.testing.assert_allclose(rotation_mean([Ra, Rb]), Rotation.from_euler("z", 20.0, degrees=True).as_matrix(),
                               atol=1e-12)


def test_rotation_mean_of_symmetric_perturbations_is_their_centre():
    centre = Rotation.from_euler("zyx", [40.0, -15.0, 5.0], degrees=True)
    offsets = Rotation.from_rotvec(np.radians([[3.0, 0, 0], [-3.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]]))
    Rs = (centre * offsets).as_matrix()
    np.testing.assert_allclose(rotation_mean(Rs), centre.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rotation_mean(Rs[:1]), Rs[0], atol=1e-12)      # one rotation: itself


def test_rotation_mean_agrees_with_the_quaternion_chordal_mean():
    # The same minimiser by another method (scipy's eigenvector of the quaternions' scatter matrix).
    Rs = Rotation.from_rotvec(np.random.default_rng(3).normal(scale=0.3, size=(7, 3)))
    np.testing.assert_allclose(rotation_mean(Rs.as_matrix()), Rs.mean().as_matrix(), atol=1e-9)


def test_rotation_mean_rejects_what_is_not_a_stack_of_rotations():
    with pytest.raises(SolverInputError):
        rotation_mean(np.zeros((0, 3, 3)))
    with pytest.raises(SolverInputError):
        rotation_mean(np.eye(3))


# ---------------------------------------------------------------------------------------------------- rays
def test_rays_aimed_at_a_point_meet_there_in_3d():
    target = np.array([3.0, -1.0, 2.0])
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [4.0, 6.0, -1.0]])
    directions = (target - centres) * np.array([[1.0], [2.5], [0.1]])       # any length: normalised inside
    np.testing.assert_allclose(intersect_rays(centres, directions, np.zeros(3), 1e-9), target, atol=1e-6)


def test_parallel_rays_leave_the_position_along_them_to_the_prior():
    # Two references on a straight road (the x axis) both see the query straight ahead: the rays pin y and z only.
    centres = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    directions = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    prior = np.array([7.0, 5.0, 0.0])
    X = intersect_rays(centres, directions, prior, 1e-2)
    assert X[0] == pytest.approx(7.0)                  # along the rays: the prior's, whatever the weight
    # across them: the least-squares compromise of the two rays (y = 0 and y = 2) and the prior (5) with weight w
    assert X[1] == pytest.approx((0.0 + 2.0 + 1e-2 * 5.0) / (2 + 1e-2))


def test_the_pull_is_a_soft_prior_of_the_stated_weight():
    # One ray along x through the origin, the prior 1 m off it: the point moves w / (1 + w) of the way.
    for w in (1e-2, 1.0, 100.0):
        X = intersect_rays(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), np.array([4.0, 1.0, 0.0]), w)
        np.testing.assert_allclose(X, [4.0, w / (1 + w), 0.0], atol=1e-12)


def test_horizontal_rays_ignore_height_and_take_the_priors():
    target = np.array([5.0, 5.0])
    centres = np.array([[0.0, 0.0, 10.0], [10.0, 0.0, -3.0]])       # heights that no ray could reconcile in 3-D
    directions = np.column_stack([target - centres[:, :2], [4.0, -7.0]])
    X = intersect_rays(centres, directions, np.array([0.0, 0.0, 1.5]), 1e-9, horizontal=True)
    np.testing.assert_allclose(X, [5.0, 5.0, 1.5], atol=1e-6)


def test_ray_intersection_rejects_a_negative_pull_and_mismatched_rays():
    with pytest.raises(SolverInputError):
        intersect_rays(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(3), -1.0)
    with pytest.raises(SolverInputError):
        intersect_rays(np.zeros((2, 3)), np.ones((1, 3)), np.zeros(3), 1.0)


# ---------------------------------------------------------------------------------------------------- structure
def _two_views() -> tuple[Camera, Pose, Pose]:
    cam = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
    # Two cameras 2 m apart along x, both looking along +z (world = the first camera's frame).
    return cam, Pose(np.eye(3), np.zeros(3)), Pose(np.eye(3), np.array([-2.0, 0.0, 0.0]))


def _project(cam: Camera, pose: Pose, X: np.ndarray) -> np.ndarray:
    Xc = X @ pose.R.T + pose.t
    return np.column_stack([cam.fx * Xc[:, 0] / Xc[:, 2] + cam.cx, cam.fy * Xc[:, 1] / Xc[:, 2] + cam.cy])


def test_pair_triangulation_recovers_points_and_drops_what_its_filters_reject():
    cam, p0, p1 = _two_views()
    X = np.array([[0.5, 0.2, 8.0],        # good
                  [1.0, -0.5, 12.0],      # good
                  [1.0, 0.0, 400.0],      # rays 0.3 deg apart: below the angle filter
                  [0.3, 0.1, 6.0],        # matched 10 px off its epipolar line in view 1: beyond the error filter
                  [1.0, 0.0, 0.4]])       # 0.4 m in front: closer than min_depth
    k0, k1 = _project(cam, p0, X), _project(cam, p1, X)
    k1[3] += [0.0, 10.0]      # across the (horizontal) epipolar line: along it would only move the depth
    points, rows = triangulate_pair(k0, k1, cam, p0, cam, p1, max_reprojection_error_px=4.0,
                                    min_triangulation_angle_deg=1.0, min_depth=0.5)
    assert rows.tolist() == [0, 1]
    np.testing.assert_allclose(points, X[:2], atol=1e-9)
    # the same matches with the filters relaxed keep the far point and the near one (the error filter stays)
    _, rows = triangulate_pair(k0, k1, cam, p0, cam, p1, max_reprojection_error_px=4.0,
                               min_triangulation_angle_deg=0.0, min_depth=0.0)
    assert rows.tolist() == [0, 1, 2, 4]


def test_lift_takes_each_query_feature_once_from_the_first_source_that_has_its_point():
    P = np.arange(12, dtype=float).reshape(4, 3)           # points carried by the views' features
    first = LiftSource(query_keys=np.array([5, 6, 7]), view_keys=np.array([10, 11, 12]),
                       point_keys=np.array([12, 10]), points=P[:2])          # view feature 12 -> P0, 10 -> P1
    second = LiftSource(query_keys=np.array([7, 5, 8, 9]), view_keys=np.array([20, 21, 22, 23]),
                        point_keys=np.array([21, 20, 23]), points=P[1:4])   # 21 -> P1, 20 -> P2, 23 -> P3
    lifted = lift_matches([first, second])
    # first: query 5 (view 10 -> P1), query 6 (view 11: no point), query 7 (view 12 -> P0);
    # second: query 7 taken already, query 5 taken already, query 8 (view 22: no point), query 9 (view 23 -> P3)
    assert lifted.source.tolist() == [0, 0, 1] and lifted.row.tolist() == [0, 2, 3]
    np.testing.assert_array_equal(lifted.points, P[[1, 0, 3]])
    pixels = [np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), np.array([[4.0, 4.0], [5, 5], [6, 6], [7.0, 7.0]])]
    np.testing.assert_array_equal(lifted.select(pixels), [[1.0, 1.0], [3.0, 3.0], [7.0, 7.0]])


def test_lift_works_on_any_hashable_keys_and_a_repeated_point_key_means_its_last_point():
    # Dense matchers key features by rounded pixels.
    src = LiftSource(query_keys=[(1.0, 2.0), (3.0, 4.0)], view_keys=[(9.5, 9.5), (8.0, 8.0)],
                     point_keys=[(9.5, 9.5), (9.5, 9.5)], points=np.array([[0.0, 0, 1], [0.0, 0, 2]]))
    lifted = lift_matches([src])
    assert lifted.row.tolist() == [0]
    np.testing.assert_array_equal(lifted.points, [[0.0, 0.0, 2.0]])


def test_an_empty_lift_has_the_right_shapes():
    lifted = lift_matches([LiftSource(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)))])
    assert lifted.points.shape == (0, 3) and lifted.select([np.zeros((0, 2))]).shape == (0, 2)


def test_the_products_old_import_paths_are_the_kernels_functions():
    """One definition each: peng_geo re-exports the kernel's, it keeps no copy that could drift."""
    import solvers
    from peng_geo import geo, imagery
    assert geo.wrap_deg is solvers.wrap_deg and geo.angle_diff_deg is solvers.angle_diff_deg
    assert imagery.camera_rotation is solvers.camera_rotation
    assert imagery.yaw_pitch_roll_deg is solvers.yaw_pitch_roll_deg


def test_votes_link_each_query_feature_to_its_most_voted_point_and_each_point_to_one_feature():
    from solvers import link_by_votes
    votes = [("a", 1), ("b", 2), ("c", 3),       # view 0
             ("a", 4), ("b", 2), ("c", 3),       # view 1
             ("a", 4), ("d", 3), ("e", 5),       # view 2
             ("d", 3), ("f", 5)]                 # view 3
    keys, points = link_by_votes(votes)
    # a: point 4 (2 votes) over point 1 (1); b: 2 (2); c: 3 (2); d: 3 (2); e: 5 (1); f: 5 (1).
    # point 3: c and d tie on 2 votes, c voted first; point 5: e and f tie on 1, e voted first.
    # Order: the query features in the order of their first vote, each with the point it took.
    assert list(zip(keys, points.tolist())) == [("a", 4), ("b", 2), ("c", 3), ("e", 5)]
    keys, points = link_by_votes([])
    assert keys == [] and points.shape == (0,)
